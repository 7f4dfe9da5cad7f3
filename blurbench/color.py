"""sRGB <-> linear light (IEC 61966-2-1), computed with colour-science.

All blur synthesis averages in **linear** light: ``I_blur = γ⁻¹((1/N) Σ γ(I_i))`` with γ the sRGB
decoding (threshold 0.04045, slope 12.92, exponent 2.4, offset 0.055; BRIEF §1).

Fast paths, both exact with respect to colour-science's functions:

- ``srgb8_to_linear``: a 256-entry lookup table of ``colour.models.eotf_sRGB(k / 255)``;
- ``linear_to_srgb8``: rounding to the nearest 8-bit code against the 255 code boundaries
  ``eotf_sRGB((k + 0.5) / 255)`` (a 65,536-bin table, then one comparison with the boundary above). Because the encoding is monotone this equals
  ``round(255 * eotf_inverse_sRGB(x))`` exactly, and ``linear_to_srgb8(srgb8_to_linear(c)) == c``
  for every code ``c``.

``srgb_decode_reference`` / ``srgb_encode_reference`` are the textbook formulas in numpy, kept as an
independent check (tests compare all three).
"""

from __future__ import annotations

import functools
import warnings
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

LUMA_WEIGHTS = (0.2126, 0.7152, 0.0722)
"""Rec. 709 / sRGB luminance weights, applied to **linear** RGB."""


@functools.cache
def _colour_models():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # colour-science warns about optional plotting deps at import
        import colour.models

    return colour.models


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] (float) -> linear light in [0, 1] (float64), via colour-science."""
    return np.asarray(_colour_models().eotf_sRGB(np.asarray(v, dtype=np.float64)))


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Linear light in [0, 1] -> sRGB-encoded values in [0, 1] (float64), via colour-science. Clips to [0, 1]."""
    return np.asarray(_colour_models().eotf_inverse_sRGB(np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)))


@functools.cache
def _decode_lut() -> np.ndarray:
    lut = srgb_to_linear(np.arange(256) / 255.0).astype(np.float32)
    lut.setflags(write=False)
    return lut


@functools.cache
def _code_boundaries() -> np.ndarray:
    b = srgb_to_linear((np.arange(255) + 0.5) / 255.0).astype(np.float64)
    b.setflags(write=False)
    return b


_ENCODE_BINS = 1 << 16  # finer than the smallest gap between code boundaries (1 / (255·12.92) ≈ 3e-4)


@functools.cache
def _encode_tables() -> tuple[np.ndarray, np.ndarray]:
    """``code_at_bin[j]``: the code of linear value ``j / BINS``; ``upper[c]``: the boundary above code c.

    Each bin of width ``1 / BINS`` holds at most one code boundary, so ``code_at_bin`` plus one comparison
    with ``upper`` gives the exact nearest code."""
    b = _code_boundaries()
    code_at_bin = np.searchsorted(b, np.arange(_ENCODE_BINS + 1) / _ENCODE_BINS, side="right").astype(np.uint8)
    upper = np.append(b, np.inf).astype(np.float64)
    code_at_bin.setflags(write=False)
    upper.setflags(write=False)
    return code_at_bin, upper


def srgb8_to_linear(img: np.ndarray) -> np.ndarray:
    """``uint8`` sRGB codes (any shape) -> ``float32`` linear light in [0, 1]."""
    img = np.asarray(img)
    if img.dtype != np.uint8:
        raise TypeError(f"srgb8_to_linear expects uint8 codes, got {img.dtype}")
    return _decode_lut()[img]


def linear_to_srgb8(x: np.ndarray) -> np.ndarray:
    """``float`` linear light (any shape; clipped to [0, 1]; NaN -> 0) -> nearest ``uint8`` sRGB code."""
    x = np.asarray(x)
    if not np.issubdtype(x.dtype, np.floating):
        x = x.astype(np.float64)
    x = np.clip(np.nan_to_num(x, nan=0.0), 0.0, 1.0)
    code_at_bin, upper = _encode_tables()
    code = code_at_bin[(x * _ENCODE_BINS).astype(np.int64)]
    return code + (x >= upper[code]).astype(np.uint8)


def srgb_decode_reference(v: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 decoding written out: ``v/12.92`` below 0.04045, else ``((v+0.055)/1.055)^2.4``."""
    v = np.asarray(v, dtype=np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def srgb_encode_reference(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 encoding written out: ``12.92 x`` below 0.0031308, else ``1.055 x^(1/2.4) − 0.055``."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def srgb_to_linear_torch(v: torch.Tensor) -> torch.Tensor:
    """Differentiable sRGB decoding (IEC 61966-2-1) of a tensor in [0, 1], any device and float dtype; values
    outside [0, 1] follow the same formula mirrored through 0 (keeps gradients finite)."""
    import torch

    a = v.abs()
    lin = torch.where(a <= 0.04045, a / 12.92, ((a.clamp_min(0.04045) + 0.055) / 1.055) ** 2.4)
    return torch.sign(v) * lin


def linear_to_srgb_torch(x: torch.Tensor) -> torch.Tensor:
    """Differentiable sRGB encoding (inverse of :func:`srgb_to_linear_torch`), any device and float dtype."""
    import torch

    a = x.abs()
    enc = torch.where(a <= 0.0031308, 12.92 * a, 1.055 * a.clamp_min(0.0031308) ** (1 / 2.4) - 0.055)
    return torch.sign(x) * enc

"""Structural similarity (Wang et al. 2004), scikit-image's definition, in torch: the evaluation metric
(:func:`ssim`, :func:`ssim_map`) and the differentiable mean the mapping losses use (:func:`ssim_torch`).

A floor module (ARCHITECTURE.md, Layers): it imports nothing of blurbench, so the rasteriser's benchmark and the
SLAM mapping loss use it without importing the evaluation harness; :mod:`blurbench.evaluation.images` re-exports it.

Images are float ``[H, W, C]`` (or ``[H, W]``) with values in [0, 1] (sRGB-encoded codes / 255 for the evaluation
metric), numpy or torch; :func:`ssim_torch` takes ``[H, W, C]`` tensors on any device and float dtype.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import torch

__all__ = ["SSIM_SIGMA", "SSIM_TRUNCATE", "SSIM_K1", "SSIM_K2", "SSIM_MIN_SIZE", "ssim", "ssim_map", "ssim_torch"]


def _as_float_image(img: Any, name: str) -> np.ndarray:
    """``[H, W]`` or ``[H, W, C]`` float array -> float64 numpy (integer codes are refused: divide by 255).
    Shared with :mod:`blurbench.evaluation.images`."""
    if isinstance(img, torch.Tensor):
        img = img.detach().cpu().numpy()
    a = np.asarray(img)
    if not np.issubdtype(a.dtype, np.floating):
        raise TypeError(f"{name} must be a float image with values in [0, 1], got dtype {a.dtype} "
                        "(for uint8 codes divide by 255, or use blurbench.evaluation.images.evaluate_pair)")
    if a.ndim not in (2, 3):
        raise ValueError(f"{name} must be [H, W, 3] (or [H, W]), got shape {a.shape}")
    return a.astype(np.float64, copy=False)


SSIM_SIGMA = 1.5
SSIM_TRUNCATE = 3.5  # standard deviations; radius int(3.5 · 1.5 + 0.5) = 5 -> an 11-tap window
SSIM_K1 = 0.01
SSIM_K2 = 0.03
SSIM_MIN_SIZE = 11  #: smallest height and width SSIM accepts (the window side, as in scikit-image)


def _gaussian_taps(sigma: float, truncate: float, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """Normalised 1-D Gaussian ``exp(-x² / 2σ²)`` for ``x = -r..r``, ``r = int(truncate·σ + 0.5)``."""
    r = int(truncate * sigma + 0.5)
    x = torch.arange(-r, r + 1, dtype=dtype, device=device)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def _symmetric_index(n: int, r: int, device: torch.device) -> torch.Tensor:
    """Indices of ``-r .. n+r-1`` folded back into ``0..n-1`` by half-sample symmetric reflection
    (``d c b a | a b c d | d c b a``; SciPy's ``mode='reflect'``)."""
    i = torch.arange(-r, n + r, device=device) % (2 * n)
    return torch.where(i >= n, 2 * n - 1 - i, i)


def _gaussian_blur(x: torch.Tensor, taps: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian filter of ``[B, 1, H, W]`` (rows, then columns), symmetric-reflect borders, same size."""
    r = (taps.numel() - 1) // 2
    h, w = x.shape[-2:]
    x = x.index_select(2, _symmetric_index(h, r, x.device))
    x = torch.nn.functional.conv2d(x, taps.view(1, 1, -1, 1))
    x = x.index_select(3, _symmetric_index(w, r, x.device))
    return torch.nn.functional.conv2d(x, taps.view(1, 1, 1, -1))


def _to_chw_tensor(img: Any, name: str, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    if isinstance(img, torch.Tensor):
        if not img.dtype.is_floating_point:
            raise TypeError(f"{name} must be a float image with values in [0, 1], got dtype {img.dtype}")
        t = img.detach()
    else:
        t = torch.from_numpy(np.ascontiguousarray(_as_float_image(img, name)))
    if t.ndim == 2:
        t = t[:, :, None]
    if t.ndim != 3:
        raise ValueError(f"{name} must be [H, W, 3] (or [H, W]), got shape {tuple(t.shape)}")
    return t.to(device=device, dtype=dtype).permute(2, 0, 1).unsqueeze(1)  # [C, 1, H, W]


def _resolve(device: str | torch.device | None, dtype: torch.dtype | None) -> tuple[torch.device, torch.dtype]:
    dev = torch.device(device) if device is not None else torch.device("cpu")
    if dtype is None:
        dtype = torch.float32 if dev.type == "mps" else torch.float64  # MPS has no float64
    return dev, dtype


def _ssim_map_t(pred: Any, gt: Any, data_range: float, device: str | torch.device | None,
                dtype: torch.dtype | None) -> torch.Tensor:
    dev, dt = _resolve(device, dtype)
    x = _to_chw_tensor(pred, "pred", dev, dt)
    y = _to_chw_tensor(gt, "gt", dev, dt)
    if x.shape != y.shape:
        raise ValueError(f"pred and gt differ in shape: pred {tuple(np.shape(pred))}, gt {tuple(np.shape(gt))}")
    c, _, h, w = x.shape
    if h < SSIM_MIN_SIZE or w < SSIM_MIN_SIZE:
        raise ValueError(f"SSIM needs images of at least {SSIM_MIN_SIZE}x{SSIM_MIN_SIZE} pixels "
                         f"(the Gaussian window), got {w}x{h}")
    return _ssim_chw(x, y, data_range)[:, 0].permute(1, 2, 0)  # [H, W, C]


def _ssim_chw(x: torch.Tensor, y: torch.Tensor, data_range: float) -> torch.Tensor:
    """SSIM map ``[C, 1, H, W]`` of ``[C, 1, H, W]`` tensors (differentiable; see :func:`ssim`)."""
    c = x.shape[0]
    taps = _gaussian_taps(SSIM_SIGMA, SSIM_TRUNCATE, x.dtype, x.device)
    mu = _gaussian_blur(torch.cat([x, y, x * x, y * y, x * y]), taps)  # one pass over the five images
    ux, uy, uxx, uyy, uxy = mu.split(c)
    vx = uxx - ux * ux  # population (weighted) variances / covariance
    vy = uyy - uy * uy
    vxy = uxy - ux * uy
    c1 = (SSIM_K1 * data_range) ** 2
    c2 = (SSIM_K2 * data_range) ** 2
    return ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))


def ssim_torch(pred: torch.Tensor, gt: torch.Tensor, data_range: float = 1.0) -> torch.Tensor:
    """Differentiable mean SSIM of ``[H, W, C]`` tensors (same definition as :func:`ssim`, border included in the
    mean — the usual choice for a training loss); any device and float dtype. Returns a 0-d tensor.

    Fast form for mapping losses: the separable Gaussian filter with its symmetric-reflection border is one
    banded ``[H, H]`` and one ``[W, W]`` matrix (:func:`_blur_matrix`), so the five local moments are two
    batched matrix products (and so is their backward), far quicker on CPU than 1-channel convolutions and
    their backward. It is the same linear map as :func:`_gaussian_blur` (only the summation order differs).
    """
    x = pred.permute(2, 0, 1)  # [C, H, W]
    y = gt.to(pred.dtype).permute(2, 0, 1)
    c, h, w = x.shape
    if h + w > _SSIM_MATRIX_MAX:  # the dense band matrices cost O(H W (H + W)): large images use the convolutions
        return _ssim_chw(x.unsqueeze(1), y.unsqueeze(1), data_range).mean()
    Bh = _blur_matrix(h, x.dtype, x.device)
    Bw = _blur_matrix(w, x.dtype, x.device)
    if y.requires_grad:
        ux, uy, uxx, uyy, uxy = (Bh @ torch.cat([x, y, x * x, y * y, x * y]) @ Bw.T).split(c)
    else:  # the target's moments need no backward: only the three images that depend on pred are in the graph
        ux, uxx, uxy = (Bh @ torch.cat([x, x * x, x * y]) @ Bw.T).split(c)
        with torch.no_grad():
            uy, uyy = (Bh @ torch.cat([y, y * y]) @ Bw.T).split(c)
    vx = uxx - ux * ux  # population (weighted) variances / covariance
    vy = uyy - uy * uy
    vxy = uxy - ux * uy
    c1 = (SSIM_K1 * data_range) ** 2
    c2 = (SSIM_K2 * data_range) ** 2
    return (((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))).mean()


_SSIM_MATRIX_MAX = 2400
"""``ssim_torch`` uses the matrix form while ``H + W`` is at most this (1280x960 and below). Measured at
320x240 only (about 15x faster than the convolutions there, forward + backward); the bound keeps the dense
products' O(H W (H + W)) cost away from large images, where it has not been measured."""


@functools.lru_cache(maxsize=32)
def _blur_matrix(n: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``[n, n]`` matrix ``B`` with ``B @ v`` = the SSIM Gaussian filter (σ = 1.5, 11 taps) of a length-``n``
    signal with half-sample symmetric reflection at both ends (:func:`_symmetric_index`): row ``i`` holds the
    taps at the reflected indices of ``i-5 .. i+5`` (taps landing on the same index are summed)."""
    taps = _gaussian_taps(SSIM_SIGMA, SSIM_TRUNCATE, torch.float64, torch.device("cpu"))
    r = (taps.numel() - 1) // 2
    src = _symmetric_index(n, r, torch.device("cpu"))  # [n + 2r]
    rows = torch.arange(n)[:, None].expand(n, 2 * r + 1)
    cols = src[torch.arange(n)[:, None] + torch.arange(2 * r + 1)[None, :]]
    B = torch.zeros(n, n, dtype=torch.float64).index_put_((rows.reshape(-1), cols.reshape(-1)),
                                                          taps.repeat(n), accumulate=True)
    return B.to(dtype=dtype, device=device)


def ssim_map(pred: Any, gt: Any, data_range: float = 1.0, *, device: str | torch.device | None = None,
             dtype: torch.dtype | None = None) -> np.ndarray:
    """The per-pixel SSIM map ``[H, W, C]`` (float64 numpy), full size, border included (see :func:`ssim`).

    ``pred``, ``gt``: float ``[H, W, 3]`` (or ``[H, W]``) in [0, 1], numpy or torch, at least 11×11 pixels.
    """
    return _ssim_map_t(pred, gt, data_range, device, dtype).cpu().numpy().astype(np.float64, copy=False)


def ssim(pred: Any, gt: Any, data_range: float = 1.0, *, device: str | torch.device | None = None,
         dtype: torch.dtype | None = None) -> float:
    """Mean structural similarity (Wang et al. 2004) of two images, in [-1, 1] (1 = identical).

    ``pred``, ``gt``: float ``[H, W, 3]`` (or ``[H, W]``) sRGB-encoded values as stored, in [0, 1]; numpy or
    torch; both at least ``SSIM_MIN_SIZE`` = 11 pixels high and wide. Not masked: the whole image counts.

    Definition (each channel separately, then averaged over channels):

    - ``G``: separable Gaussian window, σ = 1.5, truncated at 3.5 σ -> radius ``int(3.5·1.5 + 0.5) = 5``,
      11×11 taps ``exp(-x²/2σ²)`` normalised to sum 1; filtering with half-sample symmetric reflection at
      the borders (``d c b a | a b c d``, SciPy ``mode='reflect'``), output the size of the input;
    - ``μx = G∗x``, ``μy = G∗y``, ``σx² = G∗x² − μx²``, ``σy² = G∗y² − μy²``, ``σxy = G∗(xy) − μxμy``
      (weighted population moments, no N/(N−1) correction);
    - ``SSIM = (2μxμy + C1)(2σxy + C2) / ((μx² + μy² + C1)(σx² + σy² + C2))``, ``C1 = (0.01 R)²``,
      ``C2 = (0.03 R)²``, ``R = data_range``;
    - the mean over the map after cropping a border of ``(11 − 1) // 2 = 5`` pixels on every side.

    This is exactly ``skimage.metrics.structural_similarity(pred, gt, gaussian_weights=True, sigma=1.5,
    use_sample_covariance=False, data_range=1.0, channel_axis=-1)`` (tests: agreement to 1e-6, in practice
    ~1e-15). Computed in float64 on ``device`` (default CPU; float32 on MPS, which lacks float64).
    """
    s = _ssim_map_t(pred, gt, data_range, device, dtype)
    r = int(SSIM_TRUNCATE * SSIM_SIGMA + 0.5)
    return float(s[r:-r, r:-r].to(torch.float64).mean())

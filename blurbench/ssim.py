"""Structural similarity (Wang et al. 2004), scikit-image's definition, in torch: the evaluation metric
(:func:`ssim`, :func:`ssim_map`) and the differentiable mean the mapping losses use (:func:`ssim_torch`).

A floor module (ARCHITECTURE.md, Layers): it imports only the floor's :mod:`blurbench.native` (the SSIM kernel of
:func:`ssim_torch`), so the rasteriser's benchmark and the SLAM mapping loss use it without importing the evaluation
harness; :mod:`blurbench.evaluation.images` re-exports it.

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
    # the metric needs no gradient: the banded matrix form of the window (~5x quicker than the 1-channel float64
    # convolutions of the reference _ssim_chw at 640x480, equal to ~1e-16; tests/test_slam_raster_fast.py)
    with torch.no_grad():
        bh = _band_blocks(h, x.dtype, x.device)
        bw = _band_blocks(w, x.dtype, x.device)
        mu = _banded_blur(torch.cat([x, y, x * x, y * y, x * y])[:, 0], bh, bw).split(c)
        return _ssim_from_moments(*mu, data_range).permute(1, 2, 0)  # [H, W, C]


def _ssim_from_moments(ux: torch.Tensor, uy: torch.Tensor, uxx: torch.Tensor, uyy: torch.Tensor, uxy: torch.Tensor,
                       data_range: float) -> torch.Tensor:
    """The SSIM map from the five windowed moments ``G∗x, G∗y, G∗x², G∗y², G∗xy`` (any equal shapes)."""
    vx = uxx - ux * ux  # population (weighted) variances / covariance
    vy = uyy - uy * uy
    vxy = uxy - ux * uy
    c1 = (SSIM_K1 * data_range) ** 2
    c2 = (SSIM_K2 * data_range) ** 2
    return ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))


def _ssim_chw(x: torch.Tensor, y: torch.Tensor, data_range: float) -> torch.Tensor:
    """SSIM map ``[C, 1, H, W]`` of ``[C, 1, H, W]`` tensors by separable convolutions (differentiable; see
    :func:`ssim`): the reference the banded forms of :func:`ssim`, :func:`ssim_map` and :func:`ssim_torch` are
    tested against."""
    c = x.shape[0]
    taps = _gaussian_taps(SSIM_SIGMA, SSIM_TRUNCATE, x.dtype, x.device)
    mu = _gaussian_blur(torch.cat([x, y, x * x, y * y, x * y]), taps)  # one pass over the five images
    return _ssim_from_moments(*mu.split(c), data_range)


def ssim_torch(pred: torch.Tensor, gt: torch.Tensor, data_range: float = 1.0, implementation: str = "auto"
               ) -> torch.Tensor:
    """Differentiable mean SSIM of ``[H, W, C]`` tensors (same definition as :func:`ssim`, border included in the
    mean — the usual choice for a training loss); any device and float dtype. Returns a 0-d tensor.

    implementation: ``auto`` — the native kernel (:class:`_NativeSSIM`) for CPU float32/64 tensors whose target
    needs no gradient, when it can be had, else the banded form below; ``torch`` — the banded form always.

    Fast form for mapping losses: the separable Gaussian filter with its symmetric-reflection border is one
    banded ``[H, H]`` and one ``[W, W]`` matrix (:func:`_blur_matrix`), applied block by block to the rows of the
    band only (:class:`_BandedBlur`), so the five local moments and their backward are a few small matrix
    products — far quicker on CPU than 1-channel convolutions and their backward, and ~6× fewer operations than
    the dense matrices. It is the same linear map as :func:`_gaussian_blur` (only the summation order differs;
    the test compares the two and their gradients).
    """
    x = pred.permute(2, 0, 1)  # [C, H, W]
    y = gt.to(pred.dtype).permute(2, 0, 1)
    c, h, w = x.shape
    if implementation not in ("auto", "torch"):
        raise ValueError(f"ssim_torch: implementation must be 'auto' or 'torch', not {implementation!r}")
    if (implementation == "auto" and not y.requires_grad and x.device.type == "cpu"
            and x.dtype in (torch.float32, torch.float64) and min(h, w) > int(SSIM_TRUNCATE * SSIM_SIGMA + 0.5)):
        mod = _native()
        if mod is not None:
            return _NativeSSIM.apply(x, y, data_range, mod)
    bh = _band_blocks(h, x.dtype, x.device)
    bw = _band_blocks(w, x.dtype, x.device)
    if y.requires_grad:
        ux, uy, uxx, uyy, uxy = _BandedBlur.apply(torch.cat([x, y, x * x, y * y, x * y]), bh, bw).split(c)
    else:  # the target's moments need no backward: only the three images that depend on pred are in the graph
        ux, uxx, uxy = _BandedBlur.apply(torch.cat([x, x * x, x * y]), bh, bw).split(c)
        with torch.no_grad():
            uy, uyy = _BandedBlur.apply(torch.cat([y, y * y]), bh, bw).split(c)
    return _ssim_from_moments(ux, uy, uxx, uyy, uxy, data_range).mean()


def _native() -> Any | None:
    from .native import load_ssim

    return load_ssim()


@functools.lru_cache(maxsize=8)
def _cached_taps(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """The SSIM window's 1-D taps (:func:`_gaussian_taps`), made once per dtype and device (a per-call loss)."""
    return _gaussian_taps(SSIM_SIGMA, SSIM_TRUNCATE, dtype, device)


class _NativeSSIM(torch.autograd.Function):
    """:func:`ssim_torch` by the native kernel (``blurbench/native/ssim.cpp``; CPU, float32/64, a target that
    needs no gradient, images larger than the window radius): the mean and its gradient in one pass each,
    forward + backward at 320×240 ~18 ms against the banded matrices' ~43 (float32, 2 cores). Agrees with the
    torch forms to rounding (tests/test_slam_raster_fast.py)."""

    @staticmethod
    def forward(ctx, x, y, data_range, mod):
        taps = _cached_taps(x.dtype, x.device)
        c1 = (SSIM_K1 * data_range) ** 2
        c2 = (SSIM_K2 * data_range) ** 2
        mean, grad = mod.ssim_mean(x.detach(), y.detach(), taps, c1, c2, bool(ctx.needs_input_grad[0]))
        ctx.grad = grad
        return mean

    @staticmethod
    def backward(ctx, g):
        return g * ctx.grad, None, None, None


_SSIM_BLOCK = 24
"""Output rows (columns) per block of the banded filter. Measured at 320x240 (float32, 2 cores; ``ssim_torch``
forward + backward): 43 ms at 24 against 46 at 40, 48 at 60 and 77 ms for the dense matrices."""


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


@functools.lru_cache(maxsize=32)
def _band_blocks(n: int, dtype: torch.dtype, device: torch.device) -> tuple[tuple[int, int, int, int, torch.Tensor,
                                                                                  torch.Tensor], ...]:
    """:func:`_blur_matrix` of length ``n`` cut into blocks of ``_SSIM_BLOCK`` rows: ``(o0, o1, i0, i1, B[o0:o1,
    i0:i1], its transpose)`` with ``[i0, i1)`` the columns those rows touch (the block and the 5-sample band on
    either side, clipped at the ends, where the reflection folds back inside)."""
    B = _blur_matrix(n, torch.float64, torch.device("cpu"))
    out = []
    for o0 in range(0, n, _SSIM_BLOCK):
        o1 = min(n, o0 + _SSIM_BLOCK)
        cols = torch.nonzero(B[o0:o1].abs().sum(0))[:, 0]
        i0, i1 = int(cols.min()), int(cols.max()) + 1
        blk = B[o0:o1, i0:i1].to(dtype=dtype, device=device)
        out.append((o0, o1, i0, i1, blk.contiguous(), blk.T.contiguous()))
    return tuple(out)


def _banded_blur(z: torch.Tensor, bh: tuple, bw: tuple) -> torch.Tensor:
    """``B_h z B_wᵀ`` of ``z [..., H, W]`` from the blocks of :func:`_band_blocks` (rows, then columns)."""
    z = torch.cat([b @ z[..., i0:i1, :] for _, _, i0, i1, b, _ in bh], -2)
    return torch.cat([z[..., i0:i1] @ bt for _, _, i0, i1, _, bt in bw], -1)


class _BandedBlur(torch.autograd.Function):
    """``B_h z B_wᵀ`` of ``z [..., H, W]`` from the blocks of :func:`_band_blocks` (rows, then columns); the
    backward is the transposed map ``B_hᵀ g B_w``, block by block too."""

    @staticmethod
    def forward(ctx, z, bh, bw):
        ctx.bh, ctx.bw = bh, bw
        return _banded_blur(z, bh, bw)

    @staticmethod
    def backward(ctx, g):
        h, w = g.shape[-2:]
        gr = g.new_zeros(*g.shape[:-1], w)
        for o0, o1, i0, i1, b, _ in ctx.bw:
            gr[..., i0:i1] += g[..., o0:o1] @ b
        out = g.new_zeros(*g.shape[:-2], h, w)
        for o0, o1, i0, i1, _, bt in ctx.bh:
            out[..., i0:i1, :] += bt @ gr[..., o0:o1, :]
        return out, None, None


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

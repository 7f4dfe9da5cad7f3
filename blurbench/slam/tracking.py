"""Dense direct RGB-D tracking: photometric + geometric alignment of two frames on SE(3), coarse to fine.

What is estimated
    ``T_ref_cur`` (4×4, float64): the pose of the current camera in the reference camera, ``p_ref = T_ref_cur
    p_cur``, so ``T_wc_cur = T_wc_ref @ T_ref_cur``; plus an affine brightness change ``(a, b)``.

Residuals (per selected reference pixel ``u`` with valid depth ``d``; OpenCV camera axes, metres)
    ``X = d · K_ref⁻¹ [u, 1]`` (reference camera), ``P = T_cur_ref X = (X', Y', Z')`` (current camera),
    ``u' = π_cur(P) = (fx X'/Z' + cx, fy Y'/Z' + cy)``.

    - photometric: ``r_I = I_cur(u') − (a · I_ref(u) + b)`` (intensity units, see *Intensity*);
    - geometric (the warped depth against the measured depth, as in DVO-SLAM / Kerl et al. 2013):
      ``r_D = D_cur(u') − Z'`` (metres). ``I_cur`` is sampled bilinearly; ``D_cur(u') = 1 / ρ_cur(u')`` with the
      inverse depth ``ρ = 1/D`` sampled bilinearly, because on a plane ``ρ`` is an affine function of the pixel
      coordinates (so bilinear sampling is exact there) while ``D`` is not (sampling ``D`` biases the residual
      on slanted surfaces; measured on the exact-depth demo, it doubled the frame-to-frame drift). ``r_D`` is used
      only where all four depth neighbours of ``u'`` are valid and in range (no averaging with 0 = invalid).

Robust weighting and normalisation
    Each residual type is divided by its robust scale, ``σ = 1.4826 · median |r|`` (MAD about zero, re-estimated
    at every Gauss–Newton iteration, floored by ``sigma_floor_*``), then weighted by the robust kernel on
    ``x = r / σ``: Huber ``w = min(1, k / |x|)``, cost ``ρ = x²/2`` (``|x| ≤ k``) or ``k|x| − k²/2``; Student-t
    (ν degrees of freedom) ``w = (ν + 1) / (ν + x²)``, cost ``ρ = (ν + 1)/2 · log(1 + x²/ν)``. The total cost is
    ``E = λ_I Σ ρ(r_I / σ_I) + λ_D Σ ρ(r_D / σ_D)`` (``photometric_weight``, ``depth_weight``).

Optimisation
    Iteratively re-weighted Gauss–Newton with Levenberg–Marquardt damping, ``(H + μ diag H) Δ = −g`` with
    ``H = Σ λ w JᵀJ``, ``g = Σ λ w Jᵀ r`` over the normalised residuals and the parameters ``(δ, a, b)``,
    ``δ = (ρ, ω)`` (translation first, as in :func:`blurbench.geometry.se3_exp`). The increment is a **left**
    increment of ``T_cur_ref``: ``T_cur_ref ← exp(δ) T_cur_ref``, i.e. ``T_ref_cur ← T_ref_cur exp(−δ)``, a
    right increment of ``T_ref_cur`` expressed in the current camera. Jacobians (analytic, batched over pixels):
    ``∂P/∂δ = [I | −[P]×]``, ``∂r_I/∂δ = gᵀ[I | −[P]×]`` with ``g = (∇I_cur)ᵀ ∂π/∂P``, i.e. ``(g, P × g)``;
    ``∂r_D/∂δ`` the same with ``g = (∇D_cur)ᵀ ∂π/∂P − e_z``, ``∇D_cur = −D_cur² ∇ρ_cur``. A step is accepted when it lowers ``E`` (at the
    iteration's scales), else ``μ`` grows ×10 and the step is retried. Levels run coarsest first.

Intensity
    Grey intensity is the **sRGB-encoded luminance**: ``Y = 0.2126 R + 0.7152 G + 0.0722 B`` computed in linear
    light (uint8 input is sRGB-decoded first; float input is taken as linear light in [0, 1]), averaged down the
    pyramid in linear light, then sRGB-encoded to ``[0, 1]`` float (``encoding="linear"`` keeps it linear). The
    encoded scale has a more uniform noise level than linear light, which suits one robust scale per image.

Pyramids
    Level 0 is the input resolution; level ``l+1`` is the 2×2 block average of level ``l`` (odd last row/column
    dropped), so ``fx' = fx / 2``, ``cx' = (cx + 0.5) / 2 − 0.5`` (:func:`pyramid_intrinsics`). Depth blocks
    average only their valid (> 0) pixels and become invalid when none is valid or when the valid values spread
    by more than ``DEPTH_BLOCK_MAX_SPREAD`` of their mean (a depth edge: no phantom surface in between).

Failure detection (``TrackResult.ok``)
    At the finest level: too few valid pixels (``min_valid_pixels``, ``min_valid_ratio``), too low an inlier ratio
    (a pixel is an inlier when ``|r_I| ≤ inlier_photometric`` and, where it has a depth residual,
    ``|r_D| ≤ inlier_depth_m + inlier_depth_rel · Z'``), too high a robust residual scale (``max_scale_photometric``,
    ``max_scale_depth_m``), a non-finite or implausibly large motion (``max_translation_m``, ``max_rotation_deg``).

The same :func:`track` serves frame-to-keyframe (``ref`` = a keyframe) and frame-to-model tracking (``ref`` = a
frame rendered from the map at the predicted pose, depth 0 where the map is empty: those pixels are never
selected). All tensors live on the frames' device (CPU or CUDA); the 8×8 solves run in float64 on the CPU.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ..color import LUMA_WEIGHTS, srgb8_to_linear
from ..errors import BlurbenchError, ConfigError, DataFormatError
from ..geometry import check_rigid, invert_T, nearest_rotation, rotation_angle_deg, se3_exp
from ..motion import predict_pose

log = logging.getLogger(__name__)

DEPTH_BLOCK_MAX_SPREAD = 0.1  # a 2×2 depth block whose valid values spread by more than 10 % of their mean is a depth edge
DEPTH_EDGE_MAX_STEP = 0.1  # neighbouring depths differing by more than 10 % of the depth: no depth residual there
_MAD_TO_SIGMA = 1.4826  # σ of a Gaussian from its median absolute deviation

from .config import KERNELS, TrackingConfig  # noqa: E402,F401  (defined there without torch, re-exported)


# ----------------------------------------------------------------------------------------------------------------
# robust kernels


def robust_weights(x: torch.Tensor, kernel: str, k: float = 1.345, nu: float = 5.0) -> torch.Tensor:
    """IRLS weights ``w(x) = ρ'(x) / x`` of normalised residuals ``x`` (any shape): Huber ``min(1, k/|x|)``,
    Student-t ``(ν + 1) / (ν + x²)``."""
    if kernel == "huber":
        return torch.clamp(k / x.abs().clamp_min(1e-30), max=1.0)
    if kernel == "student_t":
        return (nu + 1.0) / (nu + x * x)
    raise ConfigError(f"unknown robust kernel {kernel!r} (expected one of {', '.join(KERNELS)})")


def robust_cost(x: torch.Tensor, kernel: str, k: float = 1.345, nu: float = 5.0) -> torch.Tensor:
    """Robust cost ``ρ(x)`` of normalised residuals ``x`` (elementwise): Huber ``x²/2`` / ``k|x| − k²/2``,
    Student-t ``(ν + 1)/2 · log(1 + x²/ν)``."""
    if kernel == "huber":
        a = x.abs()
        return torch.where(a <= k, 0.5 * x * x, k * a - 0.5 * k * k)
    if kernel == "student_t":
        return 0.5 * (nu + 1.0) * torch.log1p(x * x / nu)
    raise ConfigError(f"unknown robust kernel {kernel!r} (expected one of {', '.join(KERNELS)})")


def robust_scale(r: torch.Tensor, floor: float) -> float:
    """``max(1.4826 · median |r|, floor)`` of a residual vector (``floor`` when it is empty)."""
    if r.numel() == 0:
        return float(floor)
    return max(_MAD_TO_SIGMA * float(r.abs().median()), float(floor))


# ----------------------------------------------------------------------------------------------------------------
# pyramids


def pyramid_intrinsics(K: np.ndarray, level: int) -> np.ndarray:
    """``[3, 3]`` intrinsics of pyramid ``level`` (each level halves the resolution with 2×2 block averaging):
    ``f → f / 2``, ``c → (c + 0.5) / 2 − 0.5`` per level (pixel centres at integer coordinates)."""
    K = np.asarray(K, dtype=np.float64).copy()
    for _ in range(level):
        K[0, 0] *= 0.5
        K[1, 1] *= 0.5
        K[0, 1] *= 0.5
        K[0, 2] = (K[0, 2] + 0.5) * 0.5 - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * 0.5 - 0.5
    return K


def downsample_intensity(img: torch.Tensor) -> torch.Tensor:
    """``[H, W]`` -> ``[H//2, W//2]`` 2×2 block mean (the odd last row/column is dropped)."""
    H, W = img.shape
    h, w = H // 2, W // 2
    return img[: 2 * h, : 2 * w].reshape(h, 2, w, 2).mean(dim=(1, 3))


def downsample_depth(depth_m: torch.Tensor, max_spread: float = DEPTH_BLOCK_MAX_SPREAD) -> torch.Tensor:
    """``[H, W]`` depth (metres, 0 = invalid) -> ``[H//2, W//2]``: the mean of each 2×2 block's valid pixels; 0
    where none is valid or where they spread by more than ``max_spread`` × their mean (a depth edge)."""
    H, W = depth_m.shape
    h, w = H // 2, W // 2
    blk = depth_m[: 2 * h, : 2 * w].reshape(h, 2, w, 2).permute(0, 2, 1, 3).reshape(h, w, 4)
    valid = blk > 0
    n = valid.sum(-1)
    mean = torch.where(valid, blk, torch.zeros_like(blk)).sum(-1) / n.clamp_min(1)
    hi = torch.where(valid, blk, torch.full_like(blk, -math.inf)).amax(-1)
    lo = torch.where(valid, blk, torch.full_like(blk, math.inf)).amin(-1)
    ok = (n > 0) & ((hi - lo) <= max_spread * mean)
    return torch.where(ok, mean, torch.zeros_like(mean))


def _central_gradients(img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Central differences ``(∂/∂x, ∂/∂y)`` of ``[H, W]`` per pixel (replicated border: one-sided half
    differences at the edges)."""
    p = F.pad(img[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    gx = 0.5 * (p[1:-1, 2:] - p[1:-1, :-2])
    gy = 0.5 * (p[2:, 1:-1] - p[:-2, 1:-1])
    return gx, gy


def _depth_gradients(depth: torch.Tensor, max_step: float = DEPTH_EDGE_MAX_STEP
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Central differences of depth and their validity mask ``[H, W]`` (float 0/1): valid where the pixel and
    its four neighbours are valid and no neighbour differs by more than ``max_step`` × the pixel's depth (a
    depth edge, where bilinear sampling would invent a surface); gradients are 0 elsewhere."""
    valid = (depth > 0).to(depth.dtype)
    p = F.pad(valid[None, None], (1, 1, 1, 1), value=0.0)[0, 0]
    m = valid * p[1:-1, 2:] * p[1:-1, :-2] * p[2:, 1:-1] * p[:-2, 1:-1]
    q = F.pad(depth[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    lim = max_step * depth
    for nb in (q[1:-1, 2:], q[1:-1, :-2], q[2:, 1:-1], q[:-2, 1:-1]):
        m = m * ((nb - depth).abs() <= lim).to(depth.dtype)
    gx, gy = _central_gradients(depth)
    return gx * m, gy * m, m


def _srgb_encode(x: torch.Tensor) -> torch.Tensor:
    """IEC 61966-2-1 encoding of linear light (clipped to [0, 1])."""
    x = x.clamp(0.0, 1.0)
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp_min(1e-12).pow(1.0 / 2.4) - 0.055)


@dataclass
class TrackFrame:
    """A frame prepared for :func:`track`: per-level pyramids (index 0 = finest), built once.

    gray: ``[H_l, W_l]`` intensity in [0, 1] (``encoding``: ``"srgb"`` = sRGB-encoded luminance, or ``"linear"``);
    depth: ``[H_l, W_l]`` metres, 0 = invalid (``None`` for a frame without depth: photometric term only);
    grad_x, grad_y: intensity gradients [intensity / pixel];
    K: ``[3, 3]`` float64 intrinsics per level (:func:`pyramid_intrinsics`);
    stack: ``[1, 7, H_l, W_l]`` the channels sampled when this frame is the *current* one
    (I, ∂I/∂x, ∂I/∂y, ρ = 1/D, ∂ρ/∂x, ∂ρ/∂y, depth-gradient validity; ρ and its gradients 0 where invalid);
    device, dtype: where and in what precision the tensors live.
    """

    gray: list[torch.Tensor]
    depth: list[torch.Tensor] | None
    grad_x: list[torch.Tensor]
    grad_y: list[torch.Tensor]
    K: list[np.ndarray]
    stack: list[torch.Tensor]
    encoding: str
    device: torch.device
    dtype: torch.dtype
    _selection: dict[Any, Any] = field(default_factory=dict, repr=False)

    @property
    def levels(self) -> int:
        return len(self.gray)

    def shape(self, level: int = 0) -> tuple[int, int]:
        """``(H, W)`` of ``level``."""
        return tuple(self.gray[level].shape)  # type: ignore[return-value]


def _to_linear_luminance(image: Any, where: str) -> np.ndarray | torch.Tensor:
    """uint8 sRGB (grey or RGB) or float linear (grey or RGB) -> linear luminance ``[H, W]``."""
    if isinstance(image, torch.Tensor):
        if image.dtype == torch.uint8:
            image = image.cpu().numpy()
        else:
            x = image
            if x.dim() == 3:
                if x.shape[-1] != 3:
                    raise DataFormatError(where, f"colour image has shape {tuple(x.shape)}", expected="[H, W, 3] or [H, W]")
                w = torch.tensor(LUMA_WEIGHTS, dtype=x.dtype, device=x.device)
                x = (x * w).sum(-1)
            elif x.dim() != 2:
                raise DataFormatError(where, f"image has shape {tuple(x.shape)}", expected="[H, W, 3] or [H, W]")
            return x
    a = np.asarray(image)
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[-1] != 3):
        raise DataFormatError(where, f"image has shape {a.shape}", expected="[H, W, 3] or [H, W]")
    if a.dtype == np.uint8:
        a = srgb8_to_linear(a)
    elif not np.issubdtype(a.dtype, np.floating):
        raise DataFormatError(where, f"image dtype {a.dtype}", expected="uint8 sRGB or float linear light")
    if a.ndim == 3:
        a = a @ np.asarray(LUMA_WEIGHTS, dtype=a.dtype)
    return a


def intensity_pyramid(image: Any, levels: int, device: torch.device, dtype: torch.dtype = torch.float32,
                      encoding: str = "srgb") -> list[torch.Tensor]:
    """The intensity levels of :func:`prepare_frame` alone (``TrackFrame.gray``: ``[H_l, W_l]``, index 0 finest;
    see *Intensity* and *Pyramids* in the module docstring); ``image`` as there."""
    lum = _to_linear_luminance(image, "prepare_frame")
    lum_t = torch.as_tensor(np.ascontiguousarray(lum) if isinstance(lum, np.ndarray) else lum).to(device, dtype)
    H, W = lum_t.shape
    if min(H, W) >> (levels - 1) < 4:
        raise ConfigError(f"prepare_frame: {levels} levels leave a coarsest level under 4 pixels for a {W}x{H} image")
    lin = [lum_t]
    for _ in range(levels - 1):
        lin.append(downsample_intensity(lin[-1]))
    return [(_srgb_encode(x) if encoding == "srgb" else x.clamp(0.0, 1.0)).contiguous() for x in lin]


def with_intensities(ref: TrackFrame, gray: list[torch.Tensor]) -> TrackFrame:
    """``ref`` with other intensity levels ``gray`` (e.g. the reference re-blurred, :mod:`blurbench.slam.exposure`)
    but the same depth, gradients and hence the same selected pixels: the selections ``ref`` has made already are
    kept, with their intensities read from ``gray`` (the same pixels :func:`_select_pixels` would choose again)."""
    sel = {k: _Level(X=v.X, I=gray[k[0]].reshape(-1)[v.idx].contiguous(), idx=v.idx)
           for k, v in ref._selection.items()}
    return dataclasses.replace(ref, gray=gray, _selection=sel)


def prepare_frame(image: Any, depth_m: Any, K: np.ndarray, levels: int = 3, device: str | torch.device | None = None,
                  *, encoding: str = "srgb", dtype: torch.dtype = torch.float32) -> TrackFrame:
    """Build the pyramids of one frame for :func:`track`.

    image: ``[H, W, 3]`` or ``[H, W]``; uint8 = sRGB codes, float (numpy or torch) = linear light in [0, 1].
    depth_m: ``[H, W]`` metres, 0 = invalid, or ``None`` (no depth: the frame can only be the current frame of
        a photometric-only alignment).
    K: ``[3, 3]`` intrinsics of ``image`` (pixels). levels: pyramid levels (≥ 1; each halves the resolution).
    device: torch device (default: the image's when it is a tensor, else CPU). encoding: ``"srgb"`` (default,
    sRGB-encoded luminance) or ``"linear"`` (linear luminance). dtype: ``torch.float32`` or ``torch.float64``.
    """
    where = "prepare_frame"
    if encoding not in ("srgb", "linear"):
        raise ConfigError(f"prepare_frame: encoding must be 'srgb' or 'linear', not {encoding!r}")
    if dtype not in (torch.float32, torch.float64):
        raise ConfigError(f"prepare_frame: dtype must be torch.float32 or torch.float64, not {dtype}")
    if levels < 1:
        raise ConfigError(f"prepare_frame: levels must be >= 1, got {levels}")
    if device is None:
        device = image.device if isinstance(image, torch.Tensor) else torch.device("cpu")
    device = torch.device(device)
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise DataFormatError(where, f"K has shape {K.shape}", expected="[3, 3] intrinsic matrix")
    gray = intensity_pyramid(image, levels, device, dtype, encoding)
    H, W = gray[0].shape
    depth_t = None
    if depth_m is not None:
        d = torch.as_tensor(np.ascontiguousarray(depth_m) if not isinstance(depth_m, torch.Tensor) else depth_m)
        if tuple(d.shape) != (H, W):
            raise DataFormatError(where, f"depth has shape {tuple(d.shape)} but the image is {H}x{W}",
                                  expected="[H, W] depth in metres matching the image")
        d = d.to(device, dtype)
        depth_t = torch.where(torch.isfinite(d) & (d > 0), d, torch.zeros_like(d))

    depths = None
    if depth_t is not None:
        depths = [depth_t]
        for _ in range(levels - 1):
            depths.append(downsample_depth(depths[-1]))
    gxs, gys, stacks = [], [], []
    for lvl, g in enumerate(gray):
        gx, gy = _central_gradients(g)
        gxs.append(gx)
        gys.append(gy)
        if depths is not None:
            _, _, dm = _depth_gradients(depths[lvl])  # validity: no depth edge or hole around the pixel
            dd = torch.where(depths[lvl] > 0, 1.0 / depths[lvl].clamp_min(1e-12), torch.zeros_like(depths[lvl]))
            dx, dy = _central_gradients(dd)
            dx, dy = dx * dm, dy * dm
        else:
            dd = dx = dy = dm = torch.zeros_like(g)
        stacks.append(torch.stack([g, gx, gy, dd, dx, dy, dm], 0)[None].contiguous())
    return TrackFrame(gray=gray, depth=depths, grad_x=gxs, grad_y=gys,
                      K=[pyramid_intrinsics(K, lvl) for lvl in range(levels)], stack=stacks, encoding=encoding,
                      device=device, dtype=dtype)


# ----------------------------------------------------------------------------------------------------------------
# tracking


@dataclass
class TrackResult:
    """Outcome of :func:`track`.

    T_ref_cur: ``[4, 4]`` float64, pose of the current camera in the reference camera (``p_ref = T_ref_cur p_cur``;
        ``T_wc_cur = T_wc_ref @ T_ref_cur``).
    affine: ``(a, b)`` with ``I_cur ≈ a · I_ref + b``.
    residual_rms: ``{"photometric": [per level], "depth": [per level]}``, RMS of the raw residuals (intensity, m)
        at each level's solution, index 0 = finest (NaN where a level had none or was not run).
    residual_scale: ``{"photometric": σ_I, "depth": σ_D}``, robust scales ``1.4826 · median |r|`` (intensity, m)
        at the finest level's solution (NaN when there is none), the statistic the failure test uses.
    inlier_ratio, valid_ratio: at the finest level (see the module docstring); valid_pixels: their count.
    iterations: Gauss–Newton iterations per level (index 0 = finest); converged: the finest level met the step
        tolerance. ok / reason: failure detection (``reason`` is ``""`` when ok).
    information: ``[6, 6]`` float64 Gauss–Newton Hessian ``JᵀWJ`` of the normalised residuals at the solution,
        the brightness parameters marginalised out (Schur complement), for the twist ``ε = (ρ, ω)`` of
        ``T_ref_cur_true = T_ref_cur · exp(ε)`` (units 1/m², 1/rad²). Pixels are treated as independent, so it is
        optimistic; scale it before mixing it with other kinds of edges.
    time_s: wall-clock seconds of the call.
    """

    T_ref_cur: np.ndarray
    affine: tuple[float, float]
    residual_rms: dict[str, list[float]]
    residual_scale: dict[str, float]
    inlier_ratio: float
    valid_ratio: float
    valid_pixels: int
    iterations: list[int]
    converged: bool
    ok: bool
    reason: str
    information: np.ndarray
    time_s: float


@dataclass
class _Level:
    """Selected reference pixels of one level: points ``X [N, 3]`` (reference camera, m) and intensities
    ``I [N]``."""

    X: torch.Tensor
    I: torch.Tensor
    idx: torch.Tensor  # [N] int64: the pixels' flat indices in the level


def _select_pixels(ref: TrackFrame, level: int, cfg: TrackingConfig) -> _Level:
    """Reference pixels with depth in range; above ``max_pixels``, a strided subset favouring high gradients."""
    key = (level, cfg.min_depth_m, cfg.max_depth_m, cfg.min_gradient, cfg.max_pixels, cfg.edge_margin_px)
    hit = ref._selection.get(key)
    if hit is not None:
        return hit
    d = ref.depth[level]  # type: ignore[index]
    H, W = d.shape
    valid = (d >= cfg.min_depth_m) & (d <= cfg.max_depth_m)
    if cfg.edge_margin_px > 0:
        # pixels within edge_margin_px of a depth edge or hole: their back-projection is unreliable
        edge = 1.0 - ref.stack[level][:, 6:7]
        r = int(cfg.edge_margin_px)
        near_edge = F.max_pool2d(edge, 2 * r + 1, stride=1, padding=r)[0, 0] > 0
        valid = valid & ~near_edge
    idx = torch.nonzero(valid.reshape(-1))[:, 0]
    if idx.numel() > cfg.max_pixels:
        g = torch.sqrt(ref.grad_x[level] ** 2 + ref.grad_y[level] ** 2).reshape(-1)[idx]
        thr = cfg.min_gradient * (2.0 ** level)  # a coarser pixel spans 2^l finer ones
        hi, lo = idx[g >= thr], idx[g < thr]
        n_hi = min(hi.numel(), (3 * cfg.max_pixels) // 4)
        n_lo = min(lo.numel(), cfg.max_pixels - n_hi)
        n_hi = min(hi.numel(), cfg.max_pixels - n_lo)

        def strided(v: torch.Tensor, n: int) -> torch.Tensor:
            if n >= v.numel():
                return v
            pos = torch.floor(torch.arange(n, device=v.device, dtype=torch.float64) * (v.numel() / n)).long()
            return v[pos]

        idx = torch.sort(torch.cat([strided(hi, n_hi), strided(lo, n_lo)])).values
    K = ref.K[level]
    u = (idx % W).to(ref.dtype)
    v = torch.div(idx, W, rounding_mode="floor").to(ref.dtype)
    z = d.reshape(-1)[idx]
    X = torch.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    out = _Level(X=X.contiguous(), I=ref.gray[level].reshape(-1)[idx].contiguous(), idx=idx)
    ref._selection[key] = out
    return out


@dataclass
class _Eval:
    """Residuals of one linearisation point (all ``[n]`` over the selected pixels; masks ``bool [n]``)."""

    r_I: torch.Tensor
    m_I: torch.Tensor
    r_D: torch.Tensor
    m_D: torch.Tensor
    P: torch.Tensor
    samples: torch.Tensor
    Z: torch.Tensor
    Dc: torch.Tensor  # current depth at the warped pixels, 1 / (sampled inverse depth) [m] (0 without depth)
    dscale: torch.Tensor  # depth-noise model Z'^p: r_D / dscale is the residual scaled to 1 m


def _evaluate(sel: _Level, cur: TrackFrame, level: int, M: np.ndarray, ab: np.ndarray, cfg: TrackingConfig,
              use_depth: bool) -> _Eval:
    """Warp the reference points with ``M = T_cur_ref`` and compute both residuals and the sample stack."""
    dev, dt = cur.device, cur.dtype
    Mt = torch.as_tensor(M, dtype=dt, device=dev)
    P = sel.X @ Mt[:3, :3].T + Mt[:3, 3]
    Kc = cur.K[level]
    H, W = cur.shape(level)
    Z = P[:, 2]
    zs = Z.clamp_min(1e-6)
    u = Kc[0, 0] * P[:, 0] / zs + Kc[0, 2]
    v = Kc[1, 1] * P[:, 1] / zs + Kc[1, 2]
    inside = (Z > cfg.min_depth_m) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    grid = torch.stack([u * (2.0 / max(W - 1, 1)) - 1.0, v * (2.0 / max(H - 1, 1)) - 1.0], -1)
    s = F.grid_sample(cur.stack[level], grid[None, None], mode="bilinear", padding_mode="border",
                      align_corners=True)[0, :, 0]  # [7, n]
    r_I = s[0] - (ab[0] * sel.I + ab[1])
    m_I = inside
    if use_depth:
        ok = s[6] > 0.999
        Dc = torch.where(ok, 1.0 / torch.where(ok, s[3], torch.ones_like(s[3])), torch.zeros_like(s[3]))
        m_D = inside & ok & (Dc >= cfg.min_depth_m) & (Dc <= cfg.max_depth_m)
        r_D = Dc - Z
    else:
        m_D = torch.zeros_like(inside)
        r_D = torch.zeros_like(r_I)
        Dc = torch.zeros_like(r_I)
    dscale = zs.pow(cfg.depth_noise_power) if cfg.depth_noise_power != 0 else torch.ones_like(zs)
    return _Eval(r_I=r_I, m_I=m_I, r_D=r_D, m_D=m_D, P=P, samples=s, Z=Z, Dc=Dc, dscale=dscale)


def _depth_residual_grad(e: _Eval, m: torch.Tensor, K: np.ndarray) -> torch.Tensor:
    """``[n, 3]``: ``g`` of ``∂r_D/∂δ = (g, P × g)`` over the pixels ``m``: ``(∇D_cur)ᵀ ∂π/∂P − e_z`` with the image
    gradient of the current depth ``∇D_cur = −D_cur² ∇ρ_cur`` (``ρ`` = inverse depth, the sampled channel)."""
    s = e.samples[:, m]
    d2 = e.Dc[m] ** 2
    g = _proj_grad(-d2 * s[4], -d2 * s[5], e.P[m], K)
    g[:, 2] -= 1.0
    return g


def _pose_jac(g: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
    """``[n, 6]`` rows ``(g, P × g)`` for ``g [n, 3]`` (see the module docstring)."""
    return torch.cat([g, torch.cross(P, g, dim=1)], 1)


def _proj_grad(gu: torch.Tensor, gv: torch.Tensor, P: torch.Tensor, K: np.ndarray) -> torch.Tensor:
    """``[n, 3]``: ``(gu, gv) · ∂π/∂P`` with ``∂π/∂P = [[fx/Z, 0, −fx X/Z²], [0, fy/Z, −fy Y/Z²]]``."""
    iz = 1.0 / P[:, 2].clamp_min(1e-6)
    A = gu * K[0, 0] * iz
    B = gv * K[1, 1] * iz
    C = -(A * P[:, 0] + B * P[:, 1]) * iz
    return torch.stack([A, B, C], 1)


class _Scales:
    def __init__(self, sI: float, sD: float):
        self.sI, self.sD = sI, sD


def _cost(e: _Eval, sc: _Scales, cfg: TrackingConfig) -> float:
    c = 0.0
    if cfg.photometric_weight > 0 and bool(e.m_I.any()):
        x = e.r_I[e.m_I] / sc.sI
        c += cfg.photometric_weight * float(robust_cost(x, cfg.kernel, cfg.huber_k_photometric, cfg.student_t_nu).sum())
    if cfg.depth_weight > 0 and bool(e.m_D.any()):
        x = e.r_D[e.m_D] / (sc.sD * e.dscale[e.m_D])
        c += cfg.depth_weight * float(robust_cost(x, cfg.kernel, cfg.huber_k_depth, cfg.student_t_nu).sum())
    return c


def _normal_equations(e: _Eval, sel: _Level, cur: TrackFrame, level: int, sc: _Scales, cfg: TrackingConfig
                      ) -> tuple[np.ndarray, np.ndarray]:
    """``(H [8, 8], g [8])`` over (δ, a, b) of the weighted normalised residuals (float64, CPU)."""
    K = cur.K[level]
    Hs = torch.zeros(8, 8, dtype=torch.float64)
    gs = torch.zeros(8, dtype=torch.float64)
    if cfg.photometric_weight > 0 and bool(e.m_I.any()):
        m = e.m_I
        s = e.samples[:, m]
        P = e.P[m]
        J = torch.empty(P.shape[0], 8, dtype=P.dtype, device=P.device)
        J[:, :6] = _pose_jac(_proj_grad(s[1], s[2], P, K), P)
        J[:, 6] = -sel.I[m]
        J[:, 7] = -1.0
        J = J / sc.sI
        x = e.r_I[m] / sc.sI
        w = cfg.photometric_weight * robust_weights(x, cfg.kernel, cfg.huber_k_photometric, cfg.student_t_nu)
        Jd = J.double()
        Hs += (Jd * w.double()[:, None]).T.matmul(Jd).cpu()
        gs += Jd.T.matmul((w * x).double()).cpu()
    if cfg.depth_weight > 0 and bool(e.m_D.any()):
        m = e.m_D
        P = e.P[m]
        ds = sc.sD * e.dscale[m]
        J6 = _pose_jac(_depth_residual_grad(e, m, K), P) / ds[:, None]
        x = e.r_D[m] / ds
        w = cfg.depth_weight * robust_weights(x, cfg.kernel, cfg.huber_k_depth, cfg.student_t_nu)
        Jd = J6.double()
        Hs[:6, :6] += (Jd * w.double()[:, None]).T.matmul(Jd).cpu()
        gs[:6] += Jd.T.matmul((w * x).double()).cpu()
    return Hs.numpy(), gs.numpy()


def _rms(r: torch.Tensor, m: torch.Tensor) -> float:
    return float(torch.sqrt((r[m] ** 2).mean())) if bool(m.any()) else float("nan")


def _scale(median: float | None, floor: float) -> float:
    """:func:`robust_scale` from the median of ``|r|`` (``None``: no residual)."""
    return float(floor) if median is None else max(_MAD_TO_SIGMA * median, float(floor))


class _TorchOps:
    """One level's per-iteration work — warp and residuals, robust scales, cost, normal equations — in torch on
    any device: the reference implementation (and the path on CUDA, in float64, or without the native kernel)."""

    name = "torch"

    def evaluate(self, sel: _Level, cur: TrackFrame, level: int, M: np.ndarray, ab: np.ndarray,
                 cfg: TrackingConfig, use_depth: bool) -> _Eval:
        return _evaluate(sel, cur, level, M, ab, cfg, use_depth)

    def medians(self, e: _Eval, use_depth: bool) -> tuple[float | None, float | None]:
        """Medians of ``|r_I|`` over ``m_I`` and of ``|r_D / dscale|`` over ``m_D`` (None where empty)."""
        mI = float(e.r_I[e.m_I].abs().median()) if bool(e.m_I.any()) else None
        mD = None
        if use_depth and bool(e.m_D.any()):
            mD = float((e.r_D / e.dscale)[e.m_D].abs().median())
        return mI, mD

    def cost(self, e: _Eval, sc: _Scales, cfg: TrackingConfig) -> float:
        return _cost(e, sc, cfg)

    def normal_equations(self, e: _Eval, sel: _Level, cur: TrackFrame, level: int, sc: _Scales,
                         cfg: TrackingConfig) -> tuple[np.ndarray, np.ndarray]:
        return _normal_equations(e, sel, cur, level, sc, cfg)

    def fields(self, e: _Eval) -> _Eval:
        """The evaluation as :class:`_Eval` tensors (for the per-level statistics)."""
        return e


class _NativeOps(_TorchOps):
    """The same work in one pass per call of the native kernel (``blurbench/native/track.cpp``; CPU, float32):
    the torch path costs ~60 small tensor operations per iteration, whose overhead dominates at a few thousand
    pixels. Agrees with :class:`_TorchOps` to rounding (tests/test_track_native.py)."""

    name = "native"

    def __init__(self, mod: Any):
        self.mod = mod

    def evaluate(self, sel, cur, level, M, ab, cfg, use_depth):
        K = cur.K[level]
        return self.mod.evaluate(sel.X, sel.I, cur.stack[level], float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                                 float(K[1, 2]), [float(v) for v in np.asarray(M)[:3].reshape(-1)], float(ab[0]),
                                 float(ab[1]), float(cfg.min_depth_m), float(cfg.max_depth_m), bool(use_depth),
                                 float(cfg.depth_noise_power))

    def medians(self, e, use_depth):
        mI, mD = self.mod.medians(e, bool(use_depth))
        return (None if mI < 0 else mI), (None if mD < 0 else mD)

    def cost(self, e, sc, cfg):
        return self.mod.cost(e, sc.sI, sc.sD, cfg.photometric_weight, cfg.depth_weight, _KERNEL_CODES[cfg.kernel],
                             cfg.huber_k_photometric, cfg.huber_k_depth, cfg.student_t_nu)

    def normal_equations(self, e, sel, cur, level, sc, cfg):
        K = cur.K[level]
        v = np.asarray(self.mod.normal_equations(e, sel.I, sc.sI, sc.sD, cfg.photometric_weight, cfg.depth_weight,
                                                 _KERNEL_CODES[cfg.kernel], cfg.huber_k_photometric,
                                                 cfg.huber_k_depth, cfg.student_t_nu, float(K[0, 0]),
                                                 float(K[1, 1])))
        return v[:64].reshape(8, 8), v[64:]

    def fields(self, e):
        return _Eval(r_I=e[:, 0], m_I=e[:, 1] > 0.5, r_D=e[:, 2], m_D=e[:, 3] > 0.5, P=e[:, 4:7], samples=None,
                     Z=e[:, 6], Dc=e[:, 11], dscale=e[:, 12])


_KERNEL_CODES = {"huber": 0, "student_t": 1}


def tracking_ops(frame: TrackFrame, implementation: str = "auto") -> _TorchOps:
    """The implementation :func:`track` uses for frames like ``frame`` (``TrackingConfig.implementation``):
    ``auto`` — the native kernel for CPU float32 frames when it can be had (:func:`blurbench.native.load_track`;
    ``BLURBENCH_NATIVE=0`` disables it), else torch; ``torch`` — the torch reference."""
    if implementation == "auto" and frame.device.type == "cpu" and frame.dtype == torch.float32:
        from ..native import load_track

        mod = load_track()
        if mod is not None:
            return _NativeOps(mod)
    return _TorchOps()


def track(ref: TrackFrame, cur: TrackFrame, T_ref_cur_init: np.ndarray | None = None,
          cfg: TrackingConfig | None = None) -> TrackResult:
    """Align ``cur`` to ``ref`` (see the module docstring for the model, the solver and the conventions).

    ref: the reference frame (needs depth: its pixels are lifted to 3D); cur: the current frame (its depth feeds
    the geometric term; without depth only the photometric term is used). Both from :func:`prepare_frame` on the
    same device and dtype, with at least ``cfg.levels`` levels. T_ref_cur_init: ``[4, 4]`` initial guess
    (default identity), e.g. the constant-velocity prediction. Returns a :class:`TrackResult`.
    """
    t0 = time.perf_counter()
    cfg = cfg or TrackingConfig()
    if ref.depth is None:
        raise BlurbenchError("track: the reference frame has no depth; dense RGB-D tracking lifts reference pixels "
                             "with their depth (prepare the keyframe or rendered frame with depth_m)")
    nlev = cfg.levels
    if ref.levels < nlev or cur.levels < nlev:
        raise ConfigError(f"track: cfg.levels={nlev} but the frames have {ref.levels} and {cur.levels} pyramid "
                          "levels; prepare them with levels >= cfg.levels")
    if ref.device != cur.device or ref.dtype != cur.dtype:
        raise ConfigError(f"track: frames on different devices/dtypes ({ref.device}/{ref.dtype} vs "
                          f"{cur.device}/{cur.dtype})")
    if ref.encoding != cur.encoding:
        raise ConfigError(f"track: frames use different intensity encodings ({ref.encoding} vs {cur.encoding})")
    # projected onto SE(3): rounding drift would otherwise compound in chains
    T0 = np.eye(4) if T_ref_cur_init is None else check_rigid(T_ref_cur_init, "track: T_ref_cur_init", project=True)
    M = invert_T(T0)  # T_cur_ref, the parameter the increments act on
    ab = np.array([1.0, 0.0])
    use_depth = cur.depth is not None and cfg.depth_weight > 0
    n_par = 8 if cfg.affine_brightness else 6
    rms_I = [float("nan")] * nlev
    rms_D = [float("nan")] * nlev
    iters = [0] * nlev
    converged = False
    info = np.zeros((6, 6))
    ops = tracking_ops(cur, cfg.implementation)
    last: Any = None
    sel0: _Level | None = None
    with torch.no_grad():
        for level in range(nlev - 1, -1, -1):
            sel = _select_pixels(ref, level, cfg)
            if sel.X.shape[0] == 0:
                continue
            lam = cfg.lm_lambda_init
            e = ops.evaluate(sel, cur, level, M, ab, cfg, use_depth)
            level_conv = False
            n_it = 0
            while n_it < cfg.iterations_at(level):
                n_it += 1
                mI, mD = ops.medians(e, use_depth)
                sc = _Scales(_scale(mI, cfg.sigma_floor_photometric),
                             _scale(mD, cfg.sigma_floor_depth_m) if use_depth else 1.0)
                Hm, g = ops.normal_equations(e, sel, cur, level, sc, cfg)
                Hm, g = Hm[:n_par, :n_par], g[:n_par]
                if not np.any(Hm):
                    break
                c0 = ops.cost(e, sc, cfg)
                accepted = False
                while lam <= cfg.lm_lambda_max:
                    A = Hm + lam * np.diag(np.diag(Hm)) + 1e-12 * np.eye(n_par)
                    try:
                        step = -np.linalg.solve(A, g)
                    except np.linalg.LinAlgError:
                        lam *= 10.0
                        continue
                    M_new = se3_exp(step[:6]) @ M
                    ab_new = ab + (np.concatenate([step[6:], np.zeros(2 - len(step[6:]))]))
                    e_new = ops.evaluate(sel, cur, level, M_new, ab_new, cfg, use_depth)
                    if ops.cost(e_new, sc, cfg) <= c0:
                        M, ab, e = M_new, ab_new, e_new
                        lam = max(lam / 10.0, 1e-12)
                        accepted = True
                        break
                    lam *= 10.0
                if not accepted:
                    level_conv = True  # no descent direction left at this level
                    break
                if (np.linalg.norm(step[:3]) < cfg.tol_translation_m and
                        np.linalg.norm(step[3:6]) < cfg.tol_rotation_rad):
                    level_conv = True
                    break
            iters[level] = n_it
            ef = ops.fields(e)
            rms_I[level] = _rms(ef.r_I, ef.m_I)
            rms_D[level] = _rms(ef.r_D, ef.m_D) if use_depth else float("nan")
            if level == 0:
                converged = level_conv
                last, sel0 = e, sel
        scale_I = scale_D = float("nan")
        lf = None if last is None else ops.fields(last)  # the finest level's solution, as tensors
        if lf is not None and sel0 is not None:
            mI, mD = ops.medians(last, use_depth)
            scale_I = _MAD_TO_SIGMA * mI if mI is not None else float("nan")
            scale_D = robust_scale(lf.r_D[lf.m_D], 0.0) if use_depth and bool(lf.m_D.any()) else float("nan")
            sc = _Scales(_scale(mI, cfg.sigma_floor_photometric),
                         _scale(mD, cfg.sigma_floor_depth_m) if use_depth else 1.0)
            Hm, _ = ops.normal_equations(last, sel0, cur, 0, sc, cfg)
            Hm = Hm[:n_par, :n_par]
            if n_par == 8:
                Hpp, Hpa, Haa = Hm[:6, :6], Hm[:6, 6:], Hm[6:, 6:]
                try:
                    info = Hpp - Hpa @ np.linalg.solve(Haa, Hpa.T)
                except np.linalg.LinAlgError:
                    info = Hpp
            else:
                info = Hm
            info = 0.5 * (info + info.T)

    T_ref_cur = invert_T(M)
    # failure detection at the finest level
    reasons = []
    n_sel = 0 if sel0 is None else int(sel0.X.shape[0])
    if last is None:
        valid_px, valid_ratio, inlier_ratio = 0, 0.0, 0.0
        reasons.append("no reference pixel with valid depth at the finest level")
    else:
        valid_px = int(lf.m_I.sum())
        valid_ratio = valid_px / max(n_sel, 1)
        inl = lf.m_I & (lf.r_I.abs() <= cfg.inlier_photometric)
        if use_depth:
            bound = cfg.inlier_depth_m + cfg.inlier_depth_rel * lf.Z.abs()
            inl = inl & (~lf.m_D | (lf.r_D.abs() <= bound))
        inlier_ratio = float(inl.sum()) / max(valid_px, 1)
        if valid_px < cfg.min_valid_pixels:
            reasons.append(f"{valid_px} valid pixels < min_valid_pixels={cfg.min_valid_pixels}")
        if valid_ratio < cfg.min_valid_ratio:
            reasons.append(f"valid ratio {valid_ratio:.2f} < min_valid_ratio={cfg.min_valid_ratio}")
        if inlier_ratio < cfg.min_inlier_ratio:
            reasons.append(f"inlier ratio {inlier_ratio:.2f} < min_inlier_ratio={cfg.min_inlier_ratio}")
        if scale_I > cfg.max_scale_photometric:
            reasons.append(f"photometric residual scale {scale_I:.3f} > max_scale_photometric="
                           f"{cfg.max_scale_photometric}")
        if use_depth and scale_D > cfg.max_scale_depth_m:
            reasons.append(f"depth residual scale {scale_D:.3f} m > max_scale_depth_m={cfg.max_scale_depth_m}")
    if not np.all(np.isfinite(T_ref_cur)):
        reasons.append("non-finite pose")
    else:
        dt = float(np.linalg.norm(T_ref_cur[:3, 3]))
        dr = rotation_angle_deg(T_ref_cur[:3, :3])
        if dt > cfg.max_translation_m:
            reasons.append(f"translation {dt:.3f} m > max_translation_m={cfg.max_translation_m}")
        if dr > cfg.max_rotation_deg:
            reasons.append(f"rotation {dr:.1f} deg > max_rotation_deg={cfg.max_rotation_deg}")
    return TrackResult(T_ref_cur=T_ref_cur, affine=(float(ab[0]), float(ab[1])),
                       residual_rms={"photometric": rms_I, "depth": rms_D},
                       residual_scale={"photometric": scale_I, "depth": scale_D}, inlier_ratio=inlier_ratio,
                       valid_ratio=valid_ratio, valid_pixels=valid_px, iterations=iters, converged=converged,
                       ok=not reasons, reason="; ".join(reasons), information=info,
                       time_s=time.perf_counter() - t0)


# ----------------------------------------------------------------------------------------------------------------
# sequence helpers


def resize_depth(depth_m: np.ndarray, width: int, height: int) -> np.ndarray:
    """``[H, W]`` depth (m, 0 = invalid) -> ``[height, width]``: repeated valid-aware 2×2 block means
    (:func:`downsample_depth`) for power-of-two reductions, nearest neighbour otherwise (never averaging invalid
    pixels into valid ones)."""
    d = np.asarray(depth_m, dtype=np.float32)
    H, W = d.shape
    if (W, H) == (width, height):
        return d
    t = torch.from_numpy(np.ascontiguousarray(d))
    while t.shape[1] // 2 >= width and t.shape[0] // 2 >= height and t.shape[1] % 2 == 0 and t.shape[0] % 2 == 0:
        t = downsample_depth(t)
    d = t.numpy()
    if d.shape != (height, width):
        d = cv2.resize(d, (width, height), interpolation=cv2.INTER_NEAREST)
    return d


def frame_arrays(frame: Any, width: int | None = None, height: int | None = None
                 ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """A dataset frame at ``width × height`` (default: native): ``(rgb_linear [h, w, 3] float32 linear light,
    depth_m [h, w] float32 m or None, K [3, 3] float64)``. Colour is resized by area averaging in linear light,
    depth by :func:`resize_depth`, intrinsics by ``Intrinsics.scaled``."""
    k = frame.intrinsics
    w = k.width if width is None else int(width)
    h = k.height if height is None else int(height)
    rgb = frame.rgb_linear()
    if rgb.shape[:2] != (h, w):
        rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    d = frame.depth_m()
    if d is not None:
        d = resize_depth(d, w, h)
    return rgb, d, k.scaled(w, h).K


def chain_odometry(seq: Any, cfg: TrackingConfig | None = None, width: int = 320, height: int = 240,
                   max_frames: int | None = None, device: str | torch.device | None = None,
                   stats: dict[str, Any] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Frame-to-frame dense RGB-D odometry over ``seq`` (a :class:`blurbench.datasets.Sequence` with depth).

    Every frame is tracked against the previous one at ``width × height`` with the constant-velocity prediction
    as the initial guess; a failed step (``ok == False``) takes the prediction instead. The trajectory starts at
    the first frame's ground-truth pose when it has one (identity otherwise). Returns ``(timestamps_s [N],
    T_wc [N, 4, 4] float64)``. ``stats`` (optional dict) receives ``frames``, ``failures``, ``seconds_per_frame``
    (preparation + tracking), ``track_seconds_mean`` and the per-step ``ok`` list.
    """
    cfg = cfg or TrackingConfig()
    n = len(seq) if max_frames is None else min(len(seq), int(max_frames))
    if n == 0:
        raise BlurbenchError("chain_odometry: the sequence has no frames")
    if not seq[0].has_depth:
        raise BlurbenchError(f"chain_odometry: sequence {getattr(seq, 'name', '?')} has no depth; dense RGB-D "
                             "odometry needs depth for every frame")
    dev = torch.device(device) if device is not None else torch.device("cpu")
    ts = np.array([seq[i].timestamp_s for i in range(n)], dtype=np.float64)
    T = np.zeros((n, 4, 4))
    T[0] = seq[0].T_wc if seq[0].T_wc is not None else np.eye(4)
    oks: list[bool] = []
    t_track = 0.0
    t_start = time.perf_counter()
    rgb, d, K = frame_arrays(seq[0], width, height)
    prev = prepare_frame(rgb, d, K, cfg.levels, dev)
    for i in range(1, n):
        rgb, d, K = frame_arrays(seq[i], width, height)
        if d is None:
            raise BlurbenchError(f"chain_odometry: frame {i} of {getattr(seq, 'name', '?')} has no depth")
        cur = prepare_frame(rgb, d, K, cfg.levels, dev)
        pred = predict_pose(T[i - 2] if i >= 2 else None, T[i - 1], ts[i - 2] if i >= 2 else None, ts[i - 1], ts[i])
        init = invert_T(T[i - 1]) @ pred
        res = track(prev, cur, init, cfg)
        t_track += res.time_s
        oks.append(res.ok)
        if res.ok:
            T[i] = T[i - 1] @ res.T_ref_cur
        else:
            log.debug("chain_odometry: frame %d: tracking failed (%s); constant velocity", i, res.reason)
            T[i] = pred
        T[i, :3, :3] = nearest_rotation(T[i, :3, :3])  # keep the chained product exactly rigid
        prev = cur
    total = time.perf_counter() - t_start
    if stats is not None:
        stats.update({"frames": n, "failures": int(sum(not o for o in oks)), "ok": oks,
                      "seconds_per_frame": total / max(n - 1, 1), "track_seconds_mean": t_track / max(n - 1, 1)})
    return ts, T

"""Physically grounded non-blind deblurring for the SLAM front end (BRIEF §3 "deblurred" frames).

The blur model (BRIEF §1, paper Eq. blur_formation, motion part): a blurry frame is the average, in **linear
light**, of the latent sharp images seen from ``S`` sub-poses spread over the exposure. The latent sharp image is
the one at **mid-exposure** (its pose is the frame's ground-truth pose), so every sub-image is a re-projection of
it and the blur is a spatially varying linear operator ``A`` on the latent image::

    B(p) = (1/S) Σ_s  L( field[s, p] )            (bilinear sampling of the latent image L)

``field[s, y, x] = (x', y')`` is where, in the mid-exposure image, pixel ``(x, y)`` of sub-camera ``s`` looks:
the pixel's ray in sub-camera ``s`` at the depth that the mid-exposure depth map gives at ``(x, y)``, moved into
the mid-exposure camera and projected, ``π(K · T_c_mid_c_s · d(x, y) K⁻¹ [x, y, 1]ᵀ)``. For a pure rotation the
depth drops out and the field is exact; otherwise using the depth at the same pixel (not at the moved one) is a
second-order approximation (depth gradient × displacement). Sub-instants follow the synthesis' midpoint rule
``u_s = (s + 0.5) / S`` in the exposure ``[0, 1]``; sub-poses are interpolated start → mid (identity) → end with
SLERP on rotation and linear translation (both from the motion model, :func:`blurbench.motion.exposure_instants`
and :func:`blurbench.motion.subframe_poses`).

Pieces:

- :func:`motion_blur_field` — the field from depth, intrinsics and the start/end poses of the exposure (the
  tracker's velocity × exposure, see :func:`blurbench.motion.exposure_poses`);
- :func:`blur_with_field` — the forward operator with ``torch.nn.functional.grid_sample`` (the reference);
  :class:`FieldBlurOperator` — the same operator as a sparse gather (``A``) with its exact adjoint as a scatter
  (``Aᵀ``), which Richardson–Lucy needs; tests check it against the reference and ``<Ax, y> = <x, Aᵀy>``;
- :func:`kernel_from_field` — a spatially uniform PSF summarising a field (the median displacement per
  sub-instant) for the FFT path;
- deblurrers behind one protocol and a registry (:func:`create_deblurrer`): ``richardson_lucy`` (default, RL with
  total-variation regularisation on the spatially varying operator), ``wiener`` (uniform kernel, FFT),
  ``onnx`` (a trained network through onnxruntime) and ``none``.

Image borders: sampling positions outside the image are clamped to the border pixel (``padding_mode="border"``),
so ``A`` is row-stochastic (``A·1 = 1``): a flat image stays flat, which Richardson–Lucy relies on.

Conventions: images ``[H, W, 3]`` (or ``[3, H, W]`` where stated) float32 linear light in [0, 1]; depth ``[H, W]``
float32 metres, 0 = invalid; ``K`` ``[3, 3]`` pixels (pixel centres at integer coordinates); poses ``T_a_b`` map
points from frame ``b`` to frame ``a`` (OpenCV camera axes). Everything in torch runs on any device.
"""

from __future__ import annotations

import difflib
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import BlurbenchError, ConfigError, DataFormatError, DataMissingError
from ..geometry import check_rigid, invert_T
from ..motion import exposure_instants, subframe_poses
from .config import LearnedOptions, OnnxOptions, RichardsonLucyOptions, WienerOptions

# ----------------------------------------------------------------------------------------------------------------
# exposure sub-poses and the blur field


def _fill_depth(depth_m: np.ndarray | torch.Tensor | None, shape_hw: tuple[int, int] | None,
                fallback_depth_m: float | None) -> np.ndarray:
    if depth_m is None:
        if fallback_depth_m is None or shape_hw is None:
            raise ConfigError("motion_blur_field: no depth map given; pass fallback_depth_m (metres) and shape_hw")
        return np.full(shape_hw, float(fallback_depth_m), np.float64)
    d = depth_m.detach().cpu().numpy() if isinstance(depth_m, torch.Tensor) else np.asarray(depth_m)
    if d.ndim != 2:
        raise ConfigError(f"depth_m must be [H, W] metres, got shape {d.shape}")
    d = d.astype(np.float64)
    valid = np.isfinite(d) & (d > 0)
    if valid.all():
        return d
    if fallback_depth_m is None:
        if not valid.any():
            raise ConfigError("motion_blur_field: the depth map has no valid pixel (all 0 / NaN); pass "
                              "fallback_depth_m (metres)")
        fallback_depth_m = float(np.median(d[valid]))
    if not (np.isfinite(fallback_depth_m) and fallback_depth_m > 0):
        raise ConfigError(f"fallback_depth_m must be a positive number of metres, got {fallback_depth_m}")
    return np.where(valid, d, float(fallback_depth_m))


def _project(d: np.ndarray, Kd: np.ndarray, T_mid_s: np.ndarray, dev: torch.device) -> torch.Tensor:
    """``π(K · T_mid_s[s] · d · K⁻¹ [x, y, 1]ᵀ)`` for every pixel and pose: ``[S, H, W, 2]`` float32."""
    H, W = d.shape
    dt = torch.float64 if dev.type == "cpu" else torch.float32
    ys, xs = torch.meshgrid(torch.arange(H, device=dev, dtype=dt), torch.arange(W, device=dev, dtype=dt),
                            indexing="ij")
    Kt = torch.as_tensor(Kd, device=dev, dtype=dt)
    pix = torch.stack([xs, ys, torch.ones_like(xs)], -1)  # [H, W, 3]
    X = (pix @ torch.linalg.inv(Kt).T) * torch.as_tensor(d, device=dev, dtype=dt)[..., None]  # sub-camera s
    T = torch.as_tensor(T_mid_s, device=dev, dtype=dt)
    Xm = torch.einsum("sij,hwj->shwi", T[:, :3, :3], X) + T[:, None, None, :3, 3]  # [S, H, W, 3] mid camera
    z = Xm[..., 2]
    uvw = Xm @ Kt.T
    ok = z > 1e-6
    zs = torch.where(ok, uvw[..., 2], torch.ones_like(z))
    field = torch.stack([uvw[..., 0] / zs, uvw[..., 1] / zs], -1)
    field = torch.where(ok[..., None], field, pix[None, ..., :2].expand_as(field))
    return field.to(torch.float32)


def auto_samples(path_length_px: float, max_samples: int = 25) -> int:
    """Sub-instants for a blur path of ``path_length_px`` pixels: about one per pixel (so the sampled path is
    dense enough for bilinear taps), odd (one sample at mid-exposure), at least 3 and at most ``max_samples``."""
    n = int(math.ceil(max(float(path_length_px), 0.0))) + 1
    n = max(3, min(int(max_samples), n))
    return n if n % 2 else n + 1 if n + 1 <= max_samples else n - 1


def motion_blur_field(depth_m: np.ndarray | torch.Tensor | None, K: np.ndarray, T_c_start_c_mid: np.ndarray,
                      T_c_end_c_mid: np.ndarray, n_samples: int | None = 9, fallback_depth_m: float | None = None,
                      shape_hw: tuple[int, int] | None = None, device: str | torch.device = "cpu",
                      max_samples: int = 25) -> torch.Tensor:
    """Per-pixel sampling positions of the exposure: ``[S, H, W, 2]`` float32 pixel coordinates ``(x, y)``.

    depth_m: ``[H, W]`` float32 metres of the **mid-exposure** frame (0 / NaN = invalid), or None (then
    ``fallback_depth_m`` and ``shape_hw`` are required). Invalid pixels use ``fallback_depth_m``; when that is None,
    the median of the valid depths (a plane at the scene's typical distance: right for rotation, which does not
    depend on depth, and the least-biased guess for translation).
    K: ``[3, 3]`` intrinsics in pixels of this image size. T_c_start_c_mid, T_c_end_c_mid: ``[4, 4]`` poses of the
    exposure start/end cameras relative to the mid-exposure camera (points mid → start/end), metres.
    n_samples: sub-instants S (midpoint rule, :func:`blurbench.motion.exposure_instants`); None:
    :func:`auto_samples` of the longest blur path in the image (start → mid → end), capped at ``max_samples``.

    ``field[s, y, x]`` is where pixel ``(x, y)`` of sub-camera ``s`` looks in the mid-exposure (latent sharp) image:
    ``π(K · T_c_mid_c_s · d(x, y) · K⁻¹ [x, y, 1]ᵀ)`` (see the module docstring). Points that would land behind
    the mid camera keep their own position (no motion). ``field - grid`` is the blur displacement per sample.
    """
    Kd = np.asarray(K, dtype=np.float64)
    if Kd.shape != (3, 3):
        raise ConfigError(f"K must be [3, 3], got {Kd.shape}")
    d = _fill_depth(depth_m, shape_hw, fallback_depth_m)
    dev = torch.device(device)
    if n_samples is None:
        ends = np.stack([invert_T(check_rigid(T_c_start_c_mid, "motion_blur_field: T_c_start_c_mid")),
                         invert_T(check_rigid(T_c_end_c_mid, "motion_blur_field: T_c_end_c_mid"))])
        e = _project(d, Kd, ends, dev)
        grid = pixel_grid(*d.shape, device=dev)
        length = float(((e - grid[None]) ** 2).sum(-1).sqrt().sum(0).max())
        n_samples = auto_samples(length, max_samples)
    T_c_s_c_mid = subframe_poses(T_c_start_c_mid, T_c_end_c_mid, n_samples, "midpoint")
    T_mid_s = np.stack([invert_T(T) for T in T_c_s_c_mid])  # [S, 4, 4] points sub-camera s -> mid
    return _project(d, Kd, T_mid_s, dev)


def pixel_grid(height: int, width: int, device: str | torch.device = "cpu") -> torch.Tensor:
    """``[H, W, 2]`` float32 pixel coordinates ``(x, y)`` of every pixel (the zero-motion field for one sample)."""
    ys, xs = torch.meshgrid(torch.arange(height, device=device, dtype=torch.float32),
                            torch.arange(width, device=device, dtype=torch.float32), indexing="ij")
    return torch.stack([xs, ys], -1)


def identity_field(height: int, width: int, n_samples: int = 1, device: str | torch.device = "cpu") -> torch.Tensor:
    """``[S, H, W, 2]`` field of no motion (every sample at the pixel itself)."""
    return pixel_grid(height, width, device)[None].repeat(int(n_samples), 1, 1, 1)


def uniform_field(height: int, width: int, displacements_px: np.ndarray,
                  device: str | torch.device = "cpu") -> torch.Tensor:
    """``[S, H, W, 2]`` field of a spatially uniform blur: sample ``s`` looks at ``(x, y) + displacements_px[s]``.

    ``displacements_px``: ``[S, 2]`` pixels ``(dx, dy)``. The blur is ``B(p) = mean_s L(p + d_s)``, i.e. a
    convolution with the PSF that has weight ``1/S`` at ``−d_s`` (:func:`kernel_from_field` recovers it).
    """
    d = torch.as_tensor(np.asarray(displacements_px, np.float32), device=device).reshape(-1, 2)
    return pixel_grid(height, width, device)[None] + d[:, None, None, :]


def _as_field(field, device=None) -> torch.Tensor:
    f = torch.as_tensor(field) if not isinstance(field, torch.Tensor) else field
    if f.ndim == 3 and f.shape[-1] == 2:
        f = f[None]
    if f.ndim != 4 or f.shape[-1] != 2:
        raise ConfigError(f"a blur field must be [S, H, W, 2] pixel positions, got shape {tuple(f.shape)}")
    f = f.to(torch.float32)
    return f.to(device) if device is not None else f


# ----------------------------------------------------------------------------------------------------------------
# the forward operator: reference (grid_sample) and the sparse gather/scatter pair


def _to_chw(img) -> tuple[torch.Tensor, str]:
    """Accept ``[H, W, 3]`` / ``[H, W]`` / ``[3, H, W]`` numpy or torch; return ``[C, H, W]`` float32 and the layout."""
    t = img if isinstance(img, torch.Tensor) else torch.as_tensor(np.ascontiguousarray(img))
    t = t.to(torch.float32) if not t.is_floating_point() or t.dtype == torch.float16 else t
    if t.ndim == 2:
        return t[None], "hw"
    if t.ndim != 3:
        raise ConfigError(f"image must be [H, W, 3], [3, H, W] or [H, W], got shape {tuple(t.shape)}")
    if t.shape[-1] in (1, 3) and t.shape[0] not in (1, 3):
        return t.permute(2, 0, 1), "hwc"
    if t.shape[0] in (1, 3):
        return t, "chw"
    if t.shape[-1] in (1, 3):
        return t.permute(2, 0, 1), "hwc"
    raise ConfigError(f"image must have 1 or 3 channels first or last, got shape {tuple(t.shape)}")


def _from_chw(t: torch.Tensor, layout: str) -> torch.Tensor:
    return t[0] if layout == "hw" else (t.permute(1, 2, 0) if layout == "hwc" else t)


def blur_with_field(img_linear, field) -> torch.Tensor:
    """Forward blur (reference implementation): the mean over the ``S`` samples of the image bilinearly sampled at
    ``field`` (``grid_sample``, ``align_corners=True`` so pixel centres sit at integer coordinates, positions
    outside the image clamped to the border).

    img_linear: ``[H, W, 3]``, ``[3, H, W]`` or ``[H, W]`` float (linear light), numpy or torch; field:
    ``[S, H, W, 2]`` pixel positions ``(x, y)`` (:func:`motion_blur_field`). Returns a torch tensor of the input's
    layout on the field's device. Differentiable in the image (and the field).
    """
    f = _as_field(field)
    x, layout = _to_chw(img_linear)
    x = x.to(f.device, torch.float32)
    C, H, W = x.shape
    if f.shape[1:3] != (H, W):
        raise ConfigError(f"field is {tuple(f.shape[1:3])} (H, W) but the image is {(H, W)}")
    grid = torch.stack([2 * f[..., 0] / max(W - 1, 1) - 1, 2 * f[..., 1] / max(H - 1, 1) - 1], -1)
    S = f.shape[0]
    out = F.grid_sample(x[None].expand(S, C, H, W), grid, mode="bilinear", padding_mode="border",
                        align_corners=True).mean(0)
    return _from_chw(out, layout)


def _csr(crow: torch.Tensor, col: torch.Tensor, val: torch.Tensor, n: int) -> torch.Tensor:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "sparse CSR support is in beta" (it is used here only for products)
        return torch.sparse_csr_tensor(crow, col, val, (n, n))


class FieldBlurOperator:
    """The blur of a field as an explicit sparse linear operator on ``[C, H, W]`` images (any device).

    Row ``p`` of ``A`` holds ``1/S`` times the 4 bilinear taps around each ``field[s, p]`` (positions clamped to the
    image, as in :func:`blur_with_field`, which it equals to float rounding). ``A`` and ``Aᵀ`` are both stored as
    CSR matrices, so :meth:`forward` and :meth:`adjoint` are one sparse-dense product each and the adjoint is the
    exact transpose (``<A x, y> = <x, Aᵀ y>``). Memory: ``4·S`` (index, weight) pairs per pixel, twice (about
    2 × 2.8 M for 320×240 and S = 9).
    """

    def __init__(self, field):
        f = _as_field(field)
        self.device = f.device
        S, H, W, _ = f.shape
        self.shape_hw = (H, W)
        x = f[..., 0].clamp(0, W - 1)
        y = f[..., 1].clamp(0, H - 1)
        x0 = x.floor().clamp(max=max(W - 2, 0))
        y0 = y.floor().clamp(max=max(H - 2, 0))
        ax = x - x0
        ay = y - y0
        x0 = x0.long()
        y0 = y0.long()
        x1 = (x0 + 1).clamp(max=W - 1)
        y1 = (y0 + 1).clamp(max=H - 1)
        n, m = H * W, 4 * S
        # taps grouped per output pixel (row-major CSR rows): [H·W, 4·S]
        col = torch.stack([y0 * W + x0, y0 * W + x1, y1 * W + x0, y1 * W + x1], -1)  # [S, H, W, 4]
        val = torch.stack([(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay], -1) / S
        col = col.permute(1, 2, 0, 3).reshape(-1)
        val = val.permute(1, 2, 0, 3).reshape(-1).to(torch.float32)
        crow = torch.arange(0, n * m + 1, m, device=self.device)
        self.A = _csr(crow, col, val, n)
        # Aᵀ: the same entries sorted by column (a stable counting order), rows and columns swapped
        if self.device.type == "cpu":
            order = torch.from_numpy(np.argsort(col.numpy(), kind="stable"))
        else:
            order = torch.argsort(col, stable=True)
        rows = torch.arange(n, device=self.device).repeat_interleave(m)
        crow_t = torch.zeros(n + 1, dtype=torch.long, device=self.device)
        crow_t[1:] = torch.cumsum(torch.bincount(col, minlength=n), 0)
        self.AT = _csr(crow_t, rows[order], val[order], n)
        self._ones_T: torch.Tensor | None = None

    @staticmethod
    def _apply(M: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        C = x.shape[0]
        return (M @ x.reshape(C, -1).T.contiguous()).T.reshape(x.shape)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``A x``: ``[C, H, W]`` float32 -> ``[C, H, W]``."""
        return self._apply(self.A, x)

    __call__ = forward

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        """``Aᵀ y``: ``[C, H, W]`` float32 -> ``[C, H, W]``."""
        return self._apply(self.AT, y)

    def adjoint_of_ones(self) -> torch.Tensor:
        """``Aᵀ 1`` as ``[1, H, W]`` (how much each latent pixel contributes in total; 1 away from borders for a
        uniform blur)."""
        if self._ones_T is None:
            H, W = self.shape_hw
            self._ones_T = self.adjoint(torch.ones(1, H, W, device=self.device))
        return self._ones_T


def kernel_from_field(field, size: int | None = None) -> np.ndarray:
    """A spatially uniform convolution PSF ``[k, k]`` float64 (sums to 1) summarising ``field``.

    Per sample ``s`` the median displacement ``d_s = median_p(field[s, p] − p)`` is taken; the blur
    ``B(p) = mean_s L(p + d_s)`` is the convolution ``B = L ⊛ k`` with ``k`` holding ``1/S`` at ``−d_s``
    (bilinearly splatted). ``size``: odd kernel side (default: just large enough, ``2·ceil(max |d|) + 1``).
    """
    f = _as_field(field).detach().cpu().double()
    S, H, W, _ = f.shape
    grid = pixel_grid(H, W).double()
    d = (f - grid[None]).reshape(S, -1, 2).median(dim=1).values.numpy()  # [S, 2]
    r = int(math.ceil(float(np.abs(d).max()))) if d.size else 0
    k = 2 * r + 1 if size is None else int(size)
    if k % 2 == 0 or k < 2 * r + 1:
        raise ConfigError(f"kernel size must be odd and ≥ {2 * r + 1} for this field, got {k}")
    psf = np.zeros((k, k))
    c = k // 2
    for dx, dy in -d:
        x, y = c + dx, c + dy
        x0, y0 = int(math.floor(x)), int(math.floor(y))
        ax, ay = x - x0, y - y0
        for xx, yy, wt in ((x0, y0, (1 - ax) * (1 - ay)), (x0 + 1, y0, ax * (1 - ay)), (x0, y0 + 1, (1 - ax) * ay),
                           (x0 + 1, y0 + 1, ax * ay)):
            if wt > 0:
                psf[yy, xx] += wt / S
    return psf


def line_kernel(length_px: float, angle_deg: float = 0.0, size: int | None = None, n_samples: int | None = None
                ) -> np.ndarray:
    """A linear-motion PSF ``[k, k]`` float64 (sums to 1): ``n_samples`` (default ``max(3, 2·ceil(length)+1)``)
    equally spaced points over a centred segment of ``length_px`` at ``angle_deg`` (0 = along +x, image y down),
    bilinearly splatted. Symmetric about its centre, so convolution and correlation with it agree."""
    n = int(n_samples or max(3, 2 * int(math.ceil(length_px)) + 1))
    t = exposure_instants(n, "midpoint") - 0.5
    a = math.radians(angle_deg)
    disp = np.stack([t * length_px * math.cos(a), t * length_px * math.sin(a)], -1)
    return kernel_from_field(uniform_field(1, 1, disp), size=size)


# ----------------------------------------------------------------------------------------------------------------
# deblurrers


@runtime_checkable
class Deblurrer(Protocol):
    """What the front end calls: ``deblur(rgb_linear [H, W, 3] float32 linear light in [0, 1], field [S, H, W, 2]
    or None, depth_m [H, W] or None) -> [H, W, 3] float32 linear light``. ``field`` is the per-pixel blur model
    (:func:`motion_blur_field`); a non-blind deblurrer with no field returns the image unchanged (the identity is
    the only kernel it knows); a learned one may ignore it."""

    name: str

    def deblur(self, rgb_linear: np.ndarray, field=None, depth_m: np.ndarray | None = None) -> np.ndarray: ...


def _check_rgb_linear(rgb_linear) -> np.ndarray:
    a = rgb_linear.detach().cpu().numpy() if isinstance(rgb_linear, torch.Tensor) else np.asarray(rgb_linear)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ConfigError(f"deblur expects an [H, W, 3] linear-light image, got shape {a.shape}")
    if a.dtype == np.uint8:
        raise ConfigError("deblur expects linear-light float32 (blurbench.color.srgb8_to_linear), got uint8 codes")
    return a.astype(np.float32, copy=False)


def tv_divergence(x: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """``div(∇x / |∇x|_ε)`` of a ``[C, H, W]`` image (colour-coupled: one gradient norm over the channels),
    forward differences for ∇ and backward ones for div (their adjoint), Neumann borders; the descent direction of
    total variation ``Σ_p sqrt(|∇x(p)|² + ε²)``."""
    gx = torch.zeros_like(x)
    gy = torch.zeros_like(x)
    gx[:, :, :-1] = x[:, :, 1:] - x[:, :, :-1]
    gy[:, :-1, :] = x[:, 1:, :] - x[:, :-1, :]
    norm = torch.sqrt((gx * gx + gy * gy).sum(0, keepdim=True) + eps * eps)
    px, py = gx / norm, gy / norm
    div = px.clone()
    div[:, :, 1:] -= px[:, :, :-1]
    div += py
    div[:, 1:, :] -= py[:, :-1, :]
    return div


def richardson_lucy_tv(blurry, operator: FieldBlurOperator, iterations: int = 30, tv_weight: float = 0.002,
                       eps: float = 1e-4, tv_eps: float = 1e-3, clip_max: float | None = 1.0) -> torch.Tensor:
    """Richardson–Lucy with total-variation regularisation (Dey et al., "Richardson–Lucy algorithm with total
    variation regularization for 3D confocal microscope deconvolution", Microsc. Res. Tech. 2006) on a spatially
    varying blur ``A``::

        x_{k+1} = x_k · Aᵀ( y / A x_k ) / ( Aᵀ1 − λ · div(∇x_k / |∇x_k|) )

    blurry: ``[C, H, W]`` float32 linear light (the observation ``y``; the initial guess ``x_0 = y``: a flat field
    stays flat). ``iterations``: fixed count (no stopping rule, so cost is predictable). ``tv_weight`` λ (0 =
    plain RL; Dey et al. use ~0.002 for unit-range data; the TV term is scale-free). The denominator is kept
    ≥ 0.5·Aᵀ1 for stability, values ≥ ``eps`` (RL's positivity) and ≤ ``clip_max`` (sensor range; None: no
    upper clip).
    """
    y = blurry.clamp_min(eps)
    x = y.clone()
    at1 = operator.adjoint_of_ones().clamp_min(1e-6)
    for _ in range(int(iterations)):
        ratio = y / operator.forward(x).clamp_min(eps)
        corr = operator.adjoint(ratio)
        if tv_weight > 0:
            denom = torch.maximum(at1 - tv_weight * tv_divergence(x, tv_eps), 0.5 * at1)
        else:
            denom = at1
        x = (x * corr / denom).clamp_min(eps)
        if clip_max is not None:
            x = x.clamp_max(clip_max)
    return x


@dataclass
class RichardsonLucyDeblurrer:
    """Non-blind RL-TV deconvolution with the per-pixel kernel of the field (:func:`richardson_lucy_tv`), in linear
    light, on ``device``. Without a field: the image unchanged. ``iterations``, ``tv_weight``: see
    :class:`~blurbench.slam.config.RichardsonLucyOptions` (their defaults are those)."""

    iterations: int = RichardsonLucyOptions.iterations
    tv_weight: float = RichardsonLucyOptions.tv_weight
    device: str = "cpu"
    name: str = "richardson_lucy"

    def __post_init__(self):
        if self.iterations < 0:
            raise ConfigError(f"richardson_lucy: iterations must be ≥ 0, got {self.iterations}")
        if self.tv_weight < 0:
            raise ConfigError(f"richardson_lucy: tv_weight must be ≥ 0, got {self.tv_weight}")

    def deblur(self, rgb_linear, field=None, depth_m=None) -> np.ndarray:
        img = _check_rgb_linear(rgb_linear)
        if field is None:
            return img.copy()
        f = _as_field(field, self.device)
        if tuple(f.shape[1:3]) != img.shape[:2]:
            raise ConfigError(f"field is {tuple(f.shape[1:3])} (H, W) but the image is {img.shape[:2]}")
        op = FieldBlurOperator(f)
        y = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).to(f.device)
        with torch.no_grad():
            x = richardson_lucy_tv(y, op, self.iterations, self.tv_weight)
        return x.permute(1, 2, 0).cpu().numpy().astype(np.float32)


def _psf_otf(psf: torch.Tensor, shape_hw: tuple[int, int]) -> torch.Tensor:
    """OTF of a centred PSF for an FFT of ``shape_hw`` (PSF centre moved to the origin)."""
    kh, kw = psf.shape
    pad = torch.zeros(shape_hw, dtype=psf.dtype, device=psf.device)
    pad[:kh, :kw] = psf
    pad = torch.roll(pad, shifts=(-(kh // 2), -(kw // 2)), dims=(0, 1))
    return torch.fft.rfft2(pad)


def _periodic_pad(a: np.ndarray, p: int, axis: int) -> np.ndarray:
    """Pad ``p`` samples on both sides of ``axis`` so that the result is continuous under wrap-around: the band
    joining the last and the first sample (2p samples through the wrap) fades from the mirrored image near the
    image edges into a linear ramp between the two edge values at its middle."""
    a = np.moveaxis(a, axis, 0)
    n = a.shape[0]
    mode = "reflect" if p < n else "symmetric"
    refl = np.pad(a, [(p, p)] + [(0, 0)] * (a.ndim - 1), mode=mode)
    band = np.concatenate([refl[n + p:], refl[:p]], 0)  # [2p, ...]: after the image, then (wrapped) before it
    t = (np.arange(1, 2 * p + 1) / (2 * p + 1)).reshape((-1,) + (1,) * (a.ndim - 1))
    ramp = (1 - t) * a[-1] + t * a[0]
    w = np.cos(np.pi * t) ** 2  # 1 next to the image on either side, 0 in the middle of the band
    band = w * band + (1 - w) * ramp
    return np.moveaxis(np.concatenate([band[p:], a, band[:p]], 0), 0, axis)


def wiener_deconvolve(blurry, psf: np.ndarray, balance: float = 1e-2, regulariser: str = "identity",
                      device: str | torch.device = "cpu") -> np.ndarray:
    """Regularised Wiener (Tikhonov) deconvolution of a spatially uniform blur ``B = L ⊛ psf``::

        L̂ = F⁻¹[ conj(H) · F[B] / ( |H|² + balance · |R|² ) ]

    with ``R = 1`` (``regulariser="identity"``, the classic constant noise-to-signal ratio; default, because motion
    PSFs have exact zeros at low frequencies where a derivative regulariser gives almost no damping, so any
    mismatch at the image borders rings across the whole image) or the 5-point Laplacian (``"laplacian"``).
    blurry: ``[H, W, C]`` or ``[H, W]`` float (linear light); psf: ``[kh, kw]`` (odd sides, normalised to sum 1
    here). The image is padded by ``max(16, kernel side)`` with a wrap-continuous extension (:func:`_periodic_pad`)
    for the FFT's periodic boundary, then cropped. Returns float32 of the input's shape, clipped to [0, 1].
    """
    a = np.asarray(blurry, dtype=np.float64)
    grey = a.ndim == 2
    if grey:
        a = a[..., None]
    k = np.asarray(psf, dtype=np.float64)
    if k.ndim != 2 or k.shape[0] % 2 == 0 or k.shape[1] % 2 == 0 or not np.isfinite(k).all() or k.sum() <= 0:
        raise ConfigError(f"psf must be a [k, k] finite non-negative kernel with odd sides, got shape {k.shape}")
    if regulariser not in ("laplacian", "identity"):
        raise ConfigError(f"wiener regulariser must be 'laplacian' or 'identity', got {regulariser!r}")
    if not balance > 0:
        raise ConfigError(f"wiener balance must be > 0, got {balance}")
    k = k / k.sum()
    H, W, C = a.shape
    p = max(16, *k.shape)
    padded = _periodic_pad(_periodic_pad(a, p, 0), p, 1)
    dev = torch.device(device)
    t = torch.from_numpy(np.ascontiguousarray(padded)).to(dev).permute(2, 0, 1)
    shape = tuple(t.shape[1:])
    Hf = _psf_otf(torch.from_numpy(k).to(dev), shape)
    if regulariser == "laplacian":
        lap = torch.tensor([[0.0, 1.0, 0.0], [1.0, -4.0, 1.0], [0.0, 1.0, 0.0]], dtype=torch.float64, device=dev)
        R2 = _psf_otf(lap, shape).abs() ** 2
    else:
        R2 = torch.ones_like(Hf.real)
    Xf = torch.conj(Hf) * torch.fft.rfft2(t) / (Hf.abs() ** 2 + balance * R2)
    out = torch.fft.irfft2(Xf, s=shape)[:, p:p + H, p:p + W].permute(1, 2, 0).cpu().numpy()
    out = np.clip(out, 0.0, 1.0).astype(np.float32)
    return out[..., 0] if grey else out


@dataclass
class WienerDeblurrer:
    """FFT Wiener deconvolution for a spatially uniform kernel (a fast path and a reference): ``kernel`` if given,
    else :func:`kernel_from_field` of the field (the median motion). Without either: the image unchanged."""

    balance: float = 1e-2
    regulariser: str = "identity"
    kernel: np.ndarray | None = None
    device: str = "cpu"
    name: str = "wiener"

    def deblur(self, rgb_linear, field=None, depth_m=None) -> np.ndarray:
        img = _check_rgb_linear(rgb_linear)
        psf = self.kernel if self.kernel is not None else (kernel_from_field(field) if field is not None else None)
        if psf is None:
            return img.copy()
        return wiener_deconvolve(img, psf, self.balance, self.regulariser, self.device)


@dataclass
class NoDeblurrer:
    """Returns the image unchanged (with the front end's success test every blurry frame then counts as failed)."""

    name: str = "none"

    def deblur(self, rgb_linear, field=None, depth_m=None) -> np.ndarray:
        return _check_rgb_linear(rgb_linear).copy()


class DeblurrerUnavailable(BlurbenchError):
    """A deblurrer cannot run here (missing package or model file); the message says what and where it goes."""


def deblur_models_dir() -> Path:
    """Where ONNX deblurring models go: ``<weights>/deblur`` with ``<weights>`` = ``$BLURBENCH_WEIGHTS`` or
    ``~/.cache/blurbench/weights`` (the same weights folder as the ONNX metrics)."""
    import os

    from ..paths import cache_dir

    return Path(os.environ.get("BLURBENCH_WEIGHTS") or cache_dir() / "weights") / "deblur"


class OnnxDeblurrer:
    """A trained deblurring network through onnxruntime (where the paper's physics-constrained network plugs in).

    Model contract: one image input ``[1, 3, H, W]`` float32 (NCHW), RGB in [0, 1], **sRGB-encoded** by default
    (``colour="srgb"``; ``"linear"`` feeds linear light), and one output of the same shape, layout and colour space
    (the sharp image). Spatial axes dynamic, or fixed to the frame size; ``multiple_of`` reflect-pads H and W up to a
    multiple (many U-Nets need 8 or 16) and crops the output back. Extra model inputs are not supported (a
    per-pixel blur-kernel input is the planned extension; ``field`` is ignored for now).

    path: an ``.onnx`` file, or a bare name looked up as ``<deblur_models_dir()>/<name>.onnx``. input_name /
    output_name: which tensors (default: the model's first). providers: onnxruntime execution providers (default
    CPU; pass ``["CUDAExecutionProvider", "CPUExecutionProvider"]`` on a GPU build).
    """

    name = "onnx"

    def __init__(self, path: str | Path, input_name: str | None = None, output_name: str | None = None,
                 colour: str = "srgb", multiple_of: int = 1, providers: list[str] | None = None):
        p = Path(path).expanduser()
        if not p.is_file() and p.parent == Path(".") and not p.suffix:
            p = deblur_models_dir() / f"{p.name}.onnx"
        if not p.is_file():
            raise DataMissingError(f"deblurring model not found: {p}",
                                   hint=f"put ONNX deblurring models in {deblur_models_dir()} (set $BLURBENCH_WEIGHTS "
                                        "to move it) or pass the full path of the .onnx file")
        if colour not in ("srgb", "linear"):
            raise ConfigError(f"onnx deblurrer colour must be 'srgb' or 'linear', got {colour!r}")
        if int(multiple_of) < 1:
            raise ConfigError(f"multiple_of must be ≥ 1, got {multiple_of}")
        try:
            import onnxruntime as ort
        except ImportError:
            raise DeblurrerUnavailable("the onnx deblurrer needs onnxruntime (pip install onnxruntime)") from None
        try:
            self.session = ort.InferenceSession(str(p), providers=providers or ["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for invalid files
            raise DataFormatError(p, f"onnxruntime cannot load the model ({type(e).__name__}: {e})",
                                  expected="an ONNX model with one [1, 3, H, W] float32 input and output") from None
        ins = {i.name: i for i in self.session.get_inputs()}
        outs = [o.name for o in self.session.get_outputs()]
        if input_name is not None and input_name not in ins:
            raise ConfigError(f"{p}: no input named {input_name!r}; the model has {sorted(ins)}")
        if output_name is not None and output_name not in outs:
            raise ConfigError(f"{p}: no output named {output_name!r}; the model has {outs}")
        self.input_name = input_name or self.session.get_inputs()[0].name
        self.output_name = output_name or outs[0]
        shape = ins[self.input_name].shape
        if len(shape) != 4 or (isinstance(shape[1], int) and shape[1] != 3):
            raise DataFormatError(p, f"input {self.input_name!r} has shape {shape}", expected="[1, 3, H, W] (NCHW RGB)")
        self.fixed_hw = tuple(shape[2:]) if all(isinstance(s, int) for s in shape[2:]) else None
        self.path = p
        self.colour = colour
        self.multiple_of = int(multiple_of)

    def deblur(self, rgb_linear, field=None, depth_m=None) -> np.ndarray:
        from ..color import linear_to_srgb, srgb_to_linear

        img = np.clip(_check_rgb_linear(rgb_linear), 0.0, 1.0)
        x = linear_to_srgb(img).astype(np.float32) if self.colour == "srgb" else img
        H, W = x.shape[:2]
        m = self.multiple_of
        ph, pw = (-H) % m, (-W) % m
        if ph or pw:
            x = np.pad(x, ((0, ph), (0, pw), (0, 0)), mode="reflect")
        if self.fixed_hw is not None and tuple(self.fixed_hw) != x.shape[:2]:
            raise ConfigError(f"{self.path}: the model takes {self.fixed_hw[0]}x{self.fixed_hw[1]} (H x W) images, "
                              f"the frame is {x.shape[0]}x{x.shape[1]}; export it with dynamic spatial axes")
        out = self.session.run([self.output_name], {self.input_name: np.ascontiguousarray(x.transpose(2, 0, 1))[None]})
        y = np.asarray(out[0])
        if y.ndim != 4 or y.shape[:2] != (1, 3) or y.shape[2:] != x.shape[:2]:
            raise DataFormatError(self.path, f"output {self.output_name!r} has shape {y.shape}",
                                  expected=f"[1, 3, {x.shape[0]}, {x.shape[1]}] like the input")
        y = np.clip(y[0].transpose(1, 2, 0)[:H, :W], 0.0, 1.0)
        if not np.isfinite(y).all():
            raise BlurbenchError(f"{self.path}: the model returned NaN or infinite values")
        return (srgb_to_linear(y) if self.colour == "srgb" else y).astype(np.float32)


LEARNED_MODEL_FILE = Path(__file__).resolve().parents[1] / "data" / "models" / "deblur_mid.onnx"
"""The shipped learned deblurrer (``blurbench train deblur --target mid --ship``; its sidecar: the same name with
``.json``): the default model of the ``learned`` deblurrer."""
LEARNED_INPUT = ("input 'image' [1, 3, H, W] float32 sRGB in [0, 1] (NCHW; H, W multiples of the sidecar's "
                 "multiple_of: the deblurrer reflect-pads and crops back), output 'sharp' of the same shape and "
                 "colour space (a residual added to the input inside the model; clip to [0, 1])")
"""The shipped model's input contract (recorded in its sidecar)."""


def verify_learned_model(model: str | Path = LEARNED_MODEL_FILE) -> dict[str, Any]:
    """Check a learned-deblurrer model against the SHA-256 its sidecar (``<model>.json``) records; return the
    sidecar. A missing file, an unreadable sidecar or a mismatch is a :class:`DataFormatError` naming the file."""
    import json

    from ..metrics.deep import onnx_file_problem

    model = Path(model)
    side = model.with_suffix(".json")
    try:
        meta = json.loads(side.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DataFormatError(side, f"cannot read the model sidecar ({e})",
                              expected="the JSON `blurbench train deblur` writes beside the .onnx") from None
    if not isinstance(meta.get("sha256"), str):
        raise DataFormatError(side, "missing or invalid 'sha256'", expected="the JSON `blurbench train deblur` writes "
                              "beside the .onnx (name, sha256, multiple_of, colour, training, validation, ...)")
    problem = onnx_file_problem(model, meta)
    if problem:
        raise DataFormatError(model, problem, expected=f"the file whose SHA-256 is {meta['sha256']}")
    return meta


class LearnedDeblurrer(OnnxDeblurrer):
    """The learned deblurring network through onnxruntime (:class:`OnnxDeblurrer`'s contract): by default the
    model trained and shipped here (:data:`LEARNED_MODEL_FILE`, a NAFNet-style U-Net trained on blurbench's own
    synthesis with the mid-exposure latent as the target: :mod:`blurbench.learn.deblur_train`), checked against
    the SHA-256 its sidecar records; ``model``: a user's own ONNX file instead (e.g. an EVSSM export: one
    ``[1, 3, H, W]`` input and output), verified the same way when a sidecar ``<model>.json`` lies beside it.
    ``colour`` (``auto``) / ``multiple_of`` (None): the sidecar's (without one: ``srgb`` and 1). The blur ``field`` is ignored
    (the network is blind)."""

    name = "learned"

    def __init__(self, model: str | Path | None = None, colour: str = "auto", multiple_of: int | None = None,
                 providers: list[str] | None = None):
        path = Path(model).expanduser() if model else LEARNED_MODEL_FILE
        if not path.is_file():
            where = (f"the shipped model belongs at {LEARNED_MODEL_FILE} (+ {LEARNED_MODEL_FILE.with_suffix('.json').name}):"
                     " reinstall blurbench, or train and ship it with `blurbench train deblur --target mid --ship`"
                     if model is None else "model=PATH must name an existing .onnx file (a path, absolute or relative "
                     "to the working folder)")
            raise DataMissingError(f"learned deblurrer: model file {path} not found", hint=where)
        meta: dict[str, Any] = {}
        if model is None or path.with_suffix(".json").is_file():
            meta = verify_learned_model(path)
        super().__init__(path, colour=meta.get("colour", "srgb") if colour in (None, "auto") else colour,
                         multiple_of=int(multiple_of or meta.get("multiple_of", 1)), providers=providers)
        self.meta = meta


def verify_learned_deblurrer(photo_srgb8: np.ndarray, model: str | Path | None = None) -> str:
    """``blurbench weights verify learned``: the model's SHA-256 against its sidecar, then one deblurred
    photograph (``[H, W, 3] uint8`` sRGB; shape, finite values); returns the report line (errors raise)."""
    from ..color import srgb8_to_linear

    d = LearnedDeblurrer(model)
    img = srgb8_to_linear(np.ascontiguousarray(photo_srgb8[:240, :320]))
    out = d.deblur(img)
    if out.shape != img.shape or not np.isfinite(out).all():
        raise DataFormatError(d.path, f"output {out.shape} for a {img.shape} image", expected="the input's shape")
    v = d.meta.get("validation", {}).get("best", {})
    figs = (f"; validation PSNR {v['psnr']:.2f} dB vs input {v['psnr_input']:.2f} dB (target "
            f"{d.meta.get('training', {}).get('target', '?')})" if "psnr" in v else "")
    return (f"learned: ok ({d.path.name}, SHA-256 {d.meta.get('sha256', '(no sidecar)')[:16]}... as its sidecar "
            f"records; deblurred a {img.shape[1]}x{img.shape[0]} photograph{figs})")


# ----------------------------------------------------------------------------------------------------------------
# registry


@dataclass(frozen=True)
class DeblurrerSpec:
    """A registered deblurrer. ``options``: the dataclass of its configurable options (field names are ``factory``
    keywords, help in each field's metadata; :class:`blurbench.slam.config.FrontendConfig` has a section of that
    type named after the deblurrer), or None when it takes none; ``takes_device``: ``factory`` also takes the torch
    ``device`` (from ``frontend.device``)."""

    name: str
    factory: Callable[..., Any]
    description: str
    needs_field: bool
    options: type | None = None
    takes_device: bool = False


DEBLURRERS: dict[str, DeblurrerSpec] = {}


def register_deblurrer(name: str, factory: Callable[..., Any], description: str, needs_field: bool,
                       options: type | None = None, takes_device: bool = False) -> None:
    """Add a deblurrer: ``factory(**options)`` returns an object with ``deblur(rgb_linear, field, depth_m)``;
    ``options``: the dataclass declaring its options (see :class:`DeblurrerSpec`)."""
    key = name.strip().lower()
    if key in DEBLURRERS:
        raise ValueError(f"deblurrer {key!r} registered twice")
    DEBLURRERS[key] = DeblurrerSpec(key, factory, description, needs_field, options, takes_device)


register_deblurrer("richardson_lucy", RichardsonLucyDeblurrer,
                   "Richardson–Lucy + total variation with the per-pixel motion kernel (default)", True,
                   options=RichardsonLucyOptions, takes_device=True)
register_deblurrer("wiener", WienerDeblurrer, "regularised FFT Wiener for a spatially uniform kernel", True,
                   options=WienerOptions, takes_device=True)
register_deblurrer("onnx", OnnxDeblurrer, "a trained network through onnxruntime (NCHW float32 sRGB in [0, 1])",
                   False, options=OnnxOptions)
register_deblurrer("none", NoDeblurrer, "no deblurring (the image unchanged)", False)
register_deblurrer("learned", LearnedDeblurrer, "the network trained here (blurbench train deblur; default: the shipped "
                   "mid-exposure model, option model=PATH for your own ONNX file) through onnxruntime", False,
                   options=LearnedOptions)


def deblurrer_takes_device(name: str) -> bool:
    """Whether deblurrer ``name`` runs on a torch device (False for an unknown name: :func:`create_deblurrer` then
    says what is known)."""
    spec = DEBLURRERS.get(name.strip().lower())
    return bool(spec and spec.takes_device)


def create_deblurrer(name: str = "richardson_lucy", **options: Any) -> Deblurrer:
    """Build a deblurrer by registry name (``did you mean`` on a typo); ``options`` go to its constructor."""
    key = name.strip().lower()
    if key not in DEBLURRERS:
        close = difflib.get_close_matches(key, sorted(DEBLURRERS), n=3)
        raise ConfigError(f"unknown deblurrer {name!r}" + (f"; did you mean {', '.join(close)}?" if close else "")
                          + f" (known: {', '.join(sorted(DEBLURRERS))})")
    try:
        return DEBLURRERS[key].factory(**options)
    except TypeError as e:
        raise ConfigError(f"deblurrer {key!r}: bad options {sorted(options)} ({e})") from None


def list_deblurrers() -> list[DeblurrerSpec]:
    return [DEBLURRERS[k] for k in sorted(DEBLURRERS)]

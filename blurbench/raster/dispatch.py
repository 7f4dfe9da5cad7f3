"""Back-end registry and :func:`rasterize`, the one entry point callers use.

Back-ends: ``"reference"`` (pure PyTorch, always available, the ground truth), ``"native"`` (the C++/OpenMP
projection and compositing of :mod:`blurbench.raster.native`, forward and backward, CPU float32; registered
once ``blurbench.native.load_raster()`` has built it; other dtypes/devices given to it are served by the
reference) and ``"gsplat"`` (CUDA float32 through gsplat's ``rasterization``,
:mod:`blurbench.raster.gsplat_backend`; registered when gsplat imports and CUDA is present). ``backend="auto"``
picks gsplat for CUDA inputs when it is available, the native kernel for CPU float32 inputs when it builds,
else the reference (which runs on any device, CUDA included).
"""

from __future__ import annotations

import importlib
from typing import Callable

import torch

from .reference import rasterize_reference
from .types import RasterOutput, hand_grad_over

BACKENDS: dict[str, Callable[..., RasterOutput]] = {"reference": rasterize_reference}
"""Implemented back-ends by name; each takes :func:`rasterize`'s arguments (without ``backend``)."""

KNOWN = ("reference", "native", "gsplat")


def _gsplat_status() -> tuple[bool, str]:
    try:
        importlib.import_module("gsplat")
    except Exception as e:  # ImportError, or a broken CUDA build failing at import
        return False, f"gsplat is not importable ({type(e).__name__}: {e})"
    if not torch.cuda.is_available():
        BACKENDS.pop("gsplat", None)
        return False, "gsplat needs CUDA and torch.cuda.is_available() is False"
    from .gsplat_backend import rasterize_gsplat

    BACKENDS["gsplat"] = rasterize_gsplat
    return True, "gsplat on CUDA (CUDA float32; other dtypes/devices use the reference)"


def _native_status() -> tuple[bool, str]:
    """Builds the kernel on first use (cached); registers the back-end when that works."""
    import os

    from ..native import load_raster

    if load_raster() is None:
        BACKENDS.pop("native", None)
        if os.environ.get("BLURBENCH_NATIVE", "1") == "0":
            return False, "native kernels disabled by BLURBENCH_NATIVE=0"
        return False, "the native raster kernel could not be built (see the warning from blurbench.native)"
    from .native import rasterize_native

    BACKENDS["native"] = rasterize_native
    return True, (f"native C++ projection and compositing, tile loops for {load_raster().tile_isa()} (CPU float32; "
                  "other dtypes/devices use the reference)")


def capabilities() -> dict[str, tuple[bool, str]]:
    """``{name: (available, reason)}`` for every known back-end (``reference``, ``native``, ``gsplat``)."""
    return {
        "reference": (True, "pure PyTorch reference (exact, any device, slow)"),
        "native": _native_status(),
        "gsplat": _gsplat_status(),
    }


def resolve_backend(backend: str, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> str:
    """Name of the back-end that ``backend`` (a name or ``"auto"``) selects for inputs on ``device`` with
    ``dtype`` (``None``: float32). ``"auto"``: gsplat on CUDA when available; native on CPU float32 when it
    builds; else the reference.

    Raises ``ValueError`` for an unknown name and ``RuntimeError`` (with the reason) for an unavailable one.
    """
    if backend == "auto":
        dev = torch.device(device) if device is not None else torch.device("cpu")
        if dev.type == "cuda" and _gsplat_status()[0]:
            return "gsplat"
        if dev.type == "cpu" and dtype in (None, torch.float32) and _native_status()[0]:
            return "native"
        return "reference"
    if backend not in KNOWN:
        raise ValueError(f"unknown rasterizer backend {backend!r}; choose one of: auto, {', '.join(KNOWN)}")
    ok, reason = capabilities()[backend]
    if not ok:
        raise RuntimeError(f"rasterizer backend {backend!r} is unavailable: {reason}")
    return backend


def rasterize(means: torch.Tensor, quats: torch.Tensor, log_scales: torch.Tensor, opacity_logits: torch.Tensor,
              colors: torch.Tensor, T_cw, K, width: int, height: int, near: float = 0.01, far: float = 100.0,
              background=None, pose_delta=None, backend: str = "auto") -> RasterOutput:
    """Render 3D Gaussians; see :func:`blurbench.raster.reference.rasterize_reference` for the exact model.

    Shapes (``N`` Gaussians, ``C`` cameras): ``means [N, 3]`` (world, m), ``quats [N, 4]`` **(w, x, y, z)**
    (normalised internally; note: poses elsewhere in blurbench use TUM ``(qx, qy, qz, qw)``), ``log_scales [N, 3]``,
    ``opacity_logits [N]``, ``colors [N, 3]`` (used as given) or ``[N, K, 3]`` spherical-harmonic coefficients
    of degree 0-3 (``K`` = 1, 4, 9, 16; view-dependent colour, :mod:`blurbench.raster.sh`), ``T_cw [4, 4]`` or
    ``[C, 4, 4]`` (world-to-camera, OpenCV axes),
    ``K [3, 3]`` or ``[C, 3, 3]``, ``background [3]`` (default zeros), ``pose_delta [6]`` or ``[C, 6]`` =
    ``(ρ, ω)`` applied as ``T_cw' = exp(pose_delta^) · T_cw`` (pass a zero tensor with ``requires_grad`` to get
    the pose gradient). Returns :class:`RasterOutput`: ``rgb [H, W, 3]``, ``depth [H, W]`` (Σ T_i α_i z_i, not
    normalised by alpha), ``depth_normalised``, ``alpha [H, W]``, ``radii [N]``, ``visible [N]``,
    ``means2d [N, 2]`` (read ``out.means2d.grad`` after backward), ``depths [N]``; a leading ``C`` for batches.
    """
    name = resolve_backend(backend, means.device, means.dtype)
    fn = BACKENDS[name]
    colors = torch.as_tensor(colors, device=means.device)
    if colors.ndim == 3:
        return _rasterize_sh(fn, means, quats, log_scales, opacity_logits, colors, T_cw, K, width, height, near,
                             far, background, pose_delta)
    return fn(means, quats, log_scales, opacity_logits, colors, T_cw, K, width, height, near=near, far=far,
              background=background, pose_delta=pose_delta)


def _rasterize_sh(fn, means, quats, log_scales, opacity_logits, coeffs, T_cw, K, width, height, near, far,
                  background, pose_delta) -> RasterOutput:
    """Spherical-harmonic colours ``coeffs [N, K, 3]``: evaluated per camera from its (perturbed) centre
    (:mod:`blurbench.raster.sh`), then rendered as plain colours; a batch is rendered camera by camera."""
    from .reference import convert_inputs, se3_exp_torch, stack_outputs
    from .sh import camera_centre, sh_to_rgb

    c = convert_inputs(means, quats, log_scales, opacity_logits, coeffs[:, 0], T_cw, K, width, height, background,
                       pose_delta)
    coeffs = coeffs.to(means.dtype)
    outs = []
    for k in range(c["T_cw"].shape[0]):
        pd = None if c["pose_delta"] is None else c["pose_delta"][k]
        T_eff = c["T_cw"][k] if pd is None else se3_exp_torch(pd) @ c["T_cw"][k]
        rgb = sh_to_rgb(coeffs, means, camera_centre(T_eff))
        outs.append(fn(means, c["quats"], c["log_scales"], c["opacity_logits"], rgb, c["T_cw"][k], c["Ks"][k],
                       width, height, near=near, far=far, background=c["background"], pose_delta=pd))
    if c["single"]:
        return outs[0]
    means2d = torch.stack([o.means2d.detach() for o in outs])
    for k, o in enumerate(outs):  # hand each camera's screen-space gradient to the stacked tensor
        if o.means2d.requires_grad:
            hand_grad_over(o.means2d, means2d, dst_row=k)
    return stack_outputs(outs, means2d)

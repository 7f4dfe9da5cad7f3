"""The ``"native"`` back-end: the reference rasteriser with both stages in C++/OpenMP (CPU float32).

Two ``torch.autograd.Function``\\ s, both with analytic backward passes in ``blurbench/native/raster.cpp``:

- :class:`_Project` — the per-Gaussian stage of one camera: camera-space means, EWA 2D covariance with the
  0.3 px² dilation, conics, radii, culling, the ``α >= 1/255`` reach and the depth order. Differentiable
  inputs: ``means [N,3]``, ``quats [N,4]`` (w, x, y, z; normalised inside), ``scales [N,3]`` (``exp`` of the
  log-scales, taken by torch) and the effective ``T_cw [4,4]``. The pose perturbation is applied in torch
  before it, ``T_cw' = exp(pose_delta^) · T_cw`` with :func:`~blurbench.raster.reference.se3_exp_torch`, so the
  ``pose_delta`` gradient is exactly the reference's (at ``pose_delta = 0`` the left-perturbation gradient).
  The float32 arithmetic repeats the reference's operation by operation: ``means2d`` and ``depths`` are
  bit-identical to it; conics agree to a few ulp (torch's float32 ``sqrt``, used for ``|q|`` and ``λ_max``, is
  not always correctly rounded, ``std::sqrt`` is), so ``radii``/``visible`` could differ only where
  ``3 sqrt(λ_max)`` lies within an ulp of an integer or of the screen border (never seen in the tests).
- :class:`_Composite` — the per-pixel stage: tile binning and front-to-back compositing, forward and backward.

Its output ``means2d`` is the tensor the image is computed from (``retain_grad`` is called on it), so
``out.means2d.grad`` after ``backward()`` is the screen-space gradient densification reads.

``projection="torch"`` keeps the older path (the reference's PyTorch per-Gaussian stage, differentiated by
autograd, chained into the C++ compositing) for comparison. The kernel is float32 on CPU only: any other dtype
or device is served by the reference.
"""

from __future__ import annotations

import torch

from .reference import (alpha_reach, convert_inputs, depth_order, finish_output, prepare_cameras,
                        rasterize_reference, se3_exp_torch, stack_outputs)
from .types import RasterOutput

PROJECTIONS = ("native", "torch")


def _kernel():
    from ..native import load_raster

    return load_raster()


def available() -> bool:
    return _kernel() is not None


def _threads() -> int:
    return max(1, torch.get_num_threads())


class _Project(torch.autograd.Function):
    """``(means [N,3], quats [N,4], scales [N,3], T_cw [4,4])`` -> ``means2d [N,2]`` (px), ``depths [N]`` (m),
    ``conic [N,3]`` (xx, xy, yy of Σ'⁻¹, px⁻²; zero rows for culled Gaussians), and, not differentiable,
    ``radii [N]`` int32, ``visible [N]`` bool, ``reach [N]`` (px; -1 for culled, -inf for σ < 1/255) and
    ``order [M]`` int64 (visible Gaussians by depth). ``opac [N]`` (σ of the logits) only feeds the reach."""

    @staticmethod
    def forward(ctx, means, quats, scales, T_cw, K, opac, width, height, near, far):
        args = [t.detach().contiguous() for t in (means, quats, scales)]
        T = T_cw.detach().contiguous()
        Kc = K.detach().contiguous()
        m2, z, conic, radii, visible, reach, order = _kernel().project_forward(
            *args, opac.detach().contiguous(), T, Kc, width, height, near, far, _threads())
        ctx.save_for_backward(*args, T, Kc, visible)
        ctx.mark_non_differentiable(radii, visible, reach, order)
        return m2, z, conic, radii, visible, reach, order

    @staticmethod
    def backward(ctx, g_m2, g_z, g_conic, *_):
        means, quats, scales, T, K, visible = ctx.saved_tensors
        n = means.shape[0]

        def grad(g, shape):
            return torch.zeros(shape, dtype=means.dtype) if g is None else g.contiguous()

        gm, gq, gs, gT = _kernel().project_backward(means, quats, scales, T, K, visible, grad(g_m2, (n, 2)),
                                                    grad(g_z, (n,)), grad(g_conic, (n, 3)), _threads())
        need = ctx.needs_input_grad
        return (gm if need[0] else None, gq if need[1] else None, gs if need[2] else None,
                gT if need[3] else None) + (None,) * 6


class _Composite(torch.autograd.Function):
    """``(means2d, conics, opac, colors, depths)`` (all ``[N, ...]``) -> ``rgb [P,3]`` (no background),
    ``depth [P]``, ``T_final [P]``; ``order`` (visible, depth sorted) and ``reach`` are not differentiated."""

    @staticmethod
    def forward(ctx, means2d, conics, opac, colors, depths, order, reach, width, height):
        k = _kernel()
        args = [t.detach().contiguous() for t in (means2d, conics, opac, colors, depths)]
        rgb, depth, tfin, ncon, offsets, ids, thr, span, full, rows = k.raster_forward(
            *args, order.contiguous(), reach.contiguous(), width, height, _threads())
        ctx.save_for_backward(*args, offsets, ids, tfin, ncon, thr, span, full, rows)
        ctx.size = (width, height)
        return rgb, depth, tfin

    @staticmethod
    def backward(ctx, g_rgb, g_depth, g_t):
        width, height = ctx.size
        saved = ctx.saved_tensors
        P = width * height
        g_rgb = torch.zeros(P, 3) if g_rgb is None else g_rgb.contiguous()
        g_depth = torch.zeros(P) if g_depth is None else g_depth.contiguous()
        g_t = torch.zeros(P) if g_t is None else g_t.contiguous()
        grads = _kernel().raster_backward(*saved, g_rgb, g_depth, g_t, width, height, _threads())
        need = ctx.needs_input_grad
        return tuple(g if need[i] else None for i, g in enumerate(grads)) + (None, None, None, None)


def _render_native(means, c, opac, scales, k, near, far):
    """Per-Gaussian stage of camera ``k`` in C++; returns the prep dict :func:`finish_output` reads."""
    T_cw = c["T_cw"][k]
    if c["pose_delta"] is not None:
        T_cw = se3_exp_torch(c["pose_delta"][k]) @ T_cw  # the reference's exact expression (and its autograd)
    m2, z, conic, radii, visible, reach, order = _Project.apply(means, c["quats"], scales, T_cw, c["Ks"][k], opac,
                                                                c["width"], c["height"], near, far)
    return dict(means2d=m2, depths=z, conic=conic, opac=opac, radii=radii, visible=visible, reach=reach,
                order=order)


def _composite_one(prep, means2d, colors, width, height, background) -> RasterOutput:
    rgb, depth, tfin = _Composite.apply(means2d, prep["conic"], prep["opac"], colors, prep["depths"], prep["order"],
                                        prep["reach"], width, height)
    return finish_output(prep, means2d, rgb, depth, tfin, width, height, background)


def _torch_projection_prep(prep):
    """Order and reach for a prep dict made by the reference's PyTorch per-Gaussian stage."""
    order = depth_order(prep["depths"], prep["visible"])
    reach = torch.full_like(prep["opac"], -1.0).detach()
    reach[order] = alpha_reach(prep["opac"].detach()[order], prep["lam"][order])
    return dict(prep, order=order, reach=reach)


def rasterize_native(means, quats, log_scales, opacity_logits, colors, T_cw, K, width: int, height: int,
                     near: float = 0.01, far: float = 100.0, background=None, pose_delta=None,
                     projection: str = "native", **reference_kw) -> RasterOutput:
    """:func:`~blurbench.raster.reference.rasterize_reference` in C++ (same arguments, same result up to float32
    rounding; ``means2d`` and ``depths`` bit-identical, see the module docstring).

    ``projection``: ``"native"`` (default: the per-Gaussian stage in C++ too) or ``"torch"`` (the reference's
    PyTorch per-Gaussian stage differentiated by autograd; slower, kept for comparison). Inputs that are not CPU
    float32 go to the reference (with ``reference_kw``, e.g. ``max_chunk_elements``, which the native path
    ignores).
    """
    if projection not in PROJECTIONS:
        raise ValueError(f"unknown projection {projection!r}; choose one of: {', '.join(PROJECTIONS)}")
    if means.dtype != torch.float32 or means.device.type != "cpu":
        return rasterize_reference(means, quats, log_scales, opacity_logits, colors, T_cw, K, width, height,
                                   near=near, far=far, background=background, pose_delta=pose_delta, **reference_kw)
    if _kernel() is None:
        raise RuntimeError("the native raster kernel is not available (see the warning from blurbench.native)")
    if projection == "torch":
        preps, means2d, single, kw = prepare_cameras(means, quats, log_scales, opacity_logits, colors, T_cw, K,
                                                     width, height, near, far, background, pose_delta)
        preps = [_torch_projection_prep(p) for p in preps]
        colors = kw.pop("colors")
    else:
        c = convert_inputs(means, quats, log_scales, opacity_logits, colors, T_cw, K, width, height, background,
                           pose_delta)
        opac = torch.sigmoid(c["opacity_logits"])
        scales = torch.exp(c["log_scales"])
        preps = [_render_native(means, c, opac, scales, k, float(near), float(far)) for k in range(c["T_cw"].shape[0])]
        single = c["single"]
        means2d = preps[0]["means2d"] if single else torch.stack([q["means2d"] for q in preps])
        if means2d.requires_grad:
            means2d.retain_grad()  # the image is computed from this very tensor: .grad is dL/d(means2d)
        colors = c["colors"]
        kw = dict(width=c["width"], height=c["height"], background=c["background"])
    if single:
        return _composite_one(preps[0], means2d, colors, **kw)
    return stack_outputs([_composite_one(preps[k], means2d[k], colors, **kw) for k in range(len(preps))], means2d)

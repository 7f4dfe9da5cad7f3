"""The ``"gsplat"`` back-end: :func:`blurbench.raster.rasterize` on CUDA through gsplat's ``rasterization``.

gsplat (Apache-2.0, CUDA only) is optional: install it on a machine with an NVIDIA GPU (``pip install gsplat``;
its kernels compile on first use). :func:`blurbench.raster.capabilities` reports it, ``backend="auto"`` picks it
for CUDA float32 inputs, and other inputs given to it are served by the reference.

How our model maps onto gsplat's (gsplat ≥ 1.0, ``rasterization`` with ``packed=False``, ``eps2d=0.3``,
``render_mode="RGB+D"``, ``rasterize_mode="classic"``):

- Gaussians: ``quats`` are (w, x, y, z) in both; ``scales = exp(log_scales)``; ``opacities = σ(opacity_logits)``;
  ``colors [N, 3]`` are used as given (``sh_degree=None``).
- Camera: ``viewmats = exp(pose_delta^) · T_cw`` (the pose perturbation is applied in torch with
  :func:`~blurbench.raster.reference.se3_exp_torch`, so its gradient flows through gsplat's ``viewmats``
  gradient), OpenCV axes in both.
- Pixel centres: ours are at integer coordinates (pixel ``(i, j)`` at ``(u, v) = (j, i)``), gsplat's at
  ``(j + 0.5, i + 0.5)``; the principal point given to gsplat is therefore ``(cx + 0.5, cy + 0.5)``, which renders
  the same image.
- Outputs: gsplat's colour channels are ``Σ c_i α_i T_i`` (no background is passed to gsplat; the background is
  added here as in the other back-ends), its depth channel is ``Σ z_i α_i T_i`` (our ``depth``), ``alpha`` is its
  accumulated opacity; ``radii`` (a per-axis ``[.., 2]`` pair in newer gsplat) becomes the larger of the two;
  ``visible = radii > 0``.
- ``means2d`` holds gsplat's projected means in our pixel convention (gsplat's minus 0.5); it is not the tensor
  gsplat rasterised from, so a backward hook on gsplat's tensor writes its gradient into ``out.means2d.grad``
  (``∂L/∂means2d``, the screen-space gradient densification reads, as with the other back-ends).

Differences from the reference that a comparison must allow for: gsplat culls a Gaussian's footprint at 3σ
(the reference evaluates it wherever ``α ≥ 1/255``), and its float32 CUDA arithmetic differs in rounding.
"""

from __future__ import annotations

import importlib
from types import ModuleType

import torch

from .reference import convert_inputs, finish_output, rasterize_reference, se3_exp_torch, stack_outputs
from .types import RasterOutput, hand_grad_over


def gsplat_module() -> ModuleType:
    """``import gsplat`` (raises ``ImportError`` with the reason when it is not installed or fails to load)."""
    return importlib.import_module("gsplat")


def rasterize_with(gs: ModuleType, means, quats, log_scales, opacity_logits, colors, T_cw, K, width: int,
                   height: int, near: float = 0.01, far: float = 100.0, background=None,
                   pose_delta=None) -> RasterOutput:
    """Render through ``gs.rasterization`` (``gs``: the gsplat module) on whatever device the inputs are on;
    arguments and result as :func:`blurbench.raster.rasterize` (see the module docstring for the mapping)."""
    c = convert_inputs(means, quats, log_scales, opacity_logits, colors, T_cw, K, width, height, background,
                       pose_delta)
    C = c["T_cw"].shape[0]
    viewmats = c["T_cw"]
    if c["pose_delta"] is not None:
        viewmats = torch.stack([se3_exp_torch(c["pose_delta"][k]) @ viewmats[k] for k in range(C)])
    Ks = c["Ks"].clone()
    Ks[:, 0, 2] = Ks[:, 0, 2] + 0.5
    Ks[:, 1, 2] = Ks[:, 1, 2] + 0.5
    W, H = c["width"], c["height"]
    render, alphas, meta = gs.rasterization(
        means, c["quats"], torch.exp(c["log_scales"]), torch.sigmoid(c["opacity_logits"]), c["colors"], viewmats,
        Ks, W, H, near_plane=float(near), far_plane=float(far), eps2d=0.3, packed=False, render_mode="RGB+D",
        rasterize_mode="classic")
    if tuple(render.shape) != (C, H, W, 4):
        raise RuntimeError(f"gsplat.rasterization returned colours of shape {tuple(render.shape)}, expected "
                           f"{(C, H, W, 4)} (render_mode RGB+D): an unsupported gsplat version")
    # means2d in our pixel convention; gsplat's own tensor (the one it rasterised from) hands its gradient over
    means2d_gs = meta["means2d"]
    means2d = (means2d_gs - 0.5).detach()
    radii = meta["radii"]
    if radii.dim() == 3:  # gsplat >= 1.5: per-axis radii
        radii = radii.amax(-1)
    radii = radii.to(torch.int32)
    outs = []
    for k in range(C):
        prep = {"radii": radii[k], "visible": radii[k] > 0, "depths": meta["depths"][k]}
        T_final = 1.0 - alphas[k, ..., 0].reshape(-1)
        outs.append(finish_output(prep, means2d[k], render[k, ..., :3].reshape(-1, 3), render[k, ..., 3].reshape(-1),
                                  T_final, W, H, c["background"]))
    if c["single"]:
        out = outs[0]
        out.means2d = means2d[0]
        if means2d_gs.requires_grad:
            hand_grad_over(means2d_gs, out.means2d, src_row=0)
        return out
    if means2d_gs.requires_grad:
        hand_grad_over(means2d_gs, means2d)
    return stack_outputs(outs, means2d)


def rasterize_gsplat(means, quats, log_scales, opacity_logits, colors, T_cw, K, width: int, height: int,
                     near: float = 0.01, far: float = 100.0, background=None, pose_delta=None) -> RasterOutput:
    """:func:`blurbench.raster.rasterize` through gsplat for CUDA float32 inputs (others: the reference)."""
    if means.dtype != torch.float32 or means.device.type != "cuda":
        return rasterize_reference(means, quats, log_scales, opacity_logits, colors, T_cw, K, width, height,
                                   near=near, far=far, background=background, pose_delta=pose_delta)
    return rasterize_with(gsplat_module(), means, quats, log_scales, opacity_logits, colors, T_cw, K, width,
                          height, near=near, far=far, background=background, pose_delta=pose_delta)

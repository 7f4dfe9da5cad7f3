"""Shared types of the Gaussian rasterizer back-ends."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class RasterOutput:
    """What :func:`blurbench.raster.rasterize` returns.

    Shapes are given for one camera; with a batch of ``C`` cameras (``T_cw`` ``[C, 4, 4]``) every field gains a
    leading ``C`` dimension (``rgb [C, H, W, 3]``, ``radii [C, N]``, ...).

    - ``rgb [H, W, 3]``: composited colour ``Σ_i c_i α_i T_i + T_final · background``.
    - ``depth [H, W]``: alpha-composited camera-space depth ``Σ_i T_i α_i z_i`` in metres. It is **not**
      normalised by ``alpha`` (a half-covered pixel reads half the depth); see ``depth_normalised``.
    - ``depth_normalised [H, W]``: ``depth / max(alpha, eps)`` (expected depth of the covered part; 0 where
      nothing is rendered).
    - ``alpha [H, W]``: accumulated opacity ``1 - T_final`` in [0, 1].
    - ``radii [N]`` int32: screen-space radius in pixels, ``ceil(3·sqrt(λ_max))`` of the (dilated) 2D
      covariance; 0 for culled Gaussians.
    - ``visible [N]`` bool: survived culling (depth range, non-degenerate covariance, footprint on screen).
    - ``means2d [N, 2]``: projected centres ``(u, v)`` in pixels. It is the very tensor the image was computed
      from and ``retain_grad()`` has been called on it when gradients flow, so after ``loss.backward()``
      ``out.means2d.grad`` holds ``∂loss/∂means2d`` (the screen-space gradient used for densification; zero
      rows for culled Gaussians). It is ``None``-grad when no input requires grad.
    - ``depths [N]``: camera-space ``z`` of each Gaussian centre (metres; also filled for culled ones).
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    depth_normalised: torch.Tensor
    alpha: torch.Tensor
    radii: torch.Tensor
    visible: torch.Tensor
    means2d: torch.Tensor
    depths: torch.Tensor


def hand_grad_over(src: torch.Tensor, dst: torch.Tensor, src_row: int | None = None,
                   dst_row: int | None = None) -> None:
    """Make ``dst.grad`` receive ``src``'s gradient at the next backward pass.

    For a ``means2d`` a back-end returns that is not the very tensor the image was computed from (a detached copy
    in another pixel convention, or a stack of per-camera tensors): ``src`` is the tensor in the graph, ``dst`` the
    one returned; ``src_row`` takes one row of ``src``'s gradient, ``dst_row`` writes into one row of ``dst.grad``
    (zeros elsewhere until their own rows arrive).
    """

    def hook(g: torch.Tensor) -> None:
        g = (g if src_row is None else g[src_row]).detach()
        if dst_row is None:
            dst.grad = g.clone()
            return
        if dst.grad is None:
            dst.grad = torch.zeros_like(dst)
        dst.grad[dst_row] = g

    src.register_hook(hook)


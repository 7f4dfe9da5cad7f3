"""Pure-PyTorch reference rasterizer for 3D Gaussians (exact per-pixel evaluation, any device, autograd).

This is the ground truth that faster back-ends (the native C++ kernel, gsplat) are tested against. It favours
clarity and exactness over speed; see :func:`rasterize_reference` for the rendering model.

Conventions
-----------
- ``T_cw [4, 4]``: world-to-camera; OpenCV camera (x right, y down, z forward), metres.
- Gaussian rotations are unit quaternions in **(w, x, y, z)** order (scalar first, Hamilton). This differs from
  the TUM ``(qx, qy, qz, qw)`` order that :mod:`blurbench.geometry` uses for *poses*; Gaussians follow the usual
  splatting convention. Quaternions need not be normalised (they are normalised here).
- Pixel ``(i, j)`` (row ``i``, column ``j``) has its centre at image coordinates ``(u, v) = (j, i)``.
- Pose perturbation: ``pose_delta [6] = (ρ, ω)`` (translation part first, radians), applied on the left:
  ``T_cw' = exp(pose_delta^) · T_cw``. Its gradient is the pose gradient camera tracking needs.
"""

from __future__ import annotations

import math

import torch
import torch.utils.checkpoint

from .types import RasterOutput

ALPHA_MIN = 1.0 / 255.0
"""Contributions with ``α < ALPHA_MIN`` are skipped (set to exactly 0)."""
ALPHA_MAX = 0.99
"""Per-Gaussian per-pixel ``α`` is clamped to at most this."""
T_MIN = 1e-4
"""A Gaussian contributes to a pixel only if the transmittance in front of it is ``>= T_MIN``."""
DILATION = 0.3
"""Low-pass filter added to the diagonal of every 2D covariance, in px²."""
TILE = 16
"""Pixels are processed in ``TILE x TILE`` tiles (only Gaussians that can reach ``α >= ALPHA_MIN`` in a tile are
evaluated there — an exact optimisation: the others would contribute exactly 0)."""


def quat_to_rotmat_wxyz(q: torch.Tensor) -> torch.Tensor:
    """``[..., 4]`` quaternions **(w, x, y, z)** -> ``[..., 3, 3]`` rotation matrices (normalises ``q``)."""
    w, x, y, z = q.unbind(-1)
    # |q| written out (not q.norm) so that its float rounding is fixed: the native kernel repeats it exactly
    # (clamped before the sqrt: a zero quaternion gets a zero gradient rather than sqrt's infinite one)
    n = (w * w + x * x + y * y + z * z).clamp_min(torch.finfo(q.dtype).tiny).sqrt()
    w, x, y, z = w / n, x / n, y / n, z / n
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, -1).reshape(q.shape[:-1] + (3, 3))


def _hat(w: torch.Tensor) -> torch.Tensor:
    o = torch.zeros_like(w[..., 0])
    wx, wy, wz = w.unbind(-1)
    return torch.stack([o, -wz, wy, wz, o, -wx, -wy, wx, o], -1).reshape(w.shape[:-1] + (3, 3))


def se3_exp_torch(xi: torch.Tensor) -> torch.Tensor:
    """Twist ``[6] = (ρ, ω)`` (translation first) -> ``[4, 4]`` rigid transform; differentiable everywhere,
    including at ``ω = 0`` (Taylor series of the Rodrigues coefficients below ``θ² < 1e-3``)."""
    rho, w = xi[:3], xi[3:]
    th2 = (w * w).sum()
    small = th2 < 1e-3
    th2s = torch.where(small, torch.ones_like(th2), th2)
    th = th2s.sqrt()
    x = th2
    a = torch.where(small, 1 - x / 6 + x * x / 120 - x ** 3 / 5040, th.sin() / th)
    b = torch.where(small, 0.5 - x / 24 + x * x / 720 - x ** 3 / 40320, (1 - th.cos()) / th2s)
    c = torch.where(small, 1.0 / 6 - x / 120 + x * x / 5040 - x ** 3 / 362880, (th - th.sin()) / (th2s * th))
    W = _hat(w)
    W2 = W @ W
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    R = eye + a * W + b * W2
    V = eye + b * W + c * W2
    top = torch.cat([R, (V @ rho)[:, None]], 1)
    bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=xi.dtype, device=xi.device)
    return torch.cat([top, bottom], 0)


def _project(means, quats, log_scales, R, t, fx, fy, cx, cy):
    """Camera-space means ``p [N,3]``, pixel means ``uv [N,2]``, 2D covariance entries ``a, b, c [N]``.

    ``Σ' = (J G)(J G)ᵀ + 0.3 I`` with ``G = R R(q) S`` (the Gaussian's axes in the camera frame) and ``J`` the
    2x3 projection Jacobian at ``p``: the same matrix as ``J W Σ Wᵀ Jᵀ``. Every product and sum is written out
    elementwise in a fixed order (no matmul, whose blocking and FMA use vary), so the float rounding is defined
    here and the native kernel (``blurbench/native/raster.cpp``) repeats it bit for bit.
    """
    mx, my, mz = means.unbind(-1)
    x = R[0, 0] * mx + R[0, 1] * my + R[0, 2] * mz + t[0]
    y = R[1, 0] * mx + R[1, 1] * my + R[1, 2] * mz + t[1]
    z = R[2, 0] * mx + R[2, 1] * my + R[2, 2] * mz + t[2]
    p = torch.stack([x, y, z], -1)
    zs = torch.where(z > 0, z, torch.ones_like(z))  # caller culls z <= near; keep the math finite
    uv = torch.stack([fx * x / zs + cx, fy * y / zs + cy], -1)
    M = quat_to_rotmat_wxyz(quats) * torch.exp(log_scales)[:, None, :]  # R(q) S, [N,3,3]
    G = R[None, :, 0:1] * M[:, 0:1, :] + R[None, :, 1:2] * M[:, 1:2, :] + R[None, :, 2:3] * M[:, 2:3, :]  # R M
    zz = zs * zs
    j00, j02 = fx / zs, -fx * x / zz
    j11, j12 = fy / zs, -fy * y / zz
    T0 = j00[:, None] * G[:, 0] + j02[:, None] * G[:, 2]  # rows of J G, [N,3]
    T1 = j11[:, None] * G[:, 1] + j12[:, None] * G[:, 2]
    a = T0[:, 0] * T0[:, 0] + T0[:, 1] * T0[:, 1] + T0[:, 2] * T0[:, 2] + DILATION
    b = T0[:, 0] * T1[:, 0] + T0[:, 1] * T1[:, 1] + T0[:, 2] * T1[:, 2]
    c = T1[:, 0] * T1[:, 0] + T1[:, 1] * T1[:, 1] + T1[:, 2] * T1[:, 2] + DILATION
    return p, uv, a, b, c


def _composite(pix, uv, conic, opac, col, z):
    """Front-to-back compositing of ``n`` depth-sorted Gaussians over ``P`` pixels.

    ``pix [P,2]``, ``uv [n,2]``, ``conic [n,3]`` (entries of Σ'⁻¹: xx, xy, yy), ``opac [n]`` (after sigmoid),
    ``col [n,3]``, ``z [n]`` -> ``rgb [P,3]`` (without background), ``depth [P]``, ``T_final [P]``.
    """
    dx = pix[:, None, 0] - uv[None, :, 0]
    dy = pix[:, None, 1] - uv[None, :, 1]
    power = -0.5 * (conic[:, 0] * dx * dx + conic[:, 2] * dy * dy) - conic[:, 1] * dx * dy
    alpha = (opac * torch.exp(power)).clamp(max=ALPHA_MAX)
    alpha = torch.where(alpha >= ALPHA_MIN, alpha, torch.zeros_like(alpha))
    one_m = 1.0 - alpha  # >= 1 - ALPHA_MAX > 0: cumprod's backward never sees a zero
    T_incl = torch.cumprod(one_m, dim=1)
    T_excl = torch.cat([torch.ones_like(T_incl[:, :1]), T_incl[:, :-1]], 1)
    keep = T_excl.detach() >= T_MIN  # contributes only if the transmittance before it is >= T_MIN
    w = torch.where(keep, alpha * T_excl, torch.zeros_like(alpha))
    rgb = w @ col
    depth = w @ z
    T_final = torch.where(keep, one_m, torch.ones_like(one_m)).prod(dim=1)
    return rgb, depth, T_final


def _prepare(means, quats, log_scales, opacity_logits, T_cw, K, width, height, near, far, pose_delta):
    """Per-Gaussian stage for one camera: culling, projection, conics (everything before the pixels)."""
    dt, dev = means.dtype, means.device
    if pose_delta is not None:
        T_cw = se3_exp_torch(pose_delta) @ T_cw
    R, t = T_cw[:3, :3], T_cw[:3, 3]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]

    # pass 1 (no grad): decide what survives culling
    with torch.no_grad():
        p0, uv0, a0, b0, c0 = _project(means, quats, log_scales, R, t, fx, fy, cx, cy)
        z0 = p0[:, 2]
        det0 = a0 * c0 - b0 * b0
        finite = (torch.isfinite(uv0).all(-1) & torch.isfinite(a0) & torch.isfinite(b0) & torch.isfinite(c0)
                  & torch.isfinite(det0))
        ok = (z0 > near) & (z0 < far) & finite & (det0 > 0)
        mid = 0.5 * (a0 + c0)
        lam = torch.where(ok, mid + (mid * mid - det0).clamp_min(0).sqrt(), torch.zeros_like(mid))
        r3 = 3.0 * lam.sqrt()
        u0, v0 = uv0.unbind(-1)
        onscreen = ((u0 + r3 >= -0.5) & (u0 - r3 <= width - 0.5) & (v0 + r3 >= -0.5) & (v0 - r3 <= height - 0.5))
        visible = ok & onscreen
        radii = torch.where(visible, torch.ceil(r3), torch.zeros_like(r3)).to(torch.int32)

    # pass 2 (with grad): culled rows get harmless stand-in inputs so nothing overflows and no NaN can reach
    # the gradients through torch.where's unselected branch
    vis1 = visible[:, None]
    means_s = torch.where(vis1, means, (R.detach().T @ (torch.tensor([0.0, 0.0, 1.0], dtype=dt, device=dev)
                                                          - t.detach()))[None, :].expand_as(means))
    quats_s = torch.where(vis1, quats, torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=dt, device=dev))
    ls_s = torch.where(vis1, log_scales, torch.zeros_like(log_scales))
    p, uv, a, b, c = _project(means_s, quats_s, ls_s, R, t, fx, fy, cx, cy)
    means2d = torch.where(vis1, uv, uv0)
    depths = torch.where(visible, p[:, 2], z0)
    det = torch.where(visible, a * c - b * b, torch.ones_like(a))
    conic = torch.stack([c / det, -b / det, a / det], -1)
    opac = torch.sigmoid(opacity_logits)
    return dict(means2d=means2d, depths=depths, conic=conic, opac=opac, lam=lam, visible=visible, radii=radii)


def depth_order(depths: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
    """Indices of the visible Gaussians sorted by depth ascending (stable: equal depths keep array order)."""
    key = torch.where(visible, depths.detach(), torch.full_like(depths, math.inf))
    return torch.argsort(key, stable=True)[: int(visible.sum())]


@torch.no_grad()
def alpha_reach(opac: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
    """Pixel distance beyond which a Gaussian's ``α`` is below ``ALPHA_MIN`` (``-inf``: it never reaches it).

    ``α >= ALPHA_MIN`` needs ``½ dᵀΣ'⁻¹d <= ln(255·σ(o))``; with ``dᵀΣ'⁻¹d >= |d|²/λ_max(Σ')`` that bounds
    ``|d|² <= 2 ln(255·σ(o)) λ_max``. A small margin absorbs rounding, so tile culling never drops a contribution.
    """
    reach2 = (2.0 * torch.log((opac / ALPHA_MIN).clamp_min(1e-30))).clamp_min(0) * lam
    reach = reach2.sqrt() * 1.001 + 1e-3
    return torch.where(opac >= ALPHA_MIN, reach, torch.full_like(reach, -math.inf))


def _render_one(prep, means2d, colors, width, height, background, max_chunk_elements, checkpoint):
    """Pixel stage for one camera; ``means2d`` is the tensor whose gradient the caller reads."""
    dt, dev = colors.dtype, colors.device
    depths, conic, opac, lam, visible = prep["depths"], prep["conic"], prep["opac"], prep["lam"], prep["visible"]

    order = depth_order(depths, visible)
    g_uv, g_conic, g_op, g_col, g_z = means2d[order], conic[order], opac[order], colors[order], depths[order]
    with torch.no_grad():
        reach = alpha_reach(g_op, lam[order])
        gu, gv = g_uv.detach().unbind(-1)

    # tiles: (flat pixel indices, pixel centres [P,2], positions in the sorted list of the Gaussians that reach it)
    jobs = []
    for y0 in range(0, height, TILE):
        y1 = min(y0 + TILE, height)
        for x0 in range(0, width, TILE):
            x1 = min(x0 + TILE, width)
            with torch.no_grad():  # distance from each centre to the tile's rectangle of pixel centres
                ddx = (x0 - gu).clamp_min(0) + (gu - (x1 - 1)).clamp_min(0)
                ddy = (y0 - gv).clamp_min(0) + (gv - (y1 - 1)).clamp_min(0)
                sel = torch.nonzero((reach >= 0) & (ddx * ddx + ddy * ddy <= reach * reach)).flatten()
            if sel.numel() == 0:
                continue
            ys, xs = torch.meshgrid(torch.arange(y0, y1, device=dev), torch.arange(x0, x1, device=dev),
                                    indexing="ij")
            jobs.append(((ys * width + xs).flatten(), torch.stack([xs.flatten(), ys.flatten()], -1).to(dt), sel))
    total = sum(j[0].numel() * j[2].numel() for j in jobs)
    grad_on = torch.is_grad_enabled() and any(v.requires_grad for v in (g_uv, g_conic, g_op, g_col, g_z))
    use_ckpt = grad_on and (checkpoint if checkpoint is not None else total > 4 * max_chunk_elements)
    parts = []
    for idx, pix, sel in jobs:
        step = max(1, max_chunk_elements // sel.numel())
        args = (g_uv[sel], g_conic[sel], g_op[sel], g_col[sel], g_z[sel])
        for s in range(0, pix.shape[0], step):
            if use_ckpt:
                out = torch.utils.checkpoint.checkpoint(_composite, pix[s:s + step], *args, use_reentrant=False)
            else:
                out = _composite(pix[s:s + step], *args)
            parts.append((idx[s:s + step],) + tuple(out))
    rgb = torch.zeros(height * width, 3, dtype=dt, device=dev)
    depth = torch.zeros(height * width, dtype=dt, device=dev)
    T_final = torch.ones(height * width, dtype=dt, device=dev)
    if parts:
        ii = torch.cat([q[0] for q in parts])
        rgb = rgb.index_put((ii,), torch.cat([q[1] for q in parts]))
        depth = depth.index_put((ii,), torch.cat([q[2] for q in parts]))
        T_final = T_final.index_put((ii,), torch.cat([q[3] for q in parts]))
    return finish_output(prep, means2d, rgb, depth, T_final, width, height, background)


def finish_output(prep, means2d, rgb, depth, T_final, width, height, background) -> RasterOutput:
    """Background, alpha and normalised depth from the composited ``rgb [P,3]`` (without background),
    ``depth [P]`` and ``T_final [P]`` of one camera (shared by the back-ends)."""
    alpha = 1.0 - T_final
    rgb = rgb + T_final[:, None] * background
    eps = torch.finfo(rgb.dtype).eps
    return RasterOutput(
        rgb=rgb.reshape(height, width, 3),
        depth=depth.reshape(height, width),
        depth_normalised=torch.where(alpha > eps, depth / alpha.clamp_min(eps),
                                     torch.zeros_like(depth)).reshape(height, width),
        alpha=alpha.reshape(height, width),
        radii=prep["radii"], visible=prep["visible"], means2d=means2d, depths=prep["depths"],
    )


def rasterize_reference(means, quats, log_scales, opacity_logits, colors, T_cw, K, width: int, height: int,
                        near: float = 0.01, far: float = 100.0, background=None, pose_delta=None, *,
                        max_chunk_elements: int = 2 ** 22, checkpoint: bool | None = None) -> RasterOutput:
    """Render ``N`` 3D Gaussians into one camera or a batch of ``C`` cameras, exactly, per pixel.

    Inputs (``N`` Gaussians; dtype and device follow ``means``; the others are converted to them):

    - ``means [N, 3]`` world positions (m); ``quats [N, 4]`` rotations in **(w, x, y, z)** order;
      ``log_scales [N, 3]`` (scale = ``exp``, m); ``opacity_logits [N]`` (opacity = sigmoid);
      ``colors [N, 3]`` used as given (no activation, any range).
    - ``T_cw [4, 4]`` or ``[C, 4, 4]`` world-to-camera; ``K [3, 3]`` or ``[C, 3, 3]`` (a single ``K`` is shared).
    - ``background [3]`` (default zeros); ``pose_delta [6]`` or ``[C, 6]`` = ``(ρ, ω)``, applied as
      ``T_cw' = exp(pose_delta^) · T_cw``.
    - ``max_chunk_elements``: bound on ``pixels x Gaussians`` evaluated at once; ``checkpoint``: recompute the
      per-pixel work in backward (``torch.utils.checkpoint``) to bound memory; default: when the whole image
      holds more than ``4 x max_chunk_elements`` pixel-Gaussian pairs.

    Model: camera-space mean ``p = R μ + t``; culled when ``z <= near`` or ``z >= far``; ``Σ = R(q) S Sᵀ R(q)ᵀ``,
    ``S = diag(exp(log_scales))``; EWA ``Σ' = J W Σ Wᵀ Jᵀ + 0.3 I`` with ``J`` the projection Jacobian at ``p``
    and ``W`` the camera rotation; ``u = (fx x/z + cx, fy y/z + cy)``. Also culled: non-finite or ``det Σ' <= 0``
    and a 3σ box (``3 sqrt(λ_max(Σ'))``) lying fully outside ``[-0.5, W-0.5] x [-0.5, H-0.5]``. Per pixel centre
    ``x`` and surviving Gaussian: ``α = min(0.99, σ(o) exp(-½ dᵀ Σ'⁻¹ d))``, ``d = x - u``, set to 0 when
    ``α < 1/255``; Gaussians sorted by ``z`` ascending (stable); ``T_i = Π_{j<i} (1 - α_j)``; Gaussian ``i``
    contributes only if ``T_i >= 1e-4``; ``C = Σ c_i α_i T_i`` and the pixel is ``C + T_final · background``.
    Every surviving Gaussian is evaluated at every pixel where it can reach ``α >= 1/255`` (there is no 3σ
    truncation of the footprint inside the image).

    Returns a :class:`~blurbench.raster.types.RasterOutput` (``rgb [H, W, 3]``, ``depth``, ``depth_normalised``,
    ``alpha [H, W]``, ``radii``, ``visible``, ``means2d [N, 2]``, ``depths [N]``; a leading ``C`` for batches).
    """
    preps, means2d, single, kw = prepare_cameras(means, quats, log_scales, opacity_logits, colors, T_cw, K, width,
                                                 height, near, far, background, pose_delta)
    colors = kw.pop("colors")
    kw.update(max_chunk_elements=int(max_chunk_elements), checkpoint=checkpoint)
    if single:
        return _render_one(preps[0], means2d, colors, **kw)
    return stack_outputs([_render_one(preps[k], means2d[k], colors, **kw) for k in range(len(preps))], means2d)


def convert_inputs(means, quats, log_scales, opacity_logits, colors, T_cw, K, width, height, background,
                   pose_delta) -> dict:
    """Input checks and conversion to ``means``' dtype and device (shared by the back-ends).

    Returns a dict: ``quats``, ``log_scales``, ``opacity_logits``, ``colors`` (converted), ``T_cw [C,4,4]``,
    ``Ks [C,3,3]``, ``pose_delta [C,6]`` or None, ``single`` (one camera was given: outputs lose the leading
    ``C``), ``width``, ``height`` (ints) and ``background [3]``. Raises ``ValueError`` on a shape mismatch.
    """
    dt, dev = means.dtype, means.device

    def conv(v):
        return torch.as_tensor(v, dtype=dt, device=dev)

    T_cw, K = conv(T_cw), conv(K)
    background = torch.zeros(3, dtype=dt, device=dev) if background is None else conv(background)
    pose_delta = None if pose_delta is None else conv(pose_delta)
    quats, log_scales, opacity_logits, colors = conv(quats), conv(log_scales), conv(opacity_logits), conv(colors)
    N = means.shape[0]
    if (means.ndim != 2 or means.shape != (N, 3) or quats.shape != (N, 4) or log_scales.shape != (N, 3)
            or opacity_logits.shape != (N,) or colors.shape != (N, 3)):
        raise ValueError(f"expected means [N,3], quats [N,4], log_scales [N,3], opacity_logits [N], colors [N,3]; "
                         f"got {tuple(means.shape)}, {tuple(quats.shape)}, {tuple(log_scales.shape)}, "
                         f"{tuple(opacity_logits.shape)}, {tuple(colors.shape)}")
    if T_cw.shape == (4, 4):
        if K.shape != (3, 3) or (pose_delta is not None and pose_delta.shape != (6,)):
            raise ValueError("one camera: K must be [3,3] and pose_delta [6]")
        T_cw, K = T_cw[None], K[None]
        pose_delta = None if pose_delta is None else pose_delta[None]
        single = True
    elif T_cw.ndim == 3 and T_cw.shape[1:] == (4, 4):
        single = False
    else:
        raise ValueError(f"T_cw must be [4,4] or [C,4,4], got {tuple(T_cw.shape)}")
    C = T_cw.shape[0]
    Ks = K.expand(C, 3, 3) if K.shape == (3, 3) else K
    if Ks.shape != (C, 3, 3) or (pose_delta is not None and pose_delta.shape != (C, 6)):
        raise ValueError(f"{C} cameras: K must be [3,3] or [{C},3,3] and pose_delta [{C},6]")
    return dict(quats=quats, log_scales=log_scales, opacity_logits=opacity_logits, colors=colors, T_cw=T_cw,
                Ks=Ks, pose_delta=pose_delta, single=single, width=int(width), height=int(height),
                background=background)


def prepare_cameras(means, quats, log_scales, opacity_logits, colors, T_cw, K, width, height, near, far,
                    background, pose_delta):
    """Input checks and conversion, and the per-Gaussian stage for every camera (shared by the back-ends).

    Returns ``(preps, means2d, single, kw)``: one :func:`_prepare` dict per camera, the (stacked for batches)
    ``means2d`` whose gradient is retained, whether the call was for one camera, and ``kw`` = width, height,
    background and the converted ``colors``.
    """
    c = convert_inputs(means, quats, log_scales, opacity_logits, colors, T_cw, K, width, height, background,
                       pose_delta)
    pd = c["pose_delta"]
    preps = [_prepare(means, c["quats"], c["log_scales"], c["opacity_logits"], c["T_cw"][k], c["Ks"][k],
                      c["width"], c["height"], float(near), float(far), None if pd is None else pd[k])
             for k in range(c["T_cw"].shape[0])]
    single = c["single"]
    means2d = preps[0]["means2d"] if single else torch.stack([q["means2d"] for q in preps])
    if means2d.requires_grad:
        means2d.retain_grad()  # the image is computed from this very tensor: .grad is dL/d(means2d)
    kw = dict(width=c["width"], height=c["height"], background=c["background"], colors=c["colors"])
    return preps, means2d, single, kw


def stack_outputs(outs, means2d) -> RasterOutput:
    """One :class:`RasterOutput` with a leading camera dimension from per-camera outputs."""
    fields = {name: torch.stack([getattr(o, name) for o in outs])
              for name in ("rgb", "depth", "depth_normalised", "alpha", "radii", "visible", "depths")}
    return RasterOutput(means2d=means2d, **fields)

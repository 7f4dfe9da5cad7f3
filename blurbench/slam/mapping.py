"""Mapping: optimise the Gaussian map (and optionally keyframe poses) over a sliding window of keyframes.

Per iteration one keyframe of the window is rendered (the newest one every other iteration, else a random one —
the newest keyframe needs the most work, the others keep what is already there) and the loss is

    w_class · ( λ_rgb · ((1 − 0.2)·L1 + 0.2·(1 − SSIM)) + λ_depth · L1_depth ) + λ_scale · scale regulariser

(BRIEF §4): ``w_class`` is ``w_sharp`` > ``w_deblur`` = ``w_fail`` by the frame's class; the colour terms compare
the exposure-adjusted render ``exp(a) ⊙ I + b`` (``a, b [3]`` learned per keyframe) with the keyframe's target
(the observation; for deblurred frames the deblurred image); the depth term is on pixels with valid observed depth;
the scale regulariser penalises elongated Gaussians: ``mean(max(0, s_max/s_min − r_max))``.

**Scales and exposure.** With ``loss_scales = S > 1`` the colour term is the mean of the same term at ``S`` scales
(:func:`colour_loss` over :func:`image_pyramid`: the render and the target at full resolution and halved by 2×2
means ``S − 1`` times; the depth term stays at full resolution). The exposure ``exp(a)·I + b`` is applied at every
scale: ``exposure_model = "affine"`` shares the keyframe's one ``(a, b)`` (:attr:`Keyframe.exposure`) over the
scales, ``"per_scale"`` learns one per keyframe and scale (BRIEF §4; :attr:`Keyframe.exposure_scales` holds the
coarser ones). ``exposure = False`` compares the raw render (``a = b = 0``, not optimised).

**Ablation switches** (:class:`MappingConfig`): ``fallback`` (failed keyframes through virtual sub-frames, or one
render), ``subframe_render`` (any blur-modelled keyframe through virtual sub-frames, or one render at its mid pose;
both read where keyframes get their frame model, :func:`blurbench.slam.keyframes.blur_frame_model`), ``exposure``,
``exposure_model``, ``class_weights`` (``w_class``, or 1 for every keyframe), ``rejudge_keyframes``
(:meth:`blurbench.slam.backend.MapBackend.reclassify_keyframes`).

**Frame models.** How the map predicts a keyframe's image is the frame's :class:`FrameModel`: a sharp frame is one
render (:class:`SharpFrameModel`); a frame whose blur is modelled (failed frames, BRIEF §3 / Algorithm 1) is the
linear-light average of ``N_sub`` virtual sub-frames rendered along the exposure from its start to its end pose
(:class:`SubframeModel`: the motion model's ``"endpoints"`` instants ``u = linspace(0, 1, N)`` on the path start →
mid → end, SLERP + lerp, :func:`blurbench.motion.subframe_poses`). A learned per-pixel blur model (the Blur Proposal
Network) plugs in as another :class:`FrameModel` without touching the mapper.

Densification follows 3D Gaussian Splatting: screen-space positional gradients are accumulated per Gaussian;
those above a threshold are cloned when small and split in two when large; transparent and huge Gaussians are
pruned. New keyframes seed Gaussians where the map is empty or behind the observation
(:meth:`~blurbench.slam.gaussians.GaussianMap.seed_mask`).
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import torch
import torch.nn.functional as F

from ..color import srgb_to_linear_torch, linear_to_srgb_torch
from ..ssim import ssim_torch
from ..geometry import invert_T
from ..motion import subframe_poses
from ..raster import rasterize
from ..raster.reference import se3_exp_torch
from .gaussians import GaussianMap


from .config import MappingConfig  # noqa: F401  (defined there without torch, re-exported)


@dataclass
class Keyframe:
    """A keyframe as the mapper sees it (mapping resolution ``H x W``)."""

    kf_id: int
    frame_index: int
    timestamp_s: float
    T_wc: np.ndarray
    """``[4, 4]`` float64 camera-to-world (refined in place by pose optimisation)."""
    target_rgb: torch.Tensor
    """``[H, W, 3]`` sRGB in [0, 1]: the observation, or the deblurred image for deblurred frames."""
    depth_m: torch.Tensor
    """``[H, W]`` observed depth (m), 0 = invalid."""
    frame_class: str
    """``sharp`` | ``deblurred`` | ``failed``."""
    model: "FrameModel"
    exposure: torch.Tensor = field(default_factory=lambda: torch.zeros(2, 3))
    """``[2, 3]``: per-channel ``(a, b)`` of ``exp(a)·I + b`` (at full resolution; with ``exposure_model="affine"``
    at every scale)."""
    exposure_scales: torch.Tensor = field(default_factory=lambda: torch.zeros(0, 2, 3))
    """``[S − 1, 2, 3]``: ``exposure_model="per_scale"`` only, the ``(a, b)`` of the coarser scales ``1 .. S − 1``
    of the colour loss (empty otherwise)."""


class FrameModel(Protocol):
    """Predicts a keyframe's image and depth from the map."""

    def predict(self, gmap: GaussianMap, kf: Keyframe, K: torch.Tensor, width: int, height: int,
                pose_delta: torch.Tensor | None, cfg: MappingConfig) -> tuple[torch.Tensor, torch.Tensor,
                                                                             torch.Tensor]:
        """``(rgb [H,W,3] sRGB, depth_normalised [H,W] m, alpha [H,W])`` and must keep ``means2d`` reachable
        through :attr:`last_means2d` for densification."""
        ...

    def poses(self, T_wc: np.ndarray) -> list[np.ndarray]:
        """The camera poses ``predict`` renders from, for a keyframe at ``T_wc`` (what the local map must cover)."""
        ...


def _render(gmap: GaussianMap, T_wc: np.ndarray, K: torch.Tensor, width: int, height: int,
            pose_delta: torch.Tensor | None, cfg: MappingConfig):
    T_cw = torch.as_tensor(invert_T(T_wc), dtype=torch.float32, device=gmap.device)
    return rasterize(*gmap.render_args(), T_cw, K, width, height, near=cfg.near, far=cfg.far,
                     pose_delta=pose_delta)


class SharpFrameModel:
    """One render at the keyframe pose."""

    last_means2d: torch.Tensor | None = None

    def predict(self, gmap, kf, K, width, height, pose_delta, cfg):
        out = _render(gmap, kf.T_wc, K, width, height, pose_delta, cfg)
        self.last_means2d = out.means2d
        return out.rgb, out.depth_normalised, out.alpha

    def poses(self, T_wc):
        return [T_wc]


class SubframeModel:
    """Virtual sub-frames (BRIEF §4): the average, in linear light, of ``n_sub`` renders at poses interpolated from
    ``T_wc_start`` to ``T_wc_end`` (the exposure), each given relative to the keyframe pose so that pose refinement
    of the keyframe moves the whole exposure with it.

    T_mid_start, T_mid_end: ``[4, 4]`` the exposure start / end cameras in the keyframe's (mid-exposure) camera
    frame (``T_c_mid_c_start``). The instants are the motion model's ``"endpoints"`` rule (the first and last
    virtual cameras on the exposure's start and end poses, the paper's ``u = linspace(0, 1, N_sub)``; the middle one,
    for odd ``n_sub``, exactly at the keyframe pose), on the path of :func:`blurbench.motion.subframe_poses`."""

    last_means2d: torch.Tensor | None = None

    def __init__(self, T_mid_start: np.ndarray, T_mid_end: np.ndarray, n_sub: int = 3):
        self.T_mid_start = np.asarray(T_mid_start, dtype=np.float64)
        self.T_mid_end = np.asarray(T_mid_end, dtype=np.float64)
        self.n_sub = max(1, int(n_sub))

    def poses(self, T_wc):
        sub = subframe_poses(invert_T(self.T_mid_start), invert_T(self.T_mid_end), self.n_sub, "endpoints")
        return [T_wc @ invert_T(T_c_s_c_mid) for T_c_s_c_mid in sub]

    def predict(self, gmap, kf, K, width, height, pose_delta, cfg):
        rgbs, depths, alphas, m2 = [], [], [], []
        for T in self.poses(kf.T_wc):
            out = _render(gmap, T, K, width, height, pose_delta, cfg)
            rgbs.append(srgb_to_linear_torch(out.rgb.clamp(0, 1)))
            depths.append(out.depth_normalised)
            alphas.append(out.alpha)
            m2.append(out.means2d)
        self.last_means2d = m2[len(m2) // 2]
        rgb = linear_to_srgb_torch(torch.stack(rgbs).mean(0))
        return rgb, torch.stack(depths).mean(0), torch.stack(alphas).mean(0)


def image_pyramid(img: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """``[img, img halved, ...]``: ``levels`` images ``[H_s, W_s, 3]``, each the 2×2 mean of the one before
    (``H_s = H // 2^s``; an odd last row or column is dropped)."""
    out = [img]
    x = img.permute(2, 0, 1)[None]
    for _ in range(1, int(levels)):
        x = F.avg_pool2d(x, 2)
        out.append(x[0].permute(1, 2, 0))
    return out


def colour_loss(renders: list[torch.Tensor], targets: list[torch.Tensor], exposures: list[torch.Tensor] | None,
                ssim_weight: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The colour term of the mapping loss over scales: the mean over ``s`` of
    ``(1 − ssim_weight)·L1 + ssim_weight·(1 − SSIM)`` between ``exp(a_s)·R_s + b_s`` and ``T_s``.

    renders, targets: per scale ``[H_s, W_s, 3]`` sRGB (finest first); exposures: per scale ``[2, 3]`` ``(a_s, b_s)``
    (per colour channel), or None for no exposure compensation. Returns ``(loss, L1 at the finest scale)``."""
    terms, l1_0 = [], None
    for s, (r, t) in enumerate(zip(renders, targets)):
        if exposures is not None:
            a, b = exposures[s][0], exposures[s][1]
            r = torch.exp(a) * r + b
        l1 = (r - t).abs().mean()
        terms.append((1 - ssim_weight) * l1 + ssim_weight * (1 - ssim_torch(r, t)))
        if s == 0:
            l1_0 = l1
    return (terms[0] if len(terms) == 1 else torch.stack(terms).mean()), l1_0


class Mapper:
    """Optimises a :class:`GaussianMap` over keyframes. Device and dtype follow the map (float32)."""

    def __init__(self, cfg: MappingConfig, K: torch.Tensor, width: int, height: int):
        from ..errors import ConfigError
        from ..ssim import SSIM_MIN_SIZE

        coarsest = min(int(width), int(height)) // 2 ** (int(cfg.loss_scales) - 1)
        if coarsest < SSIM_MIN_SIZE:
            raise ConfigError(f"mapping.loss_scales={cfg.loss_scales} at {width}x{height}: the coarsest scale would "
                              f"be {coarsest} px on its short side, SSIM needs at least {SSIM_MIN_SIZE}; use fewer "
                              "scales")
        self.cfg = cfg
        self.K = K
        self.width, self.height = int(width), int(height)
        self.rng = random.Random(cfg.seed)  # the window keyframe drawn per iteration
        # densification's split offsets: a generator of its own (CPU, moved to the map's device), never torch's
        # global one, which a fresh process seeds at random: two runs of one configuration give one map
        self.torch_gen = torch.Generator().manual_seed(int(cfg.seed))
        self.iterations_done = 0

    def class_weight(self, frame_class: str) -> float:
        c = self.cfg
        if not c.class_weights:
            return 1.0
        return {"sharp": c.w_sharp, "deblurred": c.w_deblur, "failed": c.w_fail}[frame_class]

    def loss(self, gmap: GaussianMap, kf: Keyframe, pose_delta: torch.Tensor | None):
        """The per-keyframe loss (module docstring) and the ``means2d`` tensor of the render."""
        c = self.cfg
        rgb, depth, _alpha = kf.model.predict(gmap, kf, self.K, self.width, self.height, pose_delta, c)
        S = int(c.loss_scales)
        colour, l1 = colour_loss(image_pyramid(rgb, S), image_pyramid(kf.target_rgb, S),
                                 self.scale_exposures(kf) if c.exposure else None, c.ssim_weight)
        valid = kf.depth_m > 0
        ldepth = (depth - kf.depth_m).abs()[valid].mean() if bool(valid.any()) else rgb.sum() * 0
        loss = self.class_weight(kf.frame_class) * (c.lambda_rgb * colour + c.lambda_depth * ldepth)
        if len(gmap) and c.lambda_scale > 0:
            s = gmap.log_scales
            ratio = torch.exp(s.max(-1).values - s.min(-1).values)
            loss = loss + c.lambda_scale * (ratio - c.max_anisotropy).clamp_min(0).mean()
        return loss, kf.model.last_means2d, float(l1.detach())

    def scale_exposures(self, kf: Keyframe) -> list[torch.Tensor]:
        """The ``[2, 3]`` ``(a, b)`` of each scale of ``kf``'s colour loss (module docstring)."""
        S = int(self.cfg.loss_scales)
        if self.cfg.exposure_model == "per_scale" and S > 1:
            return [kf.exposure] + [kf.exposure_scales[s] for s in range(S - 1)]
        return [kf.exposure] * S

    def optimize(self, gmap: GaussianMap, window: list[Keyframe], iterations: int | None = None,
                 fixed_kf_ids: set[int] | None = None, optimize_poses: bool | None = None) -> dict:
        """Run ``iterations`` steps over ``window`` (newest last). Keyframes in ``fixed_kf_ids`` (default: the
        first keyframe of the whole map, id 0) keep their pose. Returns statistics."""
        c = self.cfg
        iterations = c.iterations if iterations is None else int(iterations)
        if not window or len(gmap) == 0 or iterations <= 0:
            return {"iterations": 0}
        opt_poses = c.optimize_poses if optimize_poses is None else optimize_poses
        fixed = {0} if fixed_kf_ids is None else set(fixed_kf_ids)
        # only the Gaussians the window's views can see take part (a local map): the others would get no gradient
        # but cost projection, autograd and Adam time every iteration; they are put back afterwards
        frozen = None
        if c.local_map:
            poses = [T for kf in window for T in kf.model.poses(kf.T_wc)]
            vis = gmap.visible_mask(poses, self.K, self.width, self.height, c.near, c.far)
            if not bool(vis.all()):
                frozen = gmap.split_off(vis)
        if len(gmap) == 0:
            if frozen is not None:
                gmap.merge(frozen)
            return {"iterations": 0}
        leaves = {n: t.detach().clone().requires_grad_(True) for n, t in gmap.params().items()}
        for n, t in leaves.items():
            setattr(gmap, n, t)
        deltas = {kf.kf_id: torch.zeros(6, device=gmap.device, requires_grad=True)
                  for kf in window if opt_poses and kf.kf_id not in fixed}
        per_scale = c.exposure_model == "per_scale" and c.loss_scales > 1
        for kf in window:
            kf.exposure = kf.exposure.detach().to(gmap.device).requires_grad_(c.exposure)
            if per_scale:  # coarser scales a keyframe has no (a, b) for yet start at the identity
                es = kf.exposure_scales.detach().to(gmap.device)
                missing = c.loss_scales - 1 - es.shape[0]
                if missing > 0:
                    es = torch.cat([es, torch.zeros(missing, 2, 3, device=gmap.device)])
                kf.exposure_scales = es[:c.loss_scales - 1].requires_grad_(c.exposure)
        opt = self._make_optimizer(leaves, window, deltas)
        grad_acc = torch.zeros(len(gmap), device=gmap.device)
        grad_cnt = torch.zeros(len(gmap), device=gmap.device)
        l1s = []
        for it in range(iterations):
            kf = window[-1] if (it % 2 == 0 or len(window) == 1) else self.rng.choice(window[:-1])
            opt.zero_grad(set_to_none=True)
            loss, m2, l1 = self.loss(gmap, kf, deltas.get(kf.kf_id))
            loss.backward()
            opt.step()
            l1s.append(l1)
            if m2 is not None and m2.grad is not None:
                g = m2.grad.detach().norm(dim=-1)
                grad_acc += g
                grad_cnt += (g > 0).float()
            if c.densify_every and (it + 1) % c.densify_every == 0 and it + 1 < iterations:
                self._fold_poses(window, deltas)
                self._densify_and_prune(gmap, grad_acc, grad_cnt)
                leaves = gmap.params()
                grad_acc = torch.zeros(len(gmap), device=gmap.device)
                grad_cnt = torch.zeros(len(gmap), device=gmap.device)
                deltas = {k: torch.zeros(6, device=gmap.device, requires_grad=True) for k in deltas}
                opt = self._make_optimizer(leaves, window, deltas)
        self._fold_poses(window, deltas)
        gmap.set_params({n: t.detach() for n, t in gmap.params().items()})
        for kf in window:
            kf.exposure = kf.exposure.detach()
            kf.exposure_scales = kf.exposure_scales.detach()
        removed = gmap.keep_only(gmap.prune_mask(c.prune_opacity, c.prune_scale_m))
        if frozen is not None:
            gmap.merge(frozen)
        self.iterations_done += iterations
        return {"iterations": iterations, "l1_first": l1s[0], "l1_last": l1s[-1], "pruned": removed,
                "gaussians": len(gmap)}

    def _make_optimizer(self, leaves, window, deltas):
        c = self.cfg
        for n in leaves:
            leaves[n].requires_grad_(True)
        groups = [{"params": [leaves["means"]], "lr": c.lr_means},
                  {"params": [leaves["quats"]], "lr": c.lr_quats},
                  {"params": [leaves["log_scales"]], "lr": c.lr_log_scales},
                  {"params": [leaves["opacity_logits"]], "lr": c.lr_opacity},
                  {"params": [leaves["colors"]], "lr": c.lr_colors}]
        if c.exposure:
            ex = [kf.exposure for kf in window]
            if c.exposure_model == "per_scale" and c.loss_scales > 1:
                ex += [kf.exposure_scales for kf in window]
            groups.append({"params": ex, "lr": c.lr_exposure})
        if deltas:
            groups.append({"params": list(deltas.values()), "lr": c.lr_pose})
        return torch.optim.Adam(groups, eps=1e-15)

    @staticmethod
    def _fold_poses(window, deltas) -> None:
        """``T_cw' = exp(δ^) T_cw`` for every refined keyframe, i.e. ``T_wc' = T_wc · exp(δ^)⁻¹``."""
        for kf in window:
            d = deltas.get(kf.kf_id)
            if d is None:
                continue
            E = se3_exp_torch(d.detach().double().cpu()).numpy()
            kf.T_wc = kf.T_wc @ invert_T(E)
            with torch.no_grad():
                d.zero_()

    @torch.no_grad()
    def _densify_and_prune(self, gmap: GaussianMap, grad_acc: torch.Tensor, grad_cnt: torch.Tensor) -> None:
        c = self.cfg
        mean_grad = grad_acc / grad_cnt.clamp_min(1)
        seen = grad_cnt > 0
        hot = torch.zeros_like(seen)
        if c.densify_fraction > 0 and int(seen.sum()) > 0:
            cut = torch.quantile(mean_grad[seen].float(), 1.0 - min(1.0, c.densify_fraction))
            hot = seen & (mean_grad >= cut) & (mean_grad > 0)
        room = c.max_gaussians - len(gmap)
        if room <= 0:
            hot[:] = False
        elif int(hot.sum()) > room:
            idx = torch.nonzero(hot).flatten()
            top = torch.topk(mean_grad[idx], room).indices
            hot[:] = False
            hot[idx[top]] = True
        big = gmap.log_scales.max(-1).values > float(np.log(c.split_scale_m))
        clone, split = hot & ~big, hot & big
        p = {n: t.detach().clone() for n, t in gmap.params().items()}
        new = {n: [p[n]] for n in p}
        anchors = [gmap.anchor]
        if bool(clone.any()):
            for n in p:
                new[n].append(p[n][clone])
            anchors.append(gmap.anchor[clone])
        if bool(split.any()):
            # two children sampled from the parent Gaussian, each 1/1.6 of its scale (3DGS)
            from ..raster.reference import quat_to_rotmat_wxyz

            R = quat_to_rotmat_wxyz(p["quats"][split])
            s = torch.exp(p["log_scales"][split])
            kids = []
            for _ in range(2):
                noise = torch.randn(s.shape, generator=self.torch_gen, dtype=s.dtype).to(s.device)
                off = (R @ (noise * s)[..., None])[..., 0]
                kids.append(p["means"][split] + off)
            p["log_scales"][split] -= float(np.log(1.6))
            p["means"][split] = kids[0]
            new["means"].append(kids[1])
            for n in ("quats", "log_scales", "opacity_logits", "colors"):
                new[n].append(p[n][split])
            anchors.append(gmap.anchor[split])
        gmap.set_params({n: torch.cat(v) for n, v in new.items()})
        gmap.anchor = torch.cat(anchors)
        gmap.keep_only(gmap.prune_mask(c.prune_opacity, c.prune_scale_m))

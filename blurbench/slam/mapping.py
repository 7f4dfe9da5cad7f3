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
(:meth:`blurbench.slam.backend.MapBackend.reclassify_keyframes`), ``bpn`` and ``subframe_poses`` (below; both off
by default, and off the mapper runs exactly as before they existed).

**Frame models.** How the map predicts a keyframe's image is the frame's :class:`FrameModel`: a sharp frame is one
render (:class:`SharpFrameModel`); a frame whose blur is modelled (failed frames, BRIEF §3 / Algorithm 1) is the
linear-light average of ``N_sub`` virtual sub-frames rendered along the exposure from its start to its end pose
(:class:`SubframeModel`: the motion model's ``"endpoints"`` instants ``u = linspace(0, 1, N)`` on the path start →
mid → end, SLERP + lerp, :func:`blurbench.motion.subframe_poses`).

**Blur Proposal Network** (``mapping.bpn``, :mod:`blurbench.slam.bpn`): for every keyframe that is not sharp
(deblurred, failed, re-judged) the frame model hands each render — each virtual sub-frame of a failed one, before
the average — in linear light through the map's one BPN with the keyframe's embedding
(:attr:`Keyframe.bpn_embedding`), ``(1 − m)·C + m·(C ⊗ h)``, kernel size by the keyframe's iterations so far
(:attr:`Keyframe.bpn_iterations`, ``bpn_switch_iterations``); the loss gains ``λ_sparse·mean(m)``. The network's
weights and the window's embeddings are one more Adam group (``lr_bpn``). Sharp keyframes never see it, and the
written renders are the map's own (the BPN models the camera, not the scene).

**Exposure trajectories** (``mapping.subframe_poses``): a keyframe mapped through virtual sub-frames gets a ``[2, 6]``
se(3) increment of its exposure start and end cameras (:class:`SubframeModel`), one more Adam group
(``lr_subframe_pose``) with the prior ``λ_traj·Σ‖ξ_prior + δ‖²`` towards the tracker's estimate
(``lambda_subframe_prior``, :meth:`SubframeModel.prior_twists`), folded into the model after the optimisation (and
before each densification) as the keyframe pose increments are.

**Coarse stages** (``Mapper.optimize(..., scale=n)``, the final refinement's coarse-to-fine pass,
:meth:`blurbench.slam.backend.MapBackend.final_refinement`): the renders at ``W // n x H // n`` with the intrinsics
of ``n x n`` pixel blocks (:func:`scale_intrinsics`), compared with the targets shrunk by area means
(:func:`downsample_view`: colour in linear light, depth over valid pixels; :class:`ScaleView`); with
``exposure_model="per_scale"`` a stage ``2^l`` times smaller starts at the exposure of scale ``l``. ``scale=1`` is
the mapping resolution, exactly as before. ``optimize``'s ``fixed_kf_ids`` / ``optimize_poses`` / ``lr_pose``
choose which keyframes' poses are refined and how fast (the final pass: only the failed ones).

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
from ..geometry import invert_T, se3_log
from ..motion import exposure_instants, subframe_poses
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
    bpn_embedding: torch.Tensor | None = None
    """``[bpn_embedding_dim]``: the keyframe's Blur Proposal Network embedding (``mapping.bpn``; made at its first
    optimisation as a blur-modelled keyframe)."""
    bpn_iterations: int = 0
    """Mapping iterations run with the keyframe in the window since it got its BPN (the coarse-to-fine schedule)."""


class FrameModel(Protocol):
    """Predicts a keyframe's image and depth from the map."""

    def predict(self, gmap: GaussianMap, kf: Keyframe, K: torch.Tensor, width: int, height: int,
                pose_delta: torch.Tensor | None, cfg: MappingConfig, blur=None,
                subframe_delta: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(rgb [H,W,3] sRGB, depth_normalised [H,W] m, alpha [H,W])`` and must keep ``means2d`` reachable
        through :attr:`last_means2d` for densification.

        blur: None, or a callable ``(rgb_linear [H,W,3], depth [H,W]) -> rgb_linear [H,W,3]`` applied to each
        render in linear light before anything else (the Blur Proposal Network, :mod:`blurbench.slam.bpn`);
        subframe_delta: None, or ``[2, 6]`` se(3) increments of the exposure start / end poses
        (:class:`SubframeModel` only)."""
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

    def predict(self, gmap, kf, K, width, height, pose_delta, cfg, blur=None, subframe_delta=None):
        out = _render(gmap, kf.T_wc, K, width, height, pose_delta, cfg)
        self.last_means2d = out.means2d
        if blur is None:
            return out.rgb, out.depth_normalised, out.alpha
        rgb = linear_to_srgb_torch(blur(srgb_to_linear_torch(out.rgb.clamp(0, 1)), out.depth_normalised))
        return rgb, out.depth_normalised, out.alpha

    def poses(self, T_wc):
        return [T_wc]


class SubframeModel:
    """Virtual sub-frames (BRIEF §4): the average, in linear light, of ``n_sub`` renders at poses interpolated from
    ``T_wc_start`` to ``T_wc_end`` (the exposure), each given relative to the keyframe pose so that pose refinement
    of the keyframe moves the whole exposure with it.

    T_mid_start, T_mid_end: ``[4, 4]`` the exposure start / end cameras in the keyframe's (mid-exposure) camera
    frame (``T_c_mid_c_start``). The instants are the motion model's ``"endpoints"`` rule (the first and last
    virtual cameras on the exposure's start and end poses, the paper's ``u = linspace(0, 1, N_sub)``; the middle one,
    for odd ``n_sub``, exactly at the keyframe pose), on the path of :func:`blurbench.motion.subframe_poses`.

    **Exposure-trajectory optimisation** (``mapping.subframe_poses``): ``subframe_delta [2, 6]`` = se(3) increments
    ``(ξ_s, ξ_e)`` of the start and end cameras, ``T_c_start_c_mid' = exp(ξ_s^) · T_c_start_c_mid`` (the keyframe
    pose increments' convention). The sub-camera at instant ``u`` gets ``exp((w·ξ)^)`` on its render, with
    ``w = 1 − 2u`` of ``ξ_s`` before mid-exposure and ``w = 2u − 1`` of ``ξ_e`` after it: exact at the start and end
    cameras, the correction spread along each half of the path in between, the mid camera untouched (it is the
    keyframe pose). With a keyframe pose increment too, the two are added (first order). :meth:`fold` writes the
    increments into ``T_mid_start`` / ``T_mid_end``; ``T_mid_start_prior`` / ``T_mid_end_prior`` keep the tracker's
    estimate that the prior term pulls towards (:meth:`prior_twists`)."""

    last_means2d: torch.Tensor | None = None

    def __init__(self, T_mid_start: np.ndarray, T_mid_end: np.ndarray, n_sub: int = 3,
                 T_mid_start_prior: np.ndarray | None = None, T_mid_end_prior: np.ndarray | None = None):
        self.T_mid_start = np.asarray(T_mid_start, dtype=np.float64)
        self.T_mid_end = np.asarray(T_mid_end, dtype=np.float64)
        self.n_sub = max(1, int(n_sub))
        self.T_mid_start_prior = (self.T_mid_start.copy() if T_mid_start_prior is None else
                                  np.asarray(T_mid_start_prior, dtype=np.float64))
        self.T_mid_end_prior = (self.T_mid_end.copy() if T_mid_end_prior is None else
                                np.asarray(T_mid_end_prior, dtype=np.float64))

    def state(self) -> tuple:
        """What a checkpoint keeps: ``SubframeModel(*state)`` rebuilds the model."""
        return (self.T_mid_start, self.T_mid_end, self.n_sub, self.T_mid_start_prior, self.T_mid_end_prior)

    def poses(self, T_wc):
        sub = subframe_poses(invert_T(self.T_mid_start), invert_T(self.T_mid_end), self.n_sub, "endpoints")
        return [T_wc @ invert_T(T_c_s_c_mid) for T_c_s_c_mid in sub]

    def delta_weights(self) -> list[tuple[int, float]]:
        """Per sub-camera ``(endpoint, w)``: which increment (0 start, 1 end) moves it, by how much (class
        docstring); ``(0, 0.0)`` for the mid camera."""
        out = []
        for u in exposure_instants(self.n_sub, "endpoints"):
            out.append((0, 1.0 - 2.0 * u) if u < 0.5 else ((1, 2.0 * u - 1.0) if u > 0.5 else (0, 0.0)))
        return out

    def prior_twists(self) -> np.ndarray:
        """``[2, 6]``: the twists ``log(T_c_x_c_mid · T_c_x_c_mid,prior⁻¹)`` from the tracker's start / end cameras to
        the current ones (``x`` = start, end); the increment ``ξ`` adds to them to first order."""
        return np.stack([se3_log(invert_T(T) @ P) for T, P in ((self.T_mid_start, self.T_mid_start_prior),
                                                                (self.T_mid_end, self.T_mid_end_prior))])

    def fold(self, subframe_delta: torch.Tensor) -> None:
        """Write ``subframe_delta [2, 6]`` into the exposure poses (``T_mid_x' = T_mid_x · exp(ξ_x^)⁻¹``) and zero
        it."""
        d = subframe_delta.detach().double().cpu()
        self.T_mid_start = self.T_mid_start @ invert_T(se3_exp_torch(d[0]).numpy())
        self.T_mid_end = self.T_mid_end @ invert_T(se3_exp_torch(d[1]).numpy())
        with torch.no_grad():
            subframe_delta.zero_()

    def predict(self, gmap, kf, K, width, height, pose_delta, cfg, blur=None, subframe_delta=None):
        rgbs, depths, alphas, m2 = [], [], [], []
        weights = self.delta_weights() if subframe_delta is not None else None
        for s, T in enumerate(self.poses(kf.T_wc)):
            pd = pose_delta
            if weights is not None and weights[s][1] != 0.0:
                end, w = weights[s]
                pd = w * subframe_delta[end] if pose_delta is None else pose_delta + w * subframe_delta[end]
            out = _render(gmap, T, K, width, height, pd, cfg)
            lin = srgb_to_linear_torch(out.rgb.clamp(0, 1))
            rgbs.append(lin if blur is None else blur(lin, out.depth_normalised))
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
                ssim_weight: float, ssim_implementation: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """The colour term of the mapping loss over scales: the mean over ``s`` of
    ``(1 − ssim_weight)·L1 + ssim_weight·(1 − SSIM)`` between ``exp(a_s)·R_s + b_s`` and ``T_s``.

    renders, targets: per scale ``[H_s, W_s, 3]`` sRGB (finest first); exposures: per scale ``[2, 3]`` ``(a_s, b_s)``
    (per colour channel), or None for no exposure compensation; ssim_implementation: that of
    :func:`blurbench.ssim.ssim_torch`. Returns ``(loss, L1 at the finest scale)``."""
    terms, l1_0 = [], None
    for s, (r, t) in enumerate(zip(renders, targets)):
        if exposures is not None:
            a, b = exposures[s][0], exposures[s][1]
            r = torch.exp(a) * r + b
        l1 = (r - t).abs().mean()
        terms.append((1 - ssim_weight) * l1 + ssim_weight * (1 - ssim_torch(r, t, implementation=ssim_implementation)))
        if s == 0:
            l1_0 = l1
    return (terms[0] if len(terms) == 1 else torch.stack(terms).mean()), l1_0


def scale_intrinsics(K: torch.Tensor, factor: int) -> torch.Tensor:
    """``K [3, 3]`` of the camera whose pixels are ``factor x factor`` blocks of ``K``'s (the image shrunk by
    :func:`downsample_view`): ``f' = f / n``, ``c' = (c + 0.5) / n − 0.5`` (pixel centres at integer coordinates,
    the rasteriser's convention)."""
    n = float(factor)
    out = K.clone()
    out[0, 0], out[1, 1] = K[0, 0] / n, K[1, 1] / n
    out[0, 2], out[1, 2] = (K[0, 2] + 0.5) / n - 0.5, (K[1, 2] + 0.5) / n - 0.5
    return out


def downsample_view(rgb: torch.Tensor, depth_m: torch.Tensor, factor: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A keyframe's target at ``1/factor`` of its size by area means over ``factor x factor`` blocks (a trailing
    partial block dropped: ``H' = H // factor``).

    rgb: ``[H, W, 3]`` sRGB in [0, 1], averaged in linear light; depth_m: ``[H, W]`` metres (0 = invalid), the mean
    of a block's valid pixels (0 where it has none). Returns ``(rgb [H', W', 3] sRGB, depth_m [H', W'])``;
    ``factor = 1`` returns the inputs themselves."""
    n = int(factor)
    if n == 1:
        return rgb, depth_m
    lin = srgb_to_linear_torch(rgb.clamp(0, 1)).permute(2, 0, 1)[None]
    out_rgb = linear_to_srgb_torch(F.avg_pool2d(lin, n)[0].permute(1, 2, 0))
    valid = (depth_m > 0).to(depth_m.dtype)[None, None]
    total = F.avg_pool2d((depth_m * (depth_m > 0))[None, None], n)[0, 0]
    share = F.avg_pool2d(valid, n)[0, 0]
    out_depth = torch.where(share > 0, total / share.clamp_min(1e-12), torch.zeros_like(total))
    return out_rgb, out_depth


@dataclass
class ScaleView:
    """What the mapper renders and compares at one stage of a coarse-to-fine pass: ``1/factor`` of the mapping
    resolution (:meth:`Mapper.view_at`)."""

    factor: int
    level: int
    """``log2(factor)`` when ``factor`` is a power of two (the per-scale exposure it starts at), else 0."""
    K: torch.Tensor
    """``[3, 3]`` scaled intrinsics (:func:`scale_intrinsics`)."""
    width: int
    height: int
    targets: dict[int, tuple[torch.Tensor, torch.Tensor]] = field(default_factory=dict)
    """Per keyframe id: ``(rgb [h, w, 3] sRGB, depth_m [h, w])`` (:func:`downsample_view`; filled on first use)."""

    def target(self, kf: "Keyframe") -> tuple[torch.Tensor, torch.Tensor]:
        t = self.targets.get(kf.kf_id)
        if t is None:
            t = self.targets[kf.kf_id] = downsample_view(kf.target_rgb, kf.depth_m, self.factor)
        return t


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
        self.bpn = None
        """The map's Blur Proposal Network (:mod:`blurbench.slam.bpn`; built at first use with ``mapping.bpn``)."""

    def view_at(self, factor: int = 1) -> ScaleView | None:
        """The :class:`ScaleView` at ``1/factor`` of the mapping resolution (``W // factor x H // factor``);
        None for ``factor = 1`` (the mapping resolution itself, the mapper's own ``K``, ``width``, ``height``)."""
        from ..errors import ConfigError
        from ..ssim import SSIM_MIN_SIZE

        n = int(factor)
        if n < 1:
            raise ConfigError(f"Mapper.view_at: the downsampling factor must be >= 1, got {factor}")
        if n == 1:
            return None
        w, h = self.width // n, self.height // n
        coarsest = min(w, h) // 2 ** (int(self.cfg.loss_scales) - 1)
        if coarsest < SSIM_MIN_SIZE:
            raise ConfigError(f"a mapping stage at 1/{n} of {self.width}x{self.height} is {w}x{h}; with "
                              f"mapping.loss_scales={self.cfg.loss_scales} its coarsest scale would be {coarsest} px "
                              f"on its short side, SSIM needs at least {SSIM_MIN_SIZE} (final_scales too large)")
        level = n.bit_length() - 1 if n & (n - 1) == 0 else 0
        return ScaleView(n, level, scale_intrinsics(self.K, n), w, h)

    def bpn_network(self, device):
        """The map's :class:`~blurbench.slam.bpn.BlurProposalNetwork` (built on ``device`` at the first call, seeded by
        ``mapping.seed``)."""
        if self.bpn is None:
            from .bpn import BlurProposalNetwork

            c = self.cfg
            self.bpn = BlurProposalNetwork(c.bpn_embedding_dim, c.bpn_hidden, c.bpn_frequencies,
                                           max(c.bpn_kernel_sizes), seed=c.seed,
                                           downsample=c.bpn_downsample).to(device)
        return self.bpn

    def uses_bpn(self, kf: Keyframe) -> bool:
        """``kf`` is predicted through the BPN: ``mapping.bpn`` on and the keyframe not sharp."""
        return bool(self.cfg.bpn) and kf.frame_class != "sharp"

    def _bpn_blur(self, kf: Keyframe, iteration: int, masks: list):
        """The ``blur`` callable of ``kf``'s frame model at this call's ``iteration`` (kernel size from the keyframe's
        iterations so far); appends each mask to ``masks``."""
        from .bpn import kernel_size_at

        c = self.cfg
        net = self.bpn_network(kf.target_rgb.device)
        if kf.bpn_embedding is None:
            kf.bpn_embedding = torch.zeros(c.bpn_embedding_dim, device=kf.target_rgb.device)
        size = kernel_size_at(kf.bpn_iterations + iteration, c.bpn_kernel_sizes, c.bpn_switch_iterations)

        def blur(rgb_linear, depth):
            out, mask = net.blur(rgb_linear, depth, kf.bpn_embedding, size)
            masks.append(mask)
            return out

        return blur

    def class_weight(self, frame_class: str) -> float:
        c = self.cfg
        if not c.class_weights:
            return 1.0
        return {"sharp": c.w_sharp, "deblurred": c.w_deblur, "failed": c.w_fail}[frame_class]

    def loss(self, gmap: GaussianMap, kf: Keyframe, pose_delta: torch.Tensor | None,
             subframe_delta: torch.Tensor | None = None, iteration: int = 0, view: ScaleView | None = None):
        """The per-keyframe loss (module docstring) and the ``means2d`` tensor of the render. ``subframe_delta``:
        ``[2, 6]`` exposure start / end increments (``mapping.subframe_poses``); ``iteration``: this optimisation's
        step (the BPN's coarse-to-fine schedule); ``view``: render and compare at a coarser stage's resolution
        (:meth:`view_at`; None: the mapping resolution)."""
        c = self.cfg
        masks: list[torch.Tensor] = []
        extra = {}
        if self.uses_bpn(kf):
            extra["blur"] = self._bpn_blur(kf, iteration, masks)
        if subframe_delta is not None:
            extra["subframe_delta"] = subframe_delta
        if view is None:
            K, width, height, target, target_depth, level = self.K, self.width, self.height, kf.target_rgb, \
                kf.depth_m, 0
        else:
            (target, target_depth), K, width, height, level = view.target(kf), view.K, view.width, view.height, \
                view.level
        rgb, depth, _alpha = kf.model.predict(gmap, kf, K, width, height, pose_delta, c, **extra)
        S = int(c.loss_scales)
        colour, l1 = colour_loss(image_pyramid(rgb, S), image_pyramid(target, S),
                                 self.scale_exposures(kf, level) if c.exposure else None, c.ssim_weight,
                                 c.ssim_implementation)
        valid = target_depth > 0
        ldepth = (depth - target_depth).abs()[valid].mean() if bool(valid.any()) else rgb.sum() * 0
        loss = self.class_weight(kf.frame_class) * (c.lambda_rgb * colour + c.lambda_depth * ldepth)
        if len(gmap) and c.lambda_scale > 0:
            s = gmap.log_scales
            ratio = torch.exp(s.max(-1).values - s.min(-1).values)
            loss = loss + c.lambda_scale * (ratio - c.max_anisotropy).clamp_min(0).mean()
        if masks and c.bpn_lambda_sparse > 0:  # the BPN's mask sparsity λ_sparse·mean(m) (over the sub-frames)
            loss = loss + c.bpn_lambda_sparse * torch.stack([m.mean() for m in masks]).mean()
        if subframe_delta is not None and c.lambda_subframe_prior > 0:  # towards the tracker's exposure poses
            r = torch.as_tensor(kf.model.prior_twists(), dtype=subframe_delta.dtype, device=subframe_delta.device)
            loss = loss + c.lambda_subframe_prior * ((subframe_delta + r) ** 2).sum()
        return loss, kf.model.last_means2d, float(l1.detach())

    def scale_exposures(self, kf: Keyframe, level: int = 0) -> list[torch.Tensor]:
        """The ``[2, 3]`` ``(a, b)`` of each scale of ``kf``'s colour loss (module docstring). ``level``: the
        render is already ``2^level`` times smaller than the mapping resolution (a coarse stage, :meth:`view_at`);
        with ``exposure_model="per_scale"`` its scale ``s`` then takes the ``(a, b)`` of scale ``level + s`` (the
        coarsest one beyond the last)."""
        S = int(self.cfg.loss_scales)
        if self.cfg.exposure_model == "per_scale" and S > 1:
            ex = [kf.exposure] + [kf.exposure_scales[s] for s in range(S - 1)]
            return ex if level == 0 else [ex[min(level + s, S - 1)] for s in range(S)]
        return [kf.exposure] * S

    def optimize(self, gmap: GaussianMap, window: list[Keyframe], iterations: int | None = None,
                 fixed_kf_ids: set[int] | None = None, optimize_poses: bool | None = None, scale: int = 1,
                 lr_pose: float | None = None) -> dict:
        """Run ``iterations`` steps over ``window`` (newest last). Keyframes in ``fixed_kf_ids`` (default: the
        first keyframe of the whole map, id 0) keep their pose; the others' poses are refined when
        ``optimize_poses`` (default ``mapping.optimize_poses``), with Adam step ``lr_pose`` (default
        ``mapping.lr_pose``). ``scale``: render and compare at ``1/scale`` of the mapping resolution (a coarse
        stage: :meth:`view_at`; 1: the mapping resolution). Returns statistics."""
        c = self.cfg
        iterations = c.iterations if iterations is None else int(iterations)
        if not window or len(gmap) == 0 or iterations <= 0:
            return {"iterations": 0}
        opt_poses = c.optimize_poses if optimize_poses is None else optimize_poses
        fixed = {0} if fixed_kf_ids is None else set(fixed_kf_ids)
        view = self.view_at(scale)
        K, width, height = (self.K, self.width, self.height) if view is None else (view.K, view.width, view.height)
        # only the Gaussians the window's views can see take part (a local map): the others would get no gradient
        # but cost projection, autograd and Adam time every iteration; they are put back afterwards
        frozen = None
        if c.local_map:
            poses = [T for kf in window for T in kf.model.poses(kf.T_wc)]
            vis = gmap.visible_mask(poses, K, width, height, c.near, c.far)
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
        sub_ids = [kf.kf_id for kf in window if c.subframe_poses and isinstance(kf.model, SubframeModel)
                   and kf.model.n_sub > 1]
        sub_deltas = {k: torch.zeros(2, 6, device=gmap.device, requires_grad=True) for k in sub_ids}
        bpn_kfs = [kf for kf in window if self.uses_bpn(kf)]
        for kf in bpn_kfs:
            if kf.bpn_embedding is None:
                kf.bpn_embedding = torch.zeros(c.bpn_embedding_dim, device=gmap.device)
            kf.bpn_embedding = kf.bpn_embedding.detach().to(gmap.device).requires_grad_(True)
        per_scale = c.exposure_model == "per_scale" and c.loss_scales > 1
        for kf in window:
            kf.exposure = kf.exposure.detach().to(gmap.device).requires_grad_(c.exposure)
            if per_scale:  # coarser scales a keyframe has no (a, b) for yet start at the identity
                es = kf.exposure_scales.detach().to(gmap.device)
                missing = c.loss_scales - 1 - es.shape[0]
                if missing > 0:
                    es = torch.cat([es, torch.zeros(missing, 2, 3, device=gmap.device)])
                kf.exposure_scales = es[:c.loss_scales - 1].requires_grad_(c.exposure)
        opt = self._make_optimizer(leaves, window, deltas, sub_deltas, bpn_kfs, lr_pose)
        grad_acc = torch.zeros(len(gmap), device=gmap.device)
        grad_cnt = torch.zeros(len(gmap), device=gmap.device)
        l1s = []
        for it in range(iterations):
            kf = window[-1] if (it % 2 == 0 or len(window) == 1) else self.rng.choice(window[:-1])
            opt.zero_grad(set_to_none=True)
            if self.bpn is not None:
                self.bpn.zero_grad(set_to_none=True)
            loss, m2, l1 = self.loss(gmap, kf, deltas.get(kf.kf_id), sub_deltas.get(kf.kf_id), it, view)
            loss.backward()
            opt.step()
            l1s.append(l1)
            if m2 is not None and m2.grad is not None:
                g = m2.grad.detach().norm(dim=-1)
                grad_acc += g
                grad_cnt += (g > 0).float()
            if c.densify_every and (it + 1) % c.densify_every == 0 and it + 1 < iterations:
                self._fold_poses(window, deltas)
                self._fold_subframes(window, sub_deltas)
                self._densify_and_prune(gmap, grad_acc, grad_cnt)
                leaves = gmap.params()
                grad_acc = torch.zeros(len(gmap), device=gmap.device)
                grad_cnt = torch.zeros(len(gmap), device=gmap.device)
                deltas = {k: torch.zeros(6, device=gmap.device, requires_grad=True) for k in deltas}
                sub_deltas = {k: torch.zeros(2, 6, device=gmap.device, requires_grad=True) for k in sub_deltas}
                opt = self._make_optimizer(leaves, window, deltas, sub_deltas, bpn_kfs, lr_pose)
        self._fold_poses(window, deltas)
        self._fold_subframes(window, sub_deltas)
        gmap.set_params({n: t.detach() for n, t in gmap.params().items()})
        for kf in window:
            kf.exposure = kf.exposure.detach()
            kf.exposure_scales = kf.exposure_scales.detach()
        for kf in bpn_kfs:
            kf.bpn_embedding = kf.bpn_embedding.detach()
            kf.bpn_iterations += iterations
        if self.bpn is not None:
            self.bpn.zero_grad(set_to_none=True)
        removed = gmap.keep_only(gmap.prune_mask(c.prune_opacity, c.prune_scale_m))
        if frozen is not None:
            gmap.merge(frozen)
        self.iterations_done += iterations
        return {"iterations": iterations, "l1_first": l1s[0], "l1_last": l1s[-1], "pruned": removed,
                "gaussians": len(gmap)}

    def _make_optimizer(self, leaves, window, deltas, sub_deltas=None, bpn_kfs=None, lr_pose=None):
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
            groups.append({"params": list(deltas.values()), "lr": c.lr_pose if lr_pose is None else float(lr_pose)})
        if sub_deltas:
            groups.append({"params": list(sub_deltas.values()), "lr": c.lr_subframe_pose})
        if bpn_kfs:  # the map's one network and the embeddings of the window's blur-modelled keyframes
            net = self.bpn_network(bpn_kfs[0].target_rgb.device)
            groups.append({"params": list(net.parameters()) + [kf.bpn_embedding for kf in bpn_kfs],
                           "lr": c.lr_bpn})
        return torch.optim.Adam(groups, eps=1e-15)

    @staticmethod
    def _fold_subframes(window, sub_deltas) -> None:
        """The exposure start / end increments into each keyframe's :class:`SubframeModel`
        (:meth:`SubframeModel.fold`)."""
        for kf in window:
            d = sub_deltas.get(kf.kf_id)
            if d is not None:
                kf.model.fold(d)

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

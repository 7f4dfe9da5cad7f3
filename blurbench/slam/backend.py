"""Stage 5 of the per-frame pipeline, the map back end: everything a new keyframe sets off, and the global
adjustments.

:class:`MapBackend` owns the keyframes (with their frames and :class:`~blurbench.slam.keyframes.KeyframeInput`),
the Gaussian map (:mod:`blurbench.slam.gaussians`), the mapper (:mod:`blurbench.slam.mapping`), the pose graph
(:mod:`blurbench.slam.posegraph`) and the loop detector (:mod:`blurbench.slam.loop`):

- :meth:`MapBackend.insert` — a new keyframe: seed Gaussians where the map is empty, odometry edge, re-judge early
  keyframes, window mapping, loop closure, the periodic global adjustment;
- :meth:`MapBackend.global_adjustment` — pose graph (when a loop exists), Gaussians moved with their keyframes,
  mapping over all keyframes;
- :meth:`MapBackend.pose_of` — a frame's world pose through the keyframe it was tracked against;
- :meth:`MapBackend.render` — the map at a pose;
- :meth:`MapBackend.restore_keyframe` — a checkpointed keyframe back into the graph and the loop detector.

Methods that look at the frames take ``records`` (the run's :class:`~blurbench.slam.records.FrameRecord` list).
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import torch

from ..geometry import extrapolate_pose, invert_T
from ..raster import rasterize
from .config import SlamConfig
from .frames import SlamFrame
from .gaussians import GaussianMap
from .keyframes import KeyframeInput, tensor_rgb
from .mapping import Keyframe, Mapper, SharpFrameModel, SubframeModel
from .prior import MotionPrior
from .records import FrameRecord, Stopwatch

log = logging.getLogger(__name__)


def edge_information(info: np.ndarray | None) -> np.ndarray:
    """Tracking Hessians are on image units; normalise so an edge's information has trace 6e4 (a few mm /
    mrad), keeping its shape (which directions are well constrained)."""
    if info is None or not np.all(np.isfinite(info)) or np.trace(info) <= 0:
        return np.eye(6) * 1e4
    info = 0.5 * (info + info.T)
    return info * (6e4 / np.trace(info))


class MapBackend:
    """Keyframes, map, pose graph and loops of one run."""

    def __init__(self, cfg: SlamConfig, K: np.ndarray, Kt: torch.Tensor, device, sw: Stopwatch,
                 prior: MotionPrior, router, detector):
        self.cfg = cfg
        self.K = K
        self.Kt = Kt
        self.device = device
        self.sw = sw
        self.prior = prior
        self.router = router
        self.detector = detector
        self.gmap = GaussianMap(device)
        self.mapper = Mapper(cfg.mapping, Kt, cfg.width, cfg.height)
        self.keyframes: list[Keyframe] = []
        self.kf_frames: dict[int, SlamFrame] = {}
        self.kf_inputs: dict[int, KeyframeInput] = {}
        self.loops: list[dict[str, Any]] = []
        self.last_global_map_kf = -(10 ** 9)  # keyframe id of the last map adjustment over all keyframes
        self.graph = None
        self.loop_detector = None
        self.reset_global()

    def reset_global(self) -> None:
        """An empty pose graph and loop detector."""
        from .posegraph import PoseGraph

        self.graph = PoseGraph()
        self.loop_detector = None
        if self.cfg.loop_closure:
            from .loop import LoopDetector

            self.loop_detector = LoopDetector(self.cfg.loop)

    # ---------------------------------------------------------------------------------------------- queries
    def pose_of(self, rec: FrameRecord) -> np.ndarray:
        return self.keyframes[rec.ref_kf].T_wc @ rec.T_kf_frame if self.keyframes else rec.T_kf_frame

    def render(self, T_wc: np.ndarray):
        T_cw = torch.as_tensor(invert_T(T_wc), dtype=torch.float32, device=self.device)
        with torch.no_grad():
            return rasterize(*self.gmap.render_args(), T_cw, self.Kt, self.cfg.width, self.cfg.height,
                             near=self.cfg.mapping.near, far=self.cfg.mapping.far)

    # ---------------------------------------------------------------------------------------------- keyframes
    def insert(self, kf: Keyframe, fr: SlamFrame, inp: KeyframeInput, info: np.ndarray | None,
               records: list[FrameRecord]) -> Keyframe:
        """Map the new keyframe ``kf`` (frame ``fr``; ``info``: its tracking information matrix, or None)."""
        c = self.cfg
        kf_id, T_wc = kf.kf_id, kf.T_wc.copy()  # not the keyframe's own array (refined in place later)
        with self.sw.time("mapping"):
            if len(self.gmap):
                out = self.render(T_wc)
                mask = self.gmap.seed_mask(kf.depth_m, out.alpha, out.depth_normalised, c.growth)
            else:
                mask = None
            self.gmap.add_from_rgbd(kf.target_rgb, kf.depth_m, self.Kt, torch.as_tensor(T_wc), kf_id, mask,
                                    c.growth)
        self.keyframes.append(kf)
        self.kf_frames[kf_id] = fr
        self.kf_inputs[kf_id] = inp
        node = self.graph.add_node(T_wc)
        assert node == kf_id
        if kf_id > 0:
            prev = self.keyframes[kf_id - 1]
            self.graph.add_edge(kf_id - 1, kf_id, invert_T(prev.T_wc) @ T_wc,
                                information=edge_information(info), kind="odometry")
        with self.sw.time("mapping"):
            self.reclassify_keyframes(records)
            self.mapper.optimize(self.gmap, self.keyframes[-c.mapping.window:],
                                 iterations=self._keyframe_iterations(kf))
        self._sync_graph()
        with self.sw.time("loop"):
            if self.loop_detector is not None:
                self._loop_closure(kf, fr, records)
        if c.global_every and kf_id > 0 and kf_id % c.global_every == 0:
            self.global_adjustment(c.global_iterations, "periodic", records)
        return kf

    def restore_keyframe(self, kf: Keyframe, fr: SlamFrame, inp: KeyframeInput) -> None:
        """A checkpointed keyframe (its map, edges and mapping state restored separately)."""
        self.keyframes.append(kf)
        self.kf_frames[kf.kf_id] = fr
        self.kf_inputs[kf.kf_id] = inp
        self.graph.add_node(kf.T_wc)
        if self.loop_detector is not None:
            self.loop_detector.add_keyframe(kf.kf_id, kf.timestamp_s, fr.rgb, fr.depth_m, self.K, kf.T_wc)

    def _keyframe_iterations(self, kf: Keyframe) -> int:
        """Mapping iterations for a new keyframe: ``mapping.iterations``, or with ``mapping.iterations_per_frame``
        that many per frame since the previous keyframe, between ``mapping.iterations_min`` and
        ``mapping.iterations`` (a mapper with a fixed budget per unit of time, as a real-time one: dense keyframes
        each get less)."""
        m = self.cfg.mapping
        if not m.iterations_per_frame or len(self.keyframes) < 2:
            return m.iterations
        gap = max(1, kf.frame_index - self.keyframes[-2].frame_index)
        return int(min(m.iterations, max(m.iterations_min, m.iterations_per_frame * gap)))

    def _sync_graph(self):
        for kf in self.keyframes:
            self.graph.set_pose(kf.kf_id, kf.T_wc)

    # ---------------------------------------------------------------------------------------------- loops
    def _loop_closure(self, kf: Keyframe, fr: SlamFrame, records: list[FrameRecord]) -> None:
        ld = self.loop_detector
        ld.add_keyframe(kf.kf_id, kf.timestamp_s, fr.rgb, fr.depth_m, self.K, kf.T_wc)
        for cand in ld.candidates(kf.kf_id)[:3]:
            res = ld.verify(kf.kf_id, cand)
            if res is None:
                continue
            j = res.candidate_id
            # T_cand_query: the query camera in the candidate frame = T_wc_j⁻¹ T_wc_i
            self.graph.add_edge(j, kf.kf_id, res.T_cand_query, information=res.information, kind="loop")
            self.loops.append({"query_kf": kf.kf_id, "candidate_kf": j, "inliers": int(res.num_inliers),
                               "method": res.method})
            log.info("loop closed: keyframe %d -> %d (%d inliers)", kf.kf_id, j, res.num_inliers)
            # the pose graph runs at every loop; the map adjustment over all keyframes (the expensive part) at most
            # once per global_min_gap keyframes: a revisit closes a loop at nearly every keyframe
            recent = kf.kf_id - self.last_global_map_kf < self.cfg.global_min_gap
            self.global_adjustment(0 if recent else self.cfg.global_iterations, "loop", records)
            break

    def global_adjustment(self, iterations: int, why: str, records: list[FrameRecord]) -> None:
        """Pose graph over all keyframes, Gaussians moved with each keyframe's correction, then mapping
        iterations over all keyframes (random order, poses refined)."""
        from .posegraph import relative_corrections

        with self.sw.time("global"):
            self.reclassify_keyframes(records)
            before = np.stack([kf.T_wc for kf in self.keyframes])
            if len(self.graph.edges) and any(e.kind == "loop" for e in self.graph.edges):
                res = self.graph.optimize(fixed=(0,))
                after = res.T_wc
                corr = relative_corrections(before, after)
                self.gmap.apply_pose_corrections({k: corr[k] for k in range(len(self.keyframes))})
                for k, kf in enumerate(self.keyframes):
                    kf.T_wc = after[k].copy()
            if iterations > 0:
                self.mapper.optimize(self.gmap, list(self.keyframes), iterations=iterations)
                self.last_global_map_kf = len(self.keyframes) - 1
            self._sync_graph()
            log.debug("global adjustment (%s) over %d keyframes", why, len(self.keyframes))

    def reclassify_keyframes(self, records: list[FrameRecord]) -> int:
        """Keyframes routed as sharp before the threshold had a history (the relative policy's warm-up) are
        re-judged with the current threshold; those now below it are mapped from then on through their blur model
        (virtual sub-frames against the observation, weight ``w_deblur``) with the exposure taken from the central
        difference of the neighbouring frames' poses. Returns how many changed."""
        if self.cfg.blur_handling != "detector" or self.detector is None:
            return 0
        thr = self.router.policy.threshold(self.detector)
        changed = 0
        kf_rec = {r.ref_kf: r.index for r in records if r.keyframe}
        for kf in self.keyframes:
            k = kf_rec.get(kf.kf_id)
            if k is None or kf.frame_class != "sharp" or not isinstance(kf.model, SharpFrameModel):
                continue
            sharp = records[k].sharpness
            if sharp is None or sharp >= thr:
                continue
            prev = self.pose_of(records[k - 1]) if k > 0 else None
            nxt = self.pose_of(records[k + 1]) if k + 1 < len(records) else None
            if prev is None and nxt is None:
                continue
            dt_next = self.prior.interval(k, k + 1) if nxt is not None else None
            dt_prev = self.prior.interval(k - 1, k) if prev is not None else dt_next
            if prev is None:  # the first frame: the motion towards the next one, mirrored
                prev = extrapolate_pose(kf.T_wc, nxt, -1.0)
            ex = self.prior.exposure(kf.T_wc, prev, dt_prev, T_next=nxt, dt_next_s=dt_next)
            kf.model = SubframeModel(invert_T(ex.T_c_start_c_mid), invert_T(ex.T_c_end_c_mid), self.cfg.n_sub)
            kf.frame_class = "deblurred"
            kf.target_rgb = tensor_rgb(self.kf_frames[kf.kf_id].rgb, self.device)
            changed += 1
        if changed:
            log.info("%d keyframe(s) re-judged blurry: mapped through their blur model from now on", changed)
        return changed

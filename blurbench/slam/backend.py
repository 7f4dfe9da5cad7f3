"""Stage 5 of the per-frame pipeline, the map back end: everything a new keyframe sets off, and the global
adjustments.

:class:`MapBackend` owns the keyframes (with their frames and :class:`~blurbench.slam.keyframes.KeyframeInput`),
the Gaussian map (:mod:`blurbench.slam.gaussians`), the mapper (:mod:`blurbench.slam.mapping`), the pose graph
(:mod:`blurbench.slam.posegraph`) and the loop detector (:mod:`blurbench.slam.loop`):

- :meth:`MapBackend.insert` — a new keyframe: seed Gaussians where the map is empty, odometry edge, re-judge early
  keyframes, window mapping, loop closure, the periodic global adjustment;
- :meth:`MapBackend.global_adjustment` — pose graph (when a loop exists), Gaussians moved with their keyframes,
  mapping over all keyframes;
- :meth:`MapBackend.final_refinement` — the end of a run: the global adjustment's pose graph, then mapping over all
  keyframes coarse to fine (``final_scales`` stages, :func:`final_stage_plan`), with ``final_refine_failed_poses``
  the failed keyframes' poses re-estimated through the map, the others' fixed;
- :meth:`MapBackend.pose_of` — a frame's world pose through the keyframe it was tracked against;
- :meth:`MapBackend.render` — the map at a pose;
- :meth:`MapBackend.restore_keyframe` — a checkpointed keyframe back into the graph and the loop detector.

Methods that look at the frames take ``records`` (the run's :class:`~blurbench.slam.records.FrameRecord` list).

**Sequential and parallel mode** (``SlamConfig.mode``). Sequentially, the front end calls :meth:`MapBackend.insert`
itself and a frame waits for the mapping its keyframe sets off. In parallel mode a :class:`BackendWorker` runs the
back end in its own thread, fed by a bounded queue of :class:`KeyframeJob`; the front end goes on at frame rate.

The synchronisation rule (parallel mode):

- the worker thread is the only one that touches the :class:`MapBackend` (keyframe poses, map, mapper, pose graph,
  loop detector) while the worker runs; the main thread touches it again only after :meth:`BackendWorker.drain`
  (checkpoints, the final refinement, the outputs);
- the front end reads the back end only through a :class:`MapSnapshot`: after every keyframe job (insertion, window
  mapping, loop closure, global adjustment — one job, never half of one) the worker publishes copies of every
  keyframe pose, the map size and (``refine_with_map`` only) a clone of the map's tensors, under a lock, keyed by
  the number of keyframes mapped; once per frame (:meth:`BackendWorker.begin_frame`) the front end takes the
  snapshot of a **fixed lag** — the back end having mapped every keyframe made but the newest ``lag``
  (``SlamConfig.parallel_lag``; at least the keyframes it started or last drained with), waiting for that job when
  the worker is further behind — and uses it for the whole frame, so it never sees a half-updated map or pose
  graph, nor two states within a frame, and what it sees is a function of the keyframes made, never of how fast
  the worker ran: a parallel run gives the same result every time (``lag`` 0: the sequential result);
- keyframes the front end made but the worker has not yet published keep the pose the front end made them at
  while the previous keyframe has not moved since (compared exactly); once it has, they are chained onto it with
  the relative pose the front end measured (``T_prev_kf_kf``: the keyframe tracked against the previous one). The
  worker inserts a keyframe by the same rule, so loop corrections and pose refinement carry the not-yet-mapped
  keyframes along (as they carry non-keyframes, which are stored relative to their keyframe), and where nothing
  moves the front end sees the very poses the sequential loop sees (the two modes then write the same trajectory);
- what the back end reads of the front end travels in the job and is not shared: the records up to the keyframe
  (a copy of the list), the router's threshold at the keyframe (the threshold policy's history is the front
  end's), the keyframe's frame (read-only once built).

Errors in the worker reach the main thread: the next :meth:`BackendWorker.check` (every frame, every submit, while
draining) raises the worker's exception. The native kernels (raster, splat, tracking, SSIM) release the GIL while
they compute, as torch's own kernels do, so the two threads overlap wherever either is in compiled code
(tests/test_raster_native.py checks the raster kernel).
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ..geometry import extrapolate_pose, invert_T
from ..raster import rasterize
from .config import SlamConfig
from .frames import SlamFrame
from .gaussians import GaussianMap
from .keyframes import KeyframeInput, blur_frame_model, tensor_rgb
from .mapping import Keyframe, Mapper, SharpFrameModel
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
        self.threshold: float | None = None
        """Parallel mode: the router's threshold at the keyframe being inserted (None: ask the router)."""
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

    def _pose_graph(self) -> None:
        """When a loop exists: the pose graph over all keyframes, Gaussians moved with each keyframe's correction."""
        from .posegraph import relative_corrections

        before = np.stack([kf.T_wc for kf in self.keyframes])
        if len(self.graph.edges) and any(e.kind == "loop" for e in self.graph.edges):
            res = self.graph.optimize(fixed=(0,))
            after = res.T_wc
            corr = relative_corrections(before, after)
            self.gmap.apply_pose_corrections({k: corr[k] for k in range(len(self.keyframes))})
            for k, kf in enumerate(self.keyframes):
                kf.T_wc = after[k].copy()

    def global_adjustment(self, iterations: int, why: str, records: list[FrameRecord]) -> None:
        """Pose graph over all keyframes, Gaussians moved with each keyframe's correction, then mapping
        iterations over all keyframes (random order, poses refined)."""
        with self.sw.time("global"):
            self.reclassify_keyframes(records)
            self._pose_graph()
            if iterations > 0:
                self.mapper.optimize(self.gmap, list(self.keyframes), iterations=iterations)
                self.last_global_map_kf = len(self.keyframes) - 1
            self._sync_graph()
            log.debug("global adjustment (%s) over %d keyframes", why, len(self.keyframes))

    # ---------------------------------------------------------------------------------------------- the end
    def final_stages(self) -> list[tuple[int, int]]:
        """The final refinement's mapping stages ``[(factor, iterations), ...]``, coarse to fine
        (:func:`final_stage_plan` of ``final_iterations``, ``final_scales``, ``final_scale_fractions``)."""
        c = self.cfg
        return final_stage_plan(c.final_iterations, c.final_scales, c.final_scale_fractions)

    def final_refinement(self, records: list[FrameRecord], stages_done: int = 0, after_stage=None) -> None:
        """The final refinement pass: the global adjustment's pose graph (when a loop exists) and re-judging, then
        mapping over all keyframes in the stages of :meth:`final_stages`, coarse to fine (each at ``1/factor`` of
        the mapping resolution: :meth:`Mapper.optimize` ``scale``). With ``final_refine_failed_poses`` the poses of
        keyframes classed ``failed`` are optimised too (Adam step ``final_lr_pose``), every other keyframe's fixed;
        their exposure ``(a, b)`` is optimised as every keyframe's is, and with ``mapping.subframe_poses`` the
        exposure start / end poses of keyframes with virtual sub-frames.

        With ``final_scales = 1`` and ``final_refine_failed_poses`` off this is exactly
        ``global_adjustment(final_iterations, "final", records)``. ``stages_done``: stages a resumed run finished
        before its checkpoint (their pose graph and re-judging too: skipped); ``after_stage(n)``: called after the
        ``n``-th stage while stages remain (the run's checkpoint). The time goes to ``stage_s`` ``global`` (as
        before) and also ``final``."""
        c = self.cfg
        stages = self.final_stages()
        refine = bool(c.final_refine_failed_poses)
        t0 = self.sw.totals.get("global", 0.0)
        try:
            if stages_done == 0 and len(stages) == 1 and not refine:
                self.global_adjustment(stages[0][1], "final", records)  # the pass as it was before the options
                return
            with self.sw.time("global"):
                if stages_done == 0:
                    self.reclassify_keyframes(records)
                    self._pose_graph()
                # the poses: as every global adjustment's (mapping.optimize_poses), or only the failed keyframes'
                failed = {kf.kf_id for kf in self.keyframes if kf.frame_class == "failed"}
                poses = (dict(optimize_poses=True, fixed_kf_ids={kf.kf_id for kf in self.keyframes} - failed,
                              lr_pose=c.final_lr_pose) if refine else {})
                for n, (factor, iterations) in enumerate(stages):
                    if n < stages_done:
                        continue
                    self.mapper.optimize(self.gmap, list(self.keyframes), iterations=iterations, scale=factor,
                                         **poses)
                    self.last_global_map_kf = len(self.keyframes) - 1
                    self._sync_graph()
                    log.debug("final refinement stage %d/%d at 1/%d, %d iterations, %d failed keyframe pose(s) "
                              "refined", n + 1, len(stages), factor, iterations, len(failed) if refine else 0)
                    if after_stage is not None and n + 1 < len(stages):
                        after_stage(n + 1)
        finally:
            self.sw.add("final", self.sw.totals.get("global", 0.0) - t0)

    def reclassify_keyframes(self, records: list[FrameRecord]) -> int:
        """Keyframes routed as sharp before the threshold had a history (the relative policy's warm-up) are
        re-judged with the current threshold; those now below it are mapped from then on through their blur model
        (virtual sub-frames against the observation, weight ``w_deblur``) with the exposure taken from the central
        difference of the neighbouring frames' poses (:func:`~blurbench.slam.keyframes.blur_frame_model`: one render
        at the keyframe pose with ``mapping.subframe_render`` off). Returns how many changed; none with
        ``mapping.rejudge_keyframes`` off."""
        if self.cfg.blur_handling != "detector" or self.detector is None or not self.cfg.mapping.rejudge_keyframes:
            return 0
        thr = self.threshold if self.threshold is not None else self.router.policy.threshold(self.detector)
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
            kf.model = blur_frame_model(invert_T(ex.T_c_start_c_mid), invert_T(ex.T_c_end_c_mid), self.cfg)
            kf.frame_class = "deblurred"
            kf.target_rgb = tensor_rgb(self.kf_frames[kf.kf_id].rgb, self.device)
            changed += 1
        if changed:
            log.info("%d keyframe(s) re-judged blurry: mapped through their blur model from now on", changed)
        return changed


def final_stage_plan(iterations: int, scales: int = 1, fractions: tuple[float, ...] | None = None
                     ) -> list[tuple[int, int]]:
    """The final refinement's coarse-to-fine stages: ``[(factor, iterations), ...]``, coarsest first, stage ``s``
    (``0 .. scales − 1``) at ``1/factor = 1/2^(scales − 1 − s)`` of the mapping resolution.

    The rule: stage ``s`` runs ``floor(iterations · f_s)`` iterations, ``f`` = ``fractions`` normalised to sum 1
    (None: ``1/scales`` each), and the finest stage also the remainder, so the stages add up to ``iterations``.
    Stages left with no iteration are dropped; ``scales = 1`` is ``[(1, iterations)]``."""
    S = int(scales)
    if S < 1:
        raise ValueError(f"final_stage_plan: scales must be >= 1, got {scales}")
    if fractions is None:
        fractions = (1.0,) * S
    if len(fractions) != S or any(not f > 0 for f in fractions):
        raise ValueError(f"final_stage_plan: fractions must be {S} positive numbers, got {fractions}")
    total = float(sum(fractions))
    n = [int(np.floor(int(iterations) * f / total)) for f in fractions[:-1]]
    n.append(int(iterations) - sum(n))
    return [(2 ** (S - 1 - s), k) for s, k in enumerate(n) if k > 0]


# -------------------------------------------------------------------------------------------------- parallel mode
MAX_QUEUE = 4
"""Keyframe jobs the front end may run ahead of the back end before it waits (bounds the map's lag)."""


@dataclass(frozen=True)
class MapSnapshot:
    """What the front end sees of the back end: the state after a whole keyframe job."""

    version: int
    poses: tuple[np.ndarray, ...]
    """Every inserted keyframe's ``T_wc`` (copies)."""
    n_gaussians: int
    render_args: tuple[torch.Tensor, ...] | None
    """A clone of the map's tensors (``refine_with_map`` only)."""
    loops: tuple[dict[str, Any], ...] = ()
    """The loops closed so far (for a viewer)."""
    map_preview: tuple[np.ndarray, np.ndarray, int] | None = None
    """A viewer's subsample of the map (:func:`blurbench.slam.viewer.map_preview`; only with ``preview_points``)."""


@dataclass
class KeyframeJob:
    """One keyframe for the worker, with everything it reads of the front end."""

    kf: Keyframe
    fr: SlamFrame
    inp: KeyframeInput
    info: np.ndarray | None
    T_prev_kf_kf: np.ndarray
    """The keyframe's pose relative to the previous keyframe as the front end tracked it (kf 0: its world pose)."""
    T_wc_prev_kf: np.ndarray | None
    """The front end's pose of the previous keyframe when it tracked this one (None for kf 0)."""
    records: list[FrameRecord]
    threshold: float | None


class BackendWorker:
    """The :class:`MapBackend` in its own thread (parallel mode); see the module docstring for the rule."""

    def __init__(self, backend: MapBackend, threads: int | None = None, max_queue: int = MAX_QUEUE, lag: int = 1):
        if lag < 0:
            raise ValueError(f"lag must be 0 or more keyframes, got {lag}")
        self.backend = backend
        self.threads = threads
        self.max_queue = max_queue
        self.lag = lag
        """The front end's view: the back end with every keyframe made but the newest ``lag`` mapped."""
        self._cv = threading.Condition()
        self._thread: threading.Thread | None = None
        self._queue: queue.Queue | None = None
        self._abandon = threading.Event()
        self._error: BaseException | None = None
        self._submitted = 0
        self._done = 0
        self.preview_points = 0
        """A viewer's cap on the map subsample each snapshot carries (0: none)."""
        self.reset_from_backend()

    # ------------------------------------------------------------------------------------------ both threads
    def reset_from_backend(self) -> None:
        """The front end's view from the back end as it is (a new or a resumed run; the worker not running)."""
        b = self.backend
        self._issued: list[Keyframe] = list(b.keyframes)
        self.kf_frames: dict[int, SlamFrame] = dict(b.kf_frames)
        self._rel = [kf.T_wc.copy() if i == 0 else invert_T(b.keyframes[i - 1].T_wc) @ kf.T_wc
                     for i, kf in enumerate(b.keyframes)]
        self._made: list[tuple[np.ndarray, np.ndarray | None]] = [(kf.T_wc.copy(), None) for kf in b.keyframes]
        """Per keyframe: its pose as the front end made it and the front end's pose of the previous keyframe then."""
        self._version = 0
        self._base = len(b.keyframes)
        """The fewest keyframes a view has mapped: those the back end held at the start (a resumed run) or at the
        last :meth:`drain` (the view after a checkpoint is the drained one, as in the run resumed from it)."""
        self._snapshots: dict[int, MapSnapshot] = {self._base: self._make_snapshot()}
        """Published snapshots by the number of keyframes mapped (those a view may still need)."""
        self._view_key: tuple[int, int] | None = None
        self.begin_frame()

    def _make_snapshot(self) -> MapSnapshot:
        b = self.backend
        args = None
        if self.backend.cfg.refine_with_map and len(b.gmap):
            args = tuple(t.detach().clone() for t in b.gmap.render_args())
        preview = None
        if self.preview_points:
            from .viewer import map_preview

            preview = map_preview(b.gmap.means, b.gmap.colors, self.preview_points)
        self._version += 1
        return MapSnapshot(self._version, tuple(kf.T_wc.copy() for kf in b.keyframes), len(b.gmap), args,
                           tuple(b.loops), preview)

    # ------------------------------------------------------------------------------------------ the front end
    def start(self) -> None:
        self._queue = queue.Queue(maxsize=self.max_queue)
        self._thread = threading.Thread(target=self._run, name="blurbench-map-backend", daemon=True)
        self._thread.start()

    def check(self) -> None:
        """Raise the worker's exception, if it had one."""
        if self._error is not None:
            err = self._error
            if not getattr(err, "_blurbench_noted", False):
                err.add_note("(raised in the map back end worker thread, SlamConfig.mode=parallel)")
                err._blurbench_noted = True  # type: ignore[attr-defined]
            raise err
        if self._thread is not None and not self._thread.is_alive() and self._done < self._submitted:
            raise RuntimeError("the map back end worker stopped with keyframes still queued")

    def _view_size(self) -> int:
        """Keyframes mapped in this frame's view (the fixed-lag rule, module docstring)."""
        return max(self._base, len(self._issued) - self.lag)

    def begin_frame(self) -> None:
        """Take this frame's snapshot: the back end having mapped every keyframe made but the newest ``lag`` (waits
        for the worker when it is further behind); poses of every keyframe made so far, the map."""
        need = self._view_size()
        while True:
            self.check()
            with self._cv:
                snap = self._snapshots.get(need)
                if snap is not None:
                    for n in [n for n in self._snapshots if n < need]:  # views only move forward
                        del self._snapshots[n]
                    break
                if self._abandon.is_set() and self._done >= self._submitted:
                    raise RuntimeError("the map back end worker was stopped before it mapped the keyframes this "
                                       "frame's view needs")
                self._cv.wait(timeout=0.05)
        self._snap = snap
        key = (snap.version, len(self._issued))
        if key == self._view_key:
            return
        poses = list(snap.poses)
        for j in range(len(poses), len(self._issued)):  # made, not yet mapped: the worker's rule (_insert)
            T_made, T_prev_then = self._made[j]
            moved = j > 0 and not np.array_equal(poses[j - 1], T_prev_then)
            poses.append(poses[j - 1] @ self._rel[j] if moved else T_made)
        self._poses = poses
        self._views: dict[int, Keyframe] = {}
        self._view_key = key

    def keyframe(self, kf_id: int) -> Keyframe:
        """Keyframe ``kf_id`` at the front end's pose of it (a shallow copy: the worker refines the original)."""
        v = self._views.get(kf_id)
        if v is None:
            v = self._views[kf_id] = dataclasses.replace(self._issued[kf_id], T_wc=self._poses[kf_id])
        return v

    @property
    def num_keyframes(self) -> int:
        """Keyframes the front end has made (mapped or queued)."""
        return len(self._issued)

    @property
    def pending(self) -> int:
        return self._submitted - self._done

    def pose_of(self, rec: FrameRecord) -> np.ndarray:
        return self._poses[rec.ref_kf] @ rec.T_kf_frame if self._poses else rec.T_kf_frame

    def map_size(self) -> int:
        return self._snap.n_gaussians

    @property
    def mapped_keyframes(self) -> int:
        """Keyframes the back end had inserted as of this frame's snapshot."""
        return len(self._snap.poses)

    @property
    def loops(self) -> tuple[dict[str, Any], ...]:
        """The loops closed as of this frame's snapshot."""
        return self._snap.loops

    @property
    def map_preview(self) -> tuple[np.ndarray, np.ndarray, int] | None:
        """This frame's snapshot's map subsample (``preview_points``), or None."""
        return self._snap.map_preview

    def render(self, T_wc: np.ndarray):
        """The snapshot's map at ``T_wc``."""
        from ..raster import rasterize

        c = self.backend.cfg
        T_cw = torch.as_tensor(invert_T(T_wc), dtype=torch.float32, device=self.backend.device)
        with torch.no_grad():
            return rasterize(*self._snap.render_args, T_cw, self.backend.Kt, c.width, c.height,
                             near=c.mapping.near, far=c.mapping.far)

    def submit(self, kf: Keyframe, fr: SlamFrame, inp: KeyframeInput, info: np.ndarray | None,
               T_prev_kf_kf: np.ndarray, records: list[FrameRecord], threshold: float | None) -> Keyframe:
        """Queue keyframe ``kf`` (id: :attr:`num_keyframes`); waits while the queue is full."""
        self.check()
        assert kf.kf_id == len(self._issued)
        made = kf.T_wc.copy()  # before the worker can have it
        prev = self._poses[kf.kf_id - 1].copy() if kf.kf_id > 0 else None
        job = KeyframeJob(kf, fr, inp, info, np.asarray(T_prev_kf_kf, dtype=np.float64).copy(), prev,
                          list(records), threshold)
        while True:
            try:
                self._queue.put(job, timeout=0.05)
                break
            except queue.Full:
                self.check()
        with self._cv:
            self._submitted += 1
        self._issued.append(kf)
        self.kf_frames[kf.kf_id] = fr
        self._rel.append(job.T_prev_kf_kf)
        self._made.append((made, prev))
        return kf

    def drain(self) -> None:
        """Wait until every queued keyframe is mapped (raises the worker's exception)."""
        while True:
            self.check()
            with self._cv:
                if self._done >= self._submitted:
                    break
                self._cv.wait(timeout=0.05)
        self.check()
        self._base = len(self._issued)  # the drained back end is the view from here on (as in a resumed run)
        self.begin_frame()

    def close(self, abandon: bool = False, timeout: float | None = None) -> None:
        """Stop the worker: after the queued keyframes, or (``abandon``) after the one it is mapping."""
        if self._thread is None:
            return
        if abandon:
            self._abandon.set()
            while True:  # empty the queue so the sentinel fits
                try:
                    self._queue.get_nowait()
                    with self._cv:
                        self._done += 1
                except queue.Empty:
                    break
        while self._thread.is_alive():
            try:
                self._queue.put(None, timeout=0.05)
                break
            except queue.Full:
                pass
        self._thread.join(timeout)
        if not self._thread.is_alive():
            self._thread = None

    # ------------------------------------------------------------------------------------------ the worker
    def _run(self) -> None:
        if self.threads:
            torch.set_num_threads(int(self.threads))  # OpenMP: this thread's count only
        while True:
            job = self._queue.get()
            if job is None:
                return
            try:
                if self._error is None and not self._abandon.is_set():
                    self._insert(job)
            except BaseException as e:  # noqa: BLE001 -- handed to the main thread by check()
                self._error = e
            finally:
                with self._cv:
                    self._done += 1
                    self._cv.notify_all()

    def _insert(self, job: KeyframeJob) -> None:
        b = self.backend
        kf = job.kf
        if kf.kf_id > 0 and not np.array_equal(b.keyframes[kf.kf_id - 1].T_wc, job.T_wc_prev_kf):
            # the previous keyframe moved since the front end tracked this one: carry it along
            kf.T_wc = b.keyframes[kf.kf_id - 1].T_wc @ job.T_prev_kf_kf
        b.threshold = job.threshold
        try:
            b.insert(kf, job.fr, job.inp, job.info, job.records)
        finally:
            b.threshold = None
        snap = self._make_snapshot()
        with self._cv:
            self._snapshots[len(b.keyframes)] = snap
            self._cv.notify_all()

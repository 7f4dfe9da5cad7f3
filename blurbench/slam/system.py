"""The SLAM loop (``blurbench slam``): :class:`SlamSystem` runs the per-frame pipeline, stage by stage.

Per frame ``t`` (processing resolution, :class:`~blurbench.slam.frames.FrameLoader`):

1. **Motion prior** (:mod:`blurbench.slam.prior` on :mod:`blurbench.motion`): the pose predicted by constant velocity
   from the last two estimates and their timestamps (BRIEF §3); the velocity (per second, from the real time
   between the processed frames: any ``stride``, dropped frames, uneven timestamps) times the exposure time
   (``exposure_fraction`` × the camera's frame period) gives the exposure start/end poses, hence the per-pixel
   motion-blur field through the frame's depth.
2. **Route** (:class:`blurbench.slam.frontend.Router`): the detector scores the frame; blurry frames are deblurred
   (:mod:`blurbench.slam.deblur`, the motion field as kernel) and classed ``deblurred`` or ``failed`` by the
   Laplacian-ratio test (``restore_frames=keyframes``: only those that become keyframes or whose pose depends on it;
   the others stay ``blurry``); ``--blur-handling off|all`` are the ablations.
3. **Track** (:mod:`blurbench.slam.tracker`) sharp and deblurred frames against the last keyframe (constant-velocity
   initialisation, via the previous frame), blurry ones blur-aware, then optionally against a render of the map.
   Tracking failure (residual, inlier ratio; the photometric residual bound is looser,
   ``tracking.max_scale_photometric_blurry``, when either frame of the alignment was routed blurry: blur raises the
   residual of a correct alignment) retries from the keyframe pose, then falls back to the prediction rather than
   drifting. Failed frames are not tracked: their pose is the prediction (or, ``failed_pose=tracked``,
   tracked on the observation).
4. **Keyframe policy** (:mod:`blurbench.slam.keyframes`): motion, overlap and a maximum gap; a due keyframe waits for
   a sharp frame; held-out frames never are keyframes. :func:`~blurbench.slam.keyframes.build_keyframe` makes it.
5. **Map back end** (:mod:`blurbench.slam.backend`): a new keyframe seeds Gaussians where the map is empty, joins
   the pose graph with an odometry edge, the sliding mapping window and the loop detector; verified loops run the
   pose graph, move every keyframe's Gaussians with its correction and adjust the map over all keyframes (also
   every ``global_every`` keyframes); a final refinement pass ends the run (coarse to fine with ``final_scales``;
   with ``final_refine_failed_poses`` the failed keyframes' poses re-estimated through the map).

``mode=parallel`` runs stage 5 in its own worker thread (:class:`~blurbench.slam.backend.BackendWorker`, fed by a
queue of keyframes; the rule of what the front end reads of it is in :mod:`blurbench.slam.backend`); checkpoints,
the final refinement and the outputs wait for its queue to drain.

Outputs (:mod:`blurbench.slam.outputs`) and checkpoints (:mod:`blurbench.slam.checkpoint`, ``--resume``) have their
own modules; :mod:`blurbench.slam.records` holds :class:`FrameRecord`.

Poses of non-keyframes are stored relative to the keyframe they were tracked against, so every keyframe
correction carries them along: ``T_wc(frame) = T_wc(keyframe) · T_kf_frame``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config import write_config
from ..errors import ConfigError
from ..geometry import invert_T
from .backend import BackendWorker, MapBackend
from .checkpoint import CHECKPOINT, CHECKPOINT_SCHEMA, load_checkpoint, save_checkpoint  # noqa: F401
from .config import SlamConfig
from .frames import FrameLoader
from .keyframes import KeyframePolicy, build_keyframe, is_heldout, keyframe_input
from .outputs import RunOutputs, trajectory
from .prior import MotionPrior
from .records import FrameRecord, Stopwatch
from .tracker import Tracker, photometric_rms
from .viewer import SlamViewer, ViewerHook

log = logging.getLogger(__name__)

__all__ = ["FrameRecord", "SlamResult", "SlamSystem", "build_router", "run_slam"]


@dataclass
class SlamResult:
    out_dir: Path
    frames: int
    keyframes: int
    gaussians: int
    loops: int
    fps: float
    metrics: dict[str, Any] | None
    interrupted: bool = False

    def summary(self) -> str:
        s = (f"{self.frames} frames, {self.keyframes} keyframes, {self.gaussians} Gaussians, {self.loops} loop(s), "
             f"{self.fps:.2f} frames/s -> {self.out_dir}")
        if self.metrics:
            m = self.metrics
            kf = (m.get("keyframes") or {}).get("ate_rmse_m")
            parts = []
            if m.get("ate_rmse_m") is not None:
                parts.append(f"ATE RMSE {_cm(m['ate_rmse_m'])} (all frames)")
            if kf is not None:
                parts.append(f"{_cm(kf)} (keyframes)")
            if m.get("psnr_db") is not None:
                parts.append(f"keyframe PSNR {m['psnr_db']:.2f} dB, SSIM {m['ssim']:.4f}"
                             + (f", LPIPS {m['lpips']:.4f}" if m.get("lpips") is not None else ""))
            h = m.get("heldout")
            if h and h.get("psnr_db") is not None:
                parts.append(f"held-out views ({h['count']}) PSNR {h['psnr_db']:.2f} dB ({h['psnr_raw_db']:.2f} dB "
                             "without exposure fit)")
            if parts:
                s += "\n" + ", ".join(parts)
        if self.interrupted:
            s += "\ninterrupted: a checkpoint was written; continue with --resume"
        return s


def _cm(metres: float) -> str:
    """A length for people: centimetres with three significant digits (0.00291 cm, 1.23 cm, 12.3 cm)."""
    return f"{100 * metres:.3g} cm"


def build_router(cfg: SlamConfig):
    """The front end's :class:`~blurbench.slam.frontend.Router` for ``cfg`` and the config it runs
    (``(router, frontend_cfg)``)."""
    import dataclasses

    from .frontend import Router

    # the front end runs cfg.frontend as it is, on the SLAM device unless frontend.device names another
    frontend_cfg = (cfg.frontend if cfg.frontend.device
                    else dataclasses.replace(cfg.frontend, device=cfg.device))
    router = Router(config=frontend_cfg)  # loads frontend.detector (blur_handling=detector only)
    return router, frontend_cfg


class SlamSystem:
    """``SlamSystem(seq, cfg, out_dir).run(resume=...)``; see the module docstring."""

    def __init__(self, seq, cfg: SlamConfig, out_dir: str | Path, progress: bool = True,
                 viewer: SlamViewer | None = None):
        self.seq = seq
        self.cfg = cfg
        self.out = Path(out_dir)
        self.progress = progress
        if cfg.threads:
            torch.set_num_threads(int(cfg.threads))
        self.device = torch.device(cfg.device)
        idx = list(range(cfg.start, len(seq), cfg.stride))
        if cfg.max_frames is not None:
            idx = idx[: cfg.max_frames]
        if len(idx) < 2:
            raise ConfigError(f"{seq.name}: only {len(idx)} frame(s) selected (start {cfg.start}, stride "
                              f"{cfg.stride}, max_frames {cfg.max_frames}); SLAM needs at least 2")
        self.indices = idx
        # exposure / the camera's frame period for blur kernels and virtual sub-frames: the configured value, else
        # 0.5 (the camera's exposure time is metadata SLAM may know; the ground-truth exposure poses are never used)
        self.prior = MotionPrior(seq, idx, 0.5 if cfg.exposure_fraction is None else float(cfg.exposure_fraction))
        depth_prior = None
        if cfg.depth_prior:
            from .depth_prior import OnnxDepthPrior

            depth_prior = OnnxDepthPrior(cfg.depth_prior)
        self.loader = FrameLoader(cfg.width, cfg.height, seq.intrinsics, depth_prior, seq.name)
        if not seq.has_depth and depth_prior is None:
            from ..errors import DataMissingError

            raise DataMissingError(f"sequence {seq.name} has no depth: blurbench slam is an RGB-D system",
                                   hint="use an RGB-D sequence, or give a metric monocular depth network with "
                                        "--depth-prior model.onnx (see blurbench.slam.depth_prior)")
        self.K = self.loader.K
        self.Kt = torch.as_tensor(self.K, dtype=torch.float32, device=self.device)
        self.router, self.frontend_cfg = build_router(cfg)
        self.deblurrer = self.router.deblurrer
        self.detector = self.router.detector
        self.sw = Stopwatch()
        self.backend = MapBackend(cfg, self.K, self.Kt, self.device, self.sw, self.prior, self.router,
                                  self.detector)
        self.worker: BackendWorker | None = None
        if cfg.mode == "parallel":
            self.worker = BackendWorker(self.backend, cfg.parallel_threads or cfg.threads, lag=cfg.parallel_lag)
            self.tracker = Tracker(cfg, self.K, self.device, self.worker.render, self.worker.map_size)
        else:
            self.tracker = Tracker(cfg, self.K, self.device, self.backend.render, lambda: len(self.backend.gmap))
        self.policy = KeyframePolicy(cfg, self.K)
        self.outputs = RunOutputs(self.out, cfg, seq, idx, self.loader, self.device)
        self.records: list[FrameRecord] = []
        self.next = 0
        self.wall_s = 0.0
        self.final_stages_done = 0
        """Stages of the final refinement finished (a checkpoint written between them holds it)."""
        self._final_checkpoint = False
        self.last_frame = None
        """The :class:`~blurbench.slam.frames.SlamFrame` of the last processed frame (what a viewer shows)."""
        self.view = ViewerHook(viewer, self)
        """Calls the viewer (``viewer``; None: none) at the end of each frame and of the run."""

    # ------------------------------------------------------------------------------------------ views
    @property
    def keyframes(self):
        return self.backend.keyframes

    @property
    def gmap(self):
        return self.backend.gmap

    @property
    def loops(self):
        return self.backend.loops

    @property
    def frame_period_s(self) -> float:
        return self.prior.frame_period_s

    @property
    def times_s(self) -> np.ndarray:
        return self.prior.times_s

    @property
    def exposure_fraction(self) -> float:
        return self.prior.exposure_fraction

    def pose_of(self, rec: FrameRecord) -> np.ndarray:
        """The front end's pose of a frame (parallel mode: through this frame's snapshot of the back end)."""
        return self.backend.pose_of(rec) if self.worker is None else self.worker.pose_of(rec)

    def _last_keyframe(self):
        """The last keyframe and its frame, as the front end sees them."""
        return self._keyframe(self.num_keyframes - 1)

    def _keyframe(self, kf_id: int):
        """Keyframe ``kf_id`` and its frame, as the front end sees them."""
        if self.worker is None:
            kf = self.backend.keyframes[kf_id]
            return kf, self.backend.kf_frames[kf.kf_id]
        kf = self.worker.keyframe(kf_id)
        return kf, self.worker.kf_frames[kf.kf_id]

    def _tracking_keyframe(self, fr, T_wc_guess: np.ndarray):
        """The keyframe (and its frame) frame ``fr`` is tracked against, its pose guessed at ``T_wc_guess``
        (``track_reference``): the last keyframe, or with ``sharp`` the most recent keyframe classed sharp among
        the last ``track_reference_keyframes`` that the frame's view still overlaps by
        ``track_reference_min_overlap`` (:meth:`KeyframePolicy.overlap`); the last keyframe when none qualifies."""
        kf, kfr = self._last_keyframe()
        c = self.cfg
        if c.track_reference == "last" or kf.frame_class == "sharp":
            return kf, kfr
        n = self.num_keyframes
        for j in range(n - 2, max(-1, n - 1 - c.track_reference_keyframes), -1):
            kj, kjr = self._keyframe(j)
            if kj.frame_class != "sharp":
                continue
            if self.policy.overlap(fr, invert_T(kj.T_wc) @ T_wc_guess) >= c.track_reference_min_overlap:
                return kj, kjr
        return kf, kfr

    @property
    def num_keyframes(self) -> int:
        """Keyframes made so far (parallel mode: mapped or still queued)."""
        return len(self.backend.keyframes) if self.worker is None else self.worker.num_keyframes

    def is_heldout(self, k: int) -> bool:
        """Frame ``k`` (position in the processed frames) is held out of mapping (``heldout_every``)."""
        return is_heldout(k, self.cfg.heldout_every)

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        return trajectory(self.backend, self.records)

    # ------------------------------------------------------------------------------------------ one frame
    def step(self, k: int) -> FrameRecord:
        """Processed frame ``k`` through the pipeline: motion prior → route → track → keyframe policy → back end."""
        from .frontend import PENDING

        t0 = time.perf_counter()
        stage: dict[str, float] = {}
        frame = self.seq[self.indices[k]]
        fr = self.last_frame = self.loader.load(frame, self.indices[k])
        if self.worker is not None:
            self.worker.check()
            self.worker.begin_frame()  # one snapshot of the back end for the whole frame
        if not self.records:
            return self._first_frame(k, frame, fr, t0)
        # 1. motion prior
        T_pred = self.prior.predict([(r.index, self.pose_of(r)) for r in self.records[-2:]], k)
        T_prev = self.pose_of(self.records[-1])
        dt = self.prior.interval(self.records[-1].index, k)  # seconds since the previous processed frame
        # 2. route (the detector's half)
        ts = time.perf_counter()
        dec = self.router.classify(fr.rgb)
        stage["route"] = time.perf_counter() - ts
        # 3. track
        track_ok, tracked, res, track_ref = False, False, None, None
        ts = time.perf_counter()
        fraction = None
        if dec.frame_class == "failed":  # the metric is undefined on the frame (a constant image): not tracked
            T_wc = T_pred
        else:
            T_wc, res, track_ok, cur, track_ref = self._track(fr, fr.rgb, T_pred, dec.frame_class)
            tracked = True
            if dec.frame_class == PENDING:
                fraction = self.prior.exposure_fraction
                if self.cfg.blur_aware_tracking and track_ok:
                    kf, kfr = track_ref
                    T_wc, res, fraction = self.tracker.track_blur_aware(
                        cur, T_wc, res, T_prev, dt, kf, kfr, self.prior.frame_period_s)
        stage["track"] = time.perf_counter() - ts
        ex = self.prior.exposure(T_wc, T_prev, dt, fraction)
        # 2'. route (the deblurring half, with the exposure of the tracked pose), 3'. track the deblurred image;
        # restore_frames=keyframes: only where the pose depends on it, else once the frame is made a keyframe
        if dec.frame_class == PENDING and self._restore_before_keyframe_policy():
            dec = self._restore(fr, dec, ex, stage)
            if dec.frame_class == "failed" and self.cfg.failed_pose == "predicted":  # the paper's Algorithm 1
                T_wc, res, tracked, track_ok = T_pred, None, False, False
            elif dec.frame_class == "deblurred" and self.cfg.track_on == "deblurred" and dec.deblurred is not None:
                ts = time.perf_counter()
                T_wc, res, track_ok, _, track_ref = self._track(fr, dec.deblurred, T_wc, dec.frame_class,
                                                                two_stage=False)
                stage["track"] += time.perf_counter() - ts
        self.sw.add("track", stage["track"])
        # 4. keyframe policy, 5. map back end
        last_kf, _ = self._last_keyframe()
        T_kf_cur = invert_T(last_kf.T_wc) @ T_wc
        is_kf = self.policy.decide(fr, k, T_kf_cur, dec.frame_class, last_kf.frame_index)
        if is_kf and dec.frame_class == PENDING:  # a blurry keyframe is restored for the map
            dec = self._restore(fr, dec, ex, stage)
        self.sw.add("route", stage["route"])
        ts = time.perf_counter()
        if is_kf:
            inp = keyframe_input(dec, invert_T(ex.T_c_start_c_mid), invert_T(ex.T_c_end_c_mid))
            kf = self._add_keyframe(fr, T_wc, inp, None if res is None else res.information, T_kf_cur)
            ref, T_rel = kf.kf_id, np.eye(4)
        elif tracked:  # relative to the keyframe it was tracked against
            ref, T_rel = track_ref[0].kf_id, invert_T(track_ref[0].T_wc) @ T_wc
        else:
            ref, T_rel = last_kf.kf_id, T_kf_cur
        stage["keyframe"] = time.perf_counter() - ts
        total = time.perf_counter() - t0
        stage["total"] = total
        return FrameRecord(
            index=k, timestamp_s=fr.timestamp_s, name=fr.name, detector_score=dec.score, sharpness=dec.sharpness,
            threshold=dec.threshold, frame_class=dec.frame_class, laplacian_ratio=dec.laplacian_ratio,
            tracked=tracked, track_ok=track_ok, track_residual=None if res is None else photometric_rms(res),
            inlier_ratio=None if res is None else float(res.inlier_ratio), keyframe=is_kf, ref_kf=ref,
            T_kf_frame=T_rel, time_s=total, stage_s=stage, exposure_fraction=fraction)

    def _restore(self, fr, dec, ex, stage: dict[str, float]):
        """:meth:`Router.restore <blurbench.slam.frontend.Router.restore>` of the pending decision ``dec`` with the
        exposure poses ``ex``; its time is added to ``stage["route"]``."""
        ts = time.perf_counter()
        dec = self.router.restore(fr.rgb, dec, None, fr.depth_m, K=self.K, exposure=ex)
        stage["route"] += time.perf_counter() - ts
        return dec

    def _restore_before_keyframe_policy(self) -> bool:
        """A blurry frame is deblurred before the keyframe policy (so every blurry frame is): ``restore_frames=all``,
        or the frame's pose depends on its restoration (``failed_pose=predicted``: a failed frame is placed at the
        prediction; ``track_on=deblurred``: a deblurred frame is tracked on the output). Otherwise only a blurry
        frame made a keyframe is deblurred — the policy reads only whether a frame is sharp, so the trajectory is
        the same — and the others keep the class ``blurry``."""
        c = self.cfg
        return c.restore_frames == "all" or c.failed_pose == "predicted" or c.track_on == "deblurred"

    def _first_frame(self, k: int, frame, fr, t0: float) -> FrameRecord:
        """The first frame anchors the map as the first keyframe: at the ground-truth pose when known (comparable
        plots), routed without a motion estimate."""
        T0 = frame.T_wc if frame.T_wc is not None else np.eye(4)
        T0 = np.asarray(T0, dtype=np.float64)
        dec = self.router.route(fr.rgb, None, fr.depth_m, first=True)
        kf = self._add_keyframe(fr, T0, keyframe_input(dec, np.eye(4), np.eye(4), first=True), None, T0)
        return FrameRecord(
            index=k, timestamp_s=fr.timestamp_s, name=fr.name, detector_score=dec.score, sharpness=dec.sharpness,
            threshold=dec.threshold, frame_class=dec.frame_class, laplacian_ratio=dec.laplacian_ratio,
            tracked=True, track_ok=True, track_residual=None, inlier_ratio=None, keyframe=True, ref_kf=kf.kf_id,
            T_kf_frame=np.eye(4), time_s=time.perf_counter() - t0, stage_s={"total": time.perf_counter() - t0})

    def _track(self, fr, image: np.ndarray, T_pred: np.ndarray, frame_class: str, two_stage: bool = True):
        """:meth:`Tracker.track <blurbench.slam.tracker.Tracker.track>` against the tracking reference
        (:meth:`_tracking_keyframe`): ``(T_wc, result, ok, pyramid, (keyframe, its frame))``, the reference for
        blur-aware tracking and the frame's record. An alignment's success test is the blurry frames' one when
        either of its two frames (this one: ``frame_class``; the previous frame; the reference keyframe) is not
        ``sharp``."""
        kf, kfr = ref = self._tracking_keyframe(fr, T_pred)

        def last() -> tuple[np.ndarray, bool, bool]:  # the previous frame's pose; the reference keyframe? blurry?
            rec = self.records[-1]
            return self.pose_of(rec), rec.keyframe and rec.ref_kf == kf.kf_id, rec.frame_class != "sharp"

        blurry = frame_class != "sharp"
        return (*self.tracker.track(fr, image, T_pred, kf, kfr, len(self.records), last, two_stage, blurry), ref)

    def _add_keyframe(self, fr, T_wc: np.ndarray, inp, info, T_prev_kf_kf: np.ndarray):
        """A new keyframe at ``T_wc`` (``T_prev_kf_kf``: relative to the last keyframe; the first: its world pose):
        mapped now (sequential) or queued for the back end worker (parallel)."""
        kf = build_keyframe(self.num_keyframes, fr, T_wc, inp, self.cfg, self.device)
        if self.worker is None:
            return self.backend.insert(kf, fr, inp, info, self.records)
        thr = None
        if self.cfg.blur_handling == "detector" and self.detector is not None:
            thr = self.router.policy.threshold(self.detector)
        return self.worker.submit(kf, fr, inp, info, T_prev_kf_kf, self.records, thr)

    # ------------------------------------------------------------------------------------------ the run
    def run(self, resume: bool = False) -> SlamResult:
        from ..progress import progress_counter

        self.out.mkdir(parents=True, exist_ok=True)
        ckpt = self.out / CHECKPOINT
        if resume and ckpt.is_file():
            load_checkpoint(self)
            log.info("resuming at frame %d of %d from %s", self.next, len(self.indices), ckpt)
        elif not resume and ckpt.is_file():
            raise ConfigError(f"{self.out} holds a checkpoint of an earlier run: continue it with --resume, or "
                              "choose another --out")
        write_config(self.out / "config.yaml", self.cfg, extra={"sequence": self.seq.name,
                                                                "sequence_format": self.seq.format})
        interrupted = False
        t_start = time.perf_counter() - self.wall_s
        w = self.worker
        main_threads = torch.get_num_threads()
        if w is not None:
            w.reset_from_backend()
        self.view.start()  # before the worker starts: an error here leaves no thread behind
        if w is not None:
            if self.cfg.parallel_threads:
                torch.set_num_threads(int(self.cfg.parallel_threads))  # the front end's (this thread's) share
            w.start()
        last_ckpt_kfs = self.num_keyframes
        try:
            with progress_counter(len(self.indices), desc=f"slam {self.seq.name}", unit="frame",
                                  enabled=self.progress) as bar:
                bar.update(self.next)
                while self.next < len(self.indices):
                    rec = self.step(self.next)
                    self.records.append(rec)
                    self.next += 1
                    self.view.frame(rec)
                    bar.update(1)
                    bar.set_postfix_str(f"{rec.frame_class[:5]} kf={self.num_keyframes} "
                                        f"g={len(self.gmap) if w is None else w.map_size()}", refresh=False)
                    if (self.cfg.checkpoint_every and self.num_keyframes - last_ckpt_kfs
                            >= self.cfg.checkpoint_every):
                        if w is not None:
                            w.drain()  # a checkpoint holds a back end that has mapped every keyframe made
                        self.wall_s = time.perf_counter() - t_start
                        save_checkpoint(self)
                        last_ckpt_kfs = self.num_keyframes
            if w is not None:
                w.drain()
                w.close()
                torch.set_num_threads(main_threads)  # the final refinement has the cores to itself
            if self.cfg.final_iterations:
                self._final_refinement(t_start)
        except KeyboardInterrupt:
            interrupted = True
            log.warning("interrupted at frame %d: writing a checkpoint and the results so far", self.next)
            if w is not None:
                try:
                    self._drain_interrupted(w)
                finally:
                    torch.set_num_threads(main_threads)
        except BaseException:
            if w is not None:
                w.close(abandon=True, timeout=60)
                torch.set_num_threads(main_threads)
            raise
        self.wall_s = time.perf_counter() - t_start
        if interrupted and not self._final_checkpoint:  # (one written in the final pass holds its last whole stage)
            save_checkpoint(self)
        metrics = self.outputs.write(self.backend, self.records, dict(
            wall_s=self.wall_s, stage_s=self.sw.totals, detector=self.detector,
            exposure_fraction=self.prior.exposure_fraction, frame_period_s=self.prior.frame_period_s), interrupted)
        if not interrupted and ckpt.is_file():
            ckpt.unlink()
        fps = len(self.records) / max(self.wall_s, 1e-9)
        result = SlamResult(self.out, len(self.records), len(self.keyframes), len(self.gmap), len(self.loops), fps,
                            metrics, interrupted)
        self.view.end(result)
        return result

    def _final_refinement(self, t_start: float) -> None:
        """The back end's final refinement (:meth:`MapBackend.final_refinement`). With ``checkpoint_every`` it writes a
        checkpoint before the pass and after each of its stages but the last (``final_scales > 1``), and an
        interruption keeps the last of them rather than a half-refined map: a resumed run goes on from the stage
        after it, as an uninterrupted one would."""
        c = self.cfg

        def checkpoint(n: int) -> None:
            self.final_stages_done = n
            self.wall_s = time.perf_counter() - t_start
            save_checkpoint(self)

        if c.checkpoint_every:
            if self.final_stages_done == 0:
                checkpoint(0)
            self._final_checkpoint = True
        self.backend.final_refinement(self.records, self.final_stages_done,
                                      checkpoint if c.checkpoint_every else None)

    def _drain_interrupted(self, w: BackendWorker) -> None:
        """Ctrl-C in parallel mode: map the queued keyframes so the checkpoint and the results are whole; a second
        Ctrl-C abandons them (and the checkpoint) and stops the worker after the keyframe it is mapping."""
        try:
            if w.pending:
                log.warning("mapping the %d queued keyframe(s) first (Ctrl-C again to abandon them)", w.pending)
            w.drain()
        except BaseException as e:  # a second Ctrl-C, or the worker's own error
            if isinstance(e, KeyboardInterrupt):
                log.warning("abandoning the queued keyframes: no checkpoint")
            w.close(abandon=True, timeout=60)
            raise
        w.close()


def run_slam(seq, cfg: SlamConfig, out_dir: str | Path, resume: bool = False, progress: bool = True,
             viewer: SlamViewer | None = None) -> SlamResult:
    """Run the SLAM system on ``seq`` (a :class:`blurbench.datasets.Sequence`) and write ``out_dir``; ``viewer``
    (:func:`blurbench.slam.viewer.create_viewer`) watches it (None: no viewer; the outputs are the same)."""
    from ..native import describe

    log.info("%s", describe())
    system = SlamSystem(seq, cfg, out_dir, progress=progress, viewer=viewer)
    try:
        return system.run(resume=resume)
    finally:
        system.view.close()  # after an error too (a finished run has closed it already)

"""The SLAM loop: route, track, map, close loops, adjust globally, write everything (``blurbench slam``).

Per frame ``t`` (processing resolution, :class:`~blurbench.slam.frames.FrameLoader`):

1. **Predict** the pose by constant velocity from the last two estimates (BRIEF §3); the same velocity gives the
   exposure start/end poses, hence the per-pixel motion-blur field through the frame's depth.
2. **Route** (:mod:`blurbench.slam.frontend`): the detector scores the frame; blurry frames are deblurred
   (:mod:`blurbench.slam.deblur`, the motion field as kernel) and classed ``deblurred`` or ``failed`` by the
   Laplacian-ratio test; ``--blur-handling off|all`` are the ablations.
3. **Track** (:mod:`blurbench.slam.tracking`) sharp and deblurred frames against the last keyframe (constant-velocity
   initialisation), then refine against a render of the map at that estimate (frame-to-model). Tracking failure
   (residual, inlier ratio) retries from the keyframe pose, then falls back to the prediction rather than drifting.
   Failed frames are not tracked: their pose is the prediction.
4. **Keyframes** by motion (translation, rotation), overlap (re-projected valid pixels) and a maximum gap. A new
   keyframe seeds Gaussians where the map is empty, joins the pose graph with an odometry edge, the loop detector,
   and the sliding mapping window (:mod:`blurbench.slam.mapping`).
5. **Loops** (:mod:`blurbench.slam.loop`): verified revisits add loop edges; the pose graph
   (:mod:`blurbench.slam.posegraph`) is optimised, every keyframe's Gaussians move with its correction, and the map
   is adjusted over all keyframes. The same global adjustment runs every ``global_every`` keyframes; a final
   refinement pass ends the run.

Poses of non-keyframes are stored relative to the keyframe they were tracked against, so every keyframe
correction carries them along: ``T_wc(frame) = T_wc(keyframe) · T_kf_frame``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import platform
import resource
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import __version__
from ..config import config_to_dict, write_config
from ..errors import BlurbenchError, ConfigError
from ..geometry import extrapolate_pose, invert_T, rotation_angle_deg
from ..io import write_image, write_json_atomic, write_text_atomic
from ..raster import rasterize
from .config import SlamConfig
from .frames import FrameLoader, SlamFrame
from .gaussians import GaussianMap
from .mapping import Keyframe, Mapper, SharpFrameModel, SubframeModel

log = logging.getLogger(__name__)

CHECKPOINT = "checkpoint.pt"
CHECKPOINT_SCHEMA = "blurbench.slam.checkpoint.v1"


@dataclass
class FrameRecord:
    """What ``frames.csv`` holds for one frame."""

    index: int
    timestamp_s: float
    name: str
    detector_score: float | None
    sharpness: float | None
    threshold: float | None
    frame_class: str
    laplacian_ratio: float | None
    tracked: bool
    track_ok: bool
    track_residual: float | None
    inlier_ratio: float | None
    keyframe: bool
    ref_kf: int
    T_kf_frame: np.ndarray
    time_s: float
    stage_s: dict[str, float] = field(default_factory=dict)
    exposure_fraction: float | None = None
    """The exposure / frame interval the blur of this frame was modelled with (estimated for blurry frames with
    ``blur_aware_tracking``, else the configured value; None for sharp frames)."""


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


def _photometric_rms(res) -> float:
    """Finest-level photometric RMS of a tracking result (intensity units; inf when there is none)."""
    v = res.residual_rms.get("photometric", [math.inf])[0]
    return float(v) if v is not None and math.isfinite(v) else math.inf


class _Stopwatch:
    """Seconds spent per stage over the run (``runtime.json``'s ``stage_s``)."""

    def __init__(self):
        self.totals: dict[str, float] = {}

    def add(self, name: str, seconds: float) -> None:
        self.totals[name] = self.totals.get(name, 0.0) + seconds

    @contextlib.contextmanager
    def time(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - t0)


class SlamSystem:
    """``SlamSystem(seq, cfg, out_dir).run()``; see the module docstring."""

    def __init__(self, seq, cfg: SlamConfig, out_dir: str | Path, progress: bool = True):
        from .frontend import Detector, FrontendConfig, Router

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
        self.exposure_fraction = self._exposure_fraction()
        detector = None
        if cfg.blur_handling == "detector":
            detector = Detector.from_json(cfg.detector) if cfg.detector else Detector.default()
        if cfg.deblurrer == "onnx" and not cfg.deblur_model:
            raise ConfigError("deblurrer=onnx needs --deblur-model PATH (an ONNX deblurring network)")
        self.frontend_cfg = FrontendConfig(
            blur_handling=cfg.blur_handling, threshold_policy=cfg.threshold, relative_ratio=cfg.threshold_ratio,
            relative_window=cfg.threshold_window, deblurrer=cfg.deblurrer, deblur_iterations=cfg.deblur_iterations,
            deblur_model=cfg.deblur_model, exposure_fraction=self.exposure_fraction, device=cfg.device,
            success_test=cfg.success_test)
        self.router = Router(config=self.frontend_cfg, detector=detector)
        self.deblurrer = self.router.deblurrer
        self.detector = detector
        self.gmap = GaussianMap(self.device)
        self.mapper = Mapper(cfg.mapping, self.Kt, cfg.width, cfg.height)
        self.keyframes: list[Keyframe] = []
        self.kf_frames: dict[int, SlamFrame] = {}
        self.records: list[FrameRecord] = []
        self.graph = None
        self.loop_detector = None
        self.loops: list[dict[str, Any]] = []
        self.sw = _Stopwatch()
        self.next = 0
        self.wall_s = 0.0
        self._kf_due_since: int | None = None
        self._prev_track: tuple[int, Any] | None = None  # (record index, pyramid) of the last tracked frame
        self._last_global_map_kf = -(10 ** 9)  # keyframe id of the last map adjustment over all keyframes
        self._init_global()

    # ------------------------------------------------------------------------------------------ set-up
    def _init_global(self):
        from .posegraph import PoseGraph

        self.graph = PoseGraph()
        if self.cfg.loop_closure:
            from .loop import LoopDetector

            self.loop_detector = LoopDetector(self.cfg.loop)

    def _exposure_fraction(self) -> float:
        """Exposure / frame interval for blur kernels and virtual sub-frames: the configured value, else 0.5 (the
        camera's exposure time is metadata SLAM may know; the ground-truth exposure poses are never used)."""
        return 0.5 if self.cfg.exposure_fraction is None else float(self.cfg.exposure_fraction)

    # ------------------------------------------------------------------------------------------ helpers
    def pose_of(self, rec: FrameRecord) -> np.ndarray:
        return self.keyframes[rec.ref_kf].T_wc @ rec.T_kf_frame if self.keyframes else rec.T_kf_frame

    def _last_poses(self, n: int) -> list[np.ndarray]:
        return [self.pose_of(r) for r in self.records[-n:]]

    def is_heldout(self, k: int) -> bool:
        """Frame ``k`` (position in the processed frames) is held out of mapping (``heldout_every``)."""
        n = self.cfg.heldout_every
        return bool(n) and k % n == n // 2

    def _predict(self) -> np.ndarray:
        """Constant-velocity prediction ``T_t = T_{t-1} (T_{t-2}⁻¹ T_{t-1})`` (identity motion with one pose)."""
        P = self._last_poses(2)
        if len(P) == 1:
            return P[0].copy()
        return extrapolate_pose(P[0], P[1], 2.0)

    def _render(self, T_wc: np.ndarray):
        T_cw = torch.as_tensor(invert_T(T_wc), dtype=torch.float32, device=self.device)
        with torch.no_grad():
            return rasterize(*self.gmap.render_args(), T_cw, self.Kt, self.cfg.width, self.cfg.height,
                             near=self.cfg.mapping.near, far=self.cfg.mapping.far)

    def _tensor_rgb(self, rgb_u8: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(rgb_u8, device=self.device).float() / 255.0

    # ------------------------------------------------------------------------------------------ tracking
    def _tracking_image(self, fr: SlamFrame, dec) -> np.ndarray:
        """The image a frame is tracked with (and, as a keyframe, tracked against): the deblurred one for
        deblurred frames when ``track_on`` is ``deblurred``, else the observation."""
        if self.cfg.track_on == "deblurred" and dec.frame_class == "deblurred" and dec.deblurred is not None:
            return dec.deblurred
        return fr.rgb

    def _track(self, fr: SlamFrame, image: np.ndarray, T_pred: np.ndarray, two_stage: bool = True
               ) -> tuple[np.ndarray, Any, bool, Any]:
        """Pose estimate ``T_wc``, the last tracking result, whether tracking succeeded, and the frame's pyramid.

        Two stages when ``track_previous`` is on and the previous frame was tracked: the frame is first aligned
        to the previous frame (a short baseline, so the constant-velocity guess lies well inside the basin of
        convergence), and that pose initialises the alignment to the last keyframe (fewer chained steps, less
        drift). Against the keyframe alone, a guess a fraction of a millimetre off can settle in a neighbouring
        minimum along a weakly constrained direction (a planar scene constrains only three degrees of freedom
        geometrically); measured on the demo, `blurbench bench slam`."""
        from .tracking import prepare_frame, track

        tc = self.cfg.tracking
        kf = self.keyframes[-1]
        kfr = self.kf_frames[kf.kf_id]
        if kfr.pyramid is None:
            kfr.pyramid = prepare_frame(kfr.track_image, kfr.depth_m, self.K, tc.levels, self.device)
        cur = prepare_frame(image, fr.depth_m, self.K, tc.levels, self.device)
        T_init, f2f_ok = T_pred, False
        prev = self._prev_track
        if (two_stage and self.cfg.track_previous and prev is not None and prev[0] == len(self.records) - 1
                and not self.records[-1].keyframe):
            T_prev = self.pose_of(self.records[-1])
            r0 = track(prev[1], cur, invert_T(T_prev) @ T_pred, tc)
            if r0.ok:
                T_init, f2f_ok = T_prev @ r0.T_ref_cur, True
        self._prev_track = None
        res = track(kfr.pyramid, cur, invert_T(kf.T_wc) @ T_init, tc)
        if not res.ok and not f2f_ok:  # retry from the keyframe pose (no motion prior) before giving up
            res2 = track(kfr.pyramid, cur, np.eye(4), tc)
            if res2.ok or _photometric_rms(res2) < _photometric_rms(res):
                res = res2
        ok = bool(res.ok) or f2f_ok
        T_wc = kf.T_wc @ res.T_ref_cur if res.ok else T_init
        if ok:
            self._prev_track = (len(self.records), cur)
        if ok and self.cfg.refine_with_map and len(self.gmap):
            out = self._render(T_wc)
            rd = out.depth_normalised.cpu().numpy().astype(np.float32)
            rd[out.alpha.cpu().numpy() < 0.5] = 0
            rgb = (out.rgb.clamp(0, 1) * 255).round().byte().cpu().numpy()
            ref = prepare_frame(rgb, rd, self.K, tc.levels, self.device)
            r2 = track(ref, cur, np.eye(4), tc)
            if r2.ok:
                T_wc = T_wc @ r2.T_ref_cur
                res = r2
        return T_wc, res, ok, cur

    def _needs_keyframe(self, fr: SlamFrame, T_kf_cur: np.ndarray, overlap: float) -> bool:
        """Motion (translation, rotation) from the last keyframe, frame gap, or overlap below the threshold."""
        c = self.cfg
        if np.linalg.norm(T_kf_cur[:3, 3]) > c.keyframe_translation_m:
            return True
        if rotation_angle_deg(T_kf_cur[:3, :3]) > c.keyframe_rotation_deg:
            return True
        if fr.index - self.keyframes[-1].frame_index >= c.keyframe_max_gap:
            return True
        return overlap < c.keyframe_overlap

    def _postpone_keyframe(self, fr: SlamFrame, overlap: float, frame_class: str) -> bool:
        """Sharpness-aware keyframes: with the detector on, a due keyframe waits (at most ``keyframe_patience``
        frames, and while the overlap with the last keyframe stays above ``keyframe_min_overlap``) for a frame
        the detector calls sharp, so the map is built from, and judged on, sharp views."""
        c = self.cfg
        if c.blur_handling != "detector" or frame_class == "sharp" or c.keyframe_patience <= 0:
            self._kf_due_since = None
            return False
        if self._kf_due_since is None:
            self._kf_due_since = fr.index
        if fr.index - self._kf_due_since >= c.keyframe_patience or overlap < c.keyframe_min_overlap:
            self._kf_due_since = None
            return False
        return True

    def _overlap(self, fr: SlamFrame, T_kf_cur: np.ndarray) -> float:
        """Fraction of the frame's valid-depth pixels (sampled every 4th) that land inside the keyframe image."""
        d = fr.depth_m[::4, ::4]
        v, u = np.nonzero(d > 0)
        if u.size == 0:
            return 0.0
        z = d[v, u]
        u, v = u * 4.0, v * 4.0
        K = self.K
        p = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
        q = p @ T_kf_cur[:3, :3].T + T_kf_cur[:3, 3]
        ok = q[:, 2] > 1e-3
        uu = K[0, 0] * q[ok, 0] / q[ok, 2] + K[0, 2]
        vv = K[1, 1] * q[ok, 1] / q[ok, 2] + K[1, 2]
        inside = (uu >= 0) & (uu <= self.cfg.width - 1) & (vv >= 0) & (vv <= self.cfg.height - 1)
        return float(inside.sum()) / float(u.size)

    # ------------------------------------------------------------------------------------------ keyframes
    def _add_keyframe(self, fr: SlamFrame, T_wc: np.ndarray, decision, track_image: np.ndarray,
                      T_mid_start: np.ndarray, T_mid_end: np.ndarray, info: np.ndarray | None) -> Keyframe:
        c = self.cfg
        kf_id = len(self.keyframes)
        cls = decision.frame_class
        # failed frames (and, for --blur-handling all, every frame) are mapped through their blur model against
        # the observation; deblurred frames against the deblurred image; sharp frames against the observation
        blur_model = cls == "failed" or (cls != "sharp" and (c.blur_handling == "all"
                                                              or c.deblurred_target == "blur_model"))
        target = decision.deblurred if (cls == "deblurred" and decision.deblurred is not None
                                        and not blur_model) else fr.rgb
        model = SubframeModel(T_mid_start, T_mid_end, c.n_sub) if blur_model else SharpFrameModel()
        kf = Keyframe(kf_id=kf_id, frame_index=fr.index, timestamp_s=fr.timestamp_s, T_wc=T_wc.copy(),
                      target_rgb=self._tensor_rgb(target), depth_m=torch.as_tensor(fr.depth_m, device=self.device),
                      frame_class=cls, model=model, exposure=torch.zeros(2, 3, device=self.device))
        fr.track_image = track_image
        fr.pyramid = None
        with self.sw.time("mapping"):
            if len(self.gmap):
                out = self._render(T_wc)
                mask = self.gmap.seed_mask(kf.depth_m, out.alpha, out.depth_normalised, c.growth)
            else:
                mask = None
            self.gmap.add_from_rgbd(kf.target_rgb, kf.depth_m, self.Kt, torch.as_tensor(T_wc), kf_id, mask,
                                    c.growth)
        self.keyframes.append(kf)
        self.kf_frames[kf_id] = fr
        node = self.graph.add_node(T_wc)
        assert node == kf_id
        if kf_id > 0:
            prev = self.keyframes[kf_id - 1]
            self.graph.add_edge(kf_id - 1, kf_id, invert_T(prev.T_wc) @ T_wc,
                                information=self._edge_information(info), kind="odometry")
        with self.sw.time("mapping"):
            self._reclassify_keyframes()
            self.mapper.optimize(self.gmap, self.keyframes[-c.mapping.window:],
                                 iterations=self._keyframe_iterations(kf))
        self._sync_graph()
        with self.sw.time("loop"):
            if self.loop_detector is not None:
                self._loop_closure(kf, fr)
        if c.global_every and kf_id > 0 and kf_id % c.global_every == 0:
            self._global_adjustment(c.global_iterations, "periodic")
        return kf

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

    @staticmethod
    def _edge_information(info: np.ndarray | None) -> np.ndarray:
        """Tracking Hessians are on image units; normalise so an edge's information has trace 6e4 (a few mm /
        mrad), keeping its shape (which directions are well constrained)."""
        if info is None or not np.all(np.isfinite(info)) or np.trace(info) <= 0:
            return np.eye(6) * 1e4
        info = 0.5 * (info + info.T)
        return info * (6e4 / np.trace(info))

    def _sync_graph(self):
        for kf in self.keyframes:
            self.graph.set_pose(kf.kf_id, kf.T_wc)

    def _loop_closure(self, kf: Keyframe, fr: SlamFrame) -> None:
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
            recent = kf.kf_id - self._last_global_map_kf < self.cfg.global_min_gap
            self._global_adjustment(0 if recent else self.cfg.global_iterations, "loop")
            break

    def _global_adjustment(self, iterations: int, why: str) -> None:
        """Pose graph over all keyframes, Gaussians moved with each keyframe's correction, then mapping
        iterations over all keyframes (random order, poses refined)."""
        from .posegraph import relative_corrections

        with self.sw.time("global"):
            self._reclassify_keyframes()
            before = np.stack([kf.T_wc for kf in self.keyframes])
            if len(self.graph.edges) and any(e.kind == "loop" for e in self.graph.edges):
                res = self.graph.optimize(fixed=(0,))
                after = res.T_wc
                corr = relative_corrections(before, after)
                self.gmap.apply_pose_corrections({k: corr[k] for k in range(len(self.keyframes))})
                for k, kf in enumerate(self.keyframes):
                    kf.T_wc = after[k].copy()
            if iterations > 0:
                self.mapper.optimize(self.gmap, self._global_window(), iterations=iterations)
                self._last_global_map_kf = len(self.keyframes) - 1
            self._sync_graph()
            log.debug("global adjustment (%s) over %d keyframes", why, len(self.keyframes))

    def _reclassify_keyframes(self) -> int:
        """Keyframes routed as sharp before the threshold had a history (the relative policy's warm-up) are
        re-judged with the current threshold; those now below it are mapped from then on through their blur model
        (virtual sub-frames against the observation, weight ``w_deblur``) with the exposure taken from the central
        difference of the neighbouring frames' poses. Returns how many changed."""
        if self.cfg.blur_handling != "detector" or self.detector is None:
            return 0
        from .frontend import exposure_poses

        thr = self.router.policy.threshold(self.detector)
        changed = 0
        kf_rec = {r.ref_kf: r.index for r in self.records if r.keyframe}
        for kf in self.keyframes:
            k = kf_rec.get(kf.kf_id)
            if k is None or kf.frame_class != "sharp" or not isinstance(kf.model, SharpFrameModel):
                continue
            sharp = self.records[k].sharpness
            if sharp is None or sharp >= thr:
                continue
            prev = self.pose_of(self.records[k - 1]) if k > 0 else None
            nxt = self.pose_of(self.records[k + 1]) if k + 1 < len(self.records) else None
            if prev is None and nxt is None:
                continue
            if prev is None:  # the first frame: the motion towards the next one, mirrored
                prev = extrapolate_pose(kf.T_wc, nxt, -1.0)
            ex = exposure_poses(kf.T_wc, prev, self.exposure_fraction, T_wc_next=nxt)
            kf.model = SubframeModel(invert_T(ex.T_c_start_c_mid), invert_T(ex.T_c_end_c_mid), self.cfg.n_sub)
            kf.frame_class = "deblurred"
            kf.target_rgb = self._tensor_rgb(self.kf_frames[kf.kf_id].rgb)
            changed += 1
        if changed:
            log.info("%d keyframe(s) re-judged blurry: mapped through their blur model from now on", changed)
        return changed

    def _global_window(self) -> list[Keyframe]:
        """All keyframes, the newest last (the mapper visits the newest every other iteration)."""
        return list(self.keyframes)

    # ------------------------------------------------------------------------------------------ main loop
    def step(self, k: int) -> FrameRecord:
        """One frame: classify (detector), track, and for blurry frames estimate the exposure, deblur and test
        (sharp / deblurred / failed), then the keyframe decision."""
        from .frontend import PENDING, exposure_poses

        t0 = time.perf_counter()
        stage: dict[str, float] = {}
        frame = self.seq[self.indices[k]]
        fr = self.loader.load(frame, self.indices[k])
        if not self.records:  # the first frame anchors the map: ground-truth pose when known (comparable plots)
            T0 = frame.T_wc if frame.T_wc is not None else np.eye(4)
            T0 = np.asarray(T0, dtype=np.float64)
            dec = self.router.route(fr.rgb, None, fr.depth_m, first=True)
            kf = self._add_keyframe(fr, T0, dec, fr.rgb, np.eye(4), np.eye(4), None)
            return FrameRecord(k, fr.timestamp_s, fr.name, dec.score, dec.sharpness, dec.threshold,
                               dec.frame_class, dec.laplacian_ratio, True, True, None, None, True, kf.kf_id,
                               np.eye(4), time.perf_counter() - t0, {"total": time.perf_counter() - t0})
        T_pred = self._predict()
        T_prev = self._last_poses(1)[-1]
        ts = time.perf_counter()
        dec = self.router.classify(fr.rgb)
        stage["route"] = time.perf_counter() - ts
        track_ok, tracked, res = False, False, None
        ts = time.perf_counter()
        fraction = None
        if dec.frame_class == "failed":  # the metric is undefined on the frame (a constant image): not tracked
            T_wc = T_pred
        else:
            T_wc, res, track_ok, cur = self._track(fr, fr.rgb, T_pred)
            tracked = True
            if dec.frame_class == PENDING:
                fraction = self.exposure_fraction
                if self.cfg.blur_aware_tracking and track_ok:
                    T_wc, res, fraction = self._track_blur_aware(cur, T_wc, res, T_prev)
        stage["track"] = time.perf_counter() - ts
        ex = exposure_poses(T_wc, T_prev, self.exposure_fraction if fraction is None else fraction)
        if dec.frame_class == PENDING:
            ts = time.perf_counter()
            dec = self.router.restore(fr.rgb, dec, None, fr.depth_m, K=self.K, exposure=ex)
            stage["route"] += time.perf_counter() - ts
            if dec.frame_class == "failed" and self.cfg.failed_pose == "predicted":  # the paper's Algorithm 1
                T_wc, res, tracked, track_ok = T_pred, None, False, False
            elif dec.frame_class == "deblurred" and self.cfg.track_on == "deblurred" and dec.deblurred is not None:
                ts = time.perf_counter()
                T_wc, res, track_ok, _ = self._track(fr, dec.deblurred, T_wc, two_stage=False)
                stage["track"] += time.perf_counter() - ts
        self.sw.add("track", stage["track"])
        self.sw.add("route", stage["route"])
        T_kf_cur = invert_T(self.keyframes[-1].T_wc) @ T_wc
        overlap = self._overlap(fr, T_kf_cur)
        is_kf = self._needs_keyframe(fr, T_kf_cur, overlap) and not self.is_heldout(k)
        if is_kf and self._postpone_keyframe(fr, overlap, dec.frame_class):
            is_kf = False
        ts = time.perf_counter()
        if is_kf:
            kf = self._add_keyframe(fr, T_wc, dec, self._tracking_image(fr, dec), invert_T(ex.T_c_start_c_mid),
                                    invert_T(ex.T_c_end_c_mid), None if res is None else res.information)
            ref, T_rel = kf.kf_id, np.eye(4)
        else:
            ref, T_rel = self.keyframes[-1].kf_id, T_kf_cur
        stage["keyframe"] = time.perf_counter() - ts
        total = time.perf_counter() - t0
        stage["total"] = total
        return FrameRecord(k, fr.timestamp_s, fr.name, dec.score, dec.sharpness, dec.threshold, dec.frame_class,
                           dec.laplacian_ratio, tracked, track_ok,
                           None if res is None else _photometric_rms(res),
                           None if res is None else float(res.inlier_ratio), is_kf, ref, T_rel, total, stage,
                           fraction)

    def _track_blur_aware(self, cur, T_wc: np.ndarray, res, T_prev: np.ndarray):
        """:func:`blurbench.slam.exposure.track_blur_aware` against the last keyframe, with the velocity from the
        previous pose to the tracked one. Returns ``(T_wc, result, exposure_fraction)``."""
        from .exposure import track_blur_aware, twist_between
        from .tracking import prepare_frame

        kf = self.keyframes[-1]
        kfr = self.kf_frames[kf.kf_id]
        tc = self.cfg.tracking
        if kfr.pyramid is None:
            kfr.pyramid = prepare_frame(kfr.track_image, kfr.depth_m, self.K, tc.levels, self.device)
        T_ref_cur, r, f = track_blur_aware(kfr.pyramid, kfr.track_image, kfr.depth_m, cur, self.K,
                                           invert_T(kf.T_wc) @ T_wc, res, twist_between(T_prev, T_wc),
                                           self.cfg.exposure_candidates, tc)
        return kf.T_wc @ T_ref_cur, r, f

    def run(self, resume: bool = False) -> SlamResult:
        from ..progress import progress_counter

        self.out.mkdir(parents=True, exist_ok=True)
        if resume and (self.out / CHECKPOINT).is_file():
            self._load_checkpoint()
            log.info("resuming at frame %d of %d from %s", self.next, len(self.indices), self.out / CHECKPOINT)
        elif not resume and (self.out / CHECKPOINT).is_file():
            raise ConfigError(f"{self.out} holds a checkpoint of an earlier run: continue it with --resume, or "
                              "choose another --out")
        write_config(self.out / "config.yaml", self.cfg, extra={"sequence": self.seq.name,
                                                                "sequence_format": self.seq.format})
        interrupted = False
        t_start = time.perf_counter() - self.wall_s
        last_ckpt_kfs = len(self.keyframes)
        try:
            with progress_counter(len(self.indices), desc=f"slam {self.seq.name}", unit="frame",
                                  enabled=self.progress) as bar:
                bar.update(self.next)
                while self.next < len(self.indices):
                    rec = self.step(self.next)
                    self.records.append(rec)
                    self.next += 1
                    bar.update(1)
                    bar.set_postfix_str(f"{rec.frame_class[:5]} kf={len(self.keyframes)} g={len(self.gmap)}",
                                        refresh=False)
                    if (self.cfg.checkpoint_every and len(self.keyframes) - last_ckpt_kfs
                            >= self.cfg.checkpoint_every):
                        self.wall_s = time.perf_counter() - t_start
                        self._save_checkpoint()
                        last_ckpt_kfs = len(self.keyframes)
            if self.cfg.final_iterations:
                self._global_adjustment(self.cfg.final_iterations, "final")
        except KeyboardInterrupt:
            interrupted = True
            log.warning("interrupted at frame %d: writing a checkpoint and the results so far", self.next)
        self.wall_s = time.perf_counter() - t_start
        if interrupted:
            self._save_checkpoint()
        metrics = self._write_outputs(interrupted)
        if not interrupted and (self.out / CHECKPOINT).is_file():
            (self.out / CHECKPOINT).unlink()
        fps = len(self.records) / max(self.wall_s, 1e-9)
        return SlamResult(self.out, len(self.records), len(self.keyframes), len(self.gmap), len(self.loops), fps,
                          metrics, interrupted)

    # ------------------------------------------------------------------------------------------ outputs
    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        ts = np.array([r.timestamp_s for r in self.records])
        return ts, np.stack([self.pose_of(r) for r in self.records])

    def _write_outputs(self, partial: bool) -> dict[str, Any] | None:
        from ..trajectory import write_tum_trajectory

        out = self.out
        ts, T = self.trajectory()
        write_tum_trajectory(out / "trajectory.txt", ts, T)
        kts = np.array([kf.timestamp_s for kf in self.keyframes])
        write_tum_trajectory(out / "keyframes.txt", kts, np.stack([kf.T_wc for kf in self.keyframes]))
        self.gmap.write_ply(out / "map.ply")
        self._write_frames_csv()
        renders = None
        if self.cfg.write_renders:
            renders = self._write_renders()
        metrics = None if partial else self._evaluate(renders)
        self._write_runtime(partial)
        return metrics

    def _write_frames_csv(self) -> None:
        import csv
        import io as _io

        buf = _io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["index", "timestamp_s", "name", "detector_score", "sharpness", "threshold", "class",
                    "laplacian_ratio", "tracked", "track_ok", "track_residual", "inlier_ratio", "keyframe",
                    "ref_keyframe", "time_s", "route_s", "track_s", "keyframe_s", "exposure_fraction"])

        def f(v, nd=6):
            return "" if v is None or (isinstance(v, float) and not math.isfinite(v)) else round(float(v), nd)

        for r in self.records:
            w.writerow([r.index, f"{r.timestamp_s:.6f}", r.name, f(r.detector_score), f(r.sharpness),
                        f(r.threshold), r.frame_class, f(r.laplacian_ratio), int(r.tracked), int(r.track_ok),
                        f(r.track_residual), f(r.inlier_ratio), int(r.keyframe), r.ref_kf, f(r.time_s, 4),
                        f(r.stage_s.get("route"), 4), f(r.stage_s.get("track"), 4), f(r.stage_s.get("keyframe"), 4),
                        f(r.exposure_fraction, 4)])
        write_text_atomic(self.out / "frames.csv", buf.getvalue())

    def _write_renders(self) -> dict[str, Path] | None:
        """``renders/<kf>.png`` (the map at each keyframe's final pose, exposure applied) and, where the sequence
        has a sharp ground truth (synthesized blur) or the frame is sharp by construction, ``renders_gt/``."""
        rdir, gdir = self.out / "renders", self.out / "renders_gt"
        has_gt = False
        for kf in self.keyframes:
            out = self._render(kf.T_wc)
            a, b = kf.exposure[0].to(out.rgb), kf.exposure[1].to(out.rgb)
            img = (torch.exp(a) * out.rgb + b).clamp(0, 1)
            name = f"{kf.kf_id:05d}"
            write_image(rdir / f"{name}.png", (img * 255).round().byte().cpu().numpy())
            fr = self.kf_frames.get(kf.kf_id)
            if fr is not None and fr.sharp is not None:
                write_image(gdir / f"{name}.png", fr.sharp)
                has_gt = True
        out = {"renders": rdir, "gt": gdir} if has_gt else {}
        held = self._write_heldout_renders()
        if held:
            out.update(held)
        return out or None

    def _write_heldout_renders(self) -> dict[str, Path] | None:
        """``renders_heldout/<frame>.png``: the map (raw colours, no exposure) at the estimated pose of every held-out
        frame that has a sharp ground truth, and ``renders_heldout_gt/`` that ground truth."""
        if not self.cfg.heldout_every:
            return None
        rdir, gdir = self.out / "renders_heldout", self.out / "renders_heldout_gt"
        n = 0
        for rec in self.records:
            if not self.is_heldout(rec.index):
                continue
            frame = self.seq[self.indices[rec.index]]
            if not frame.has_sharp:
                continue
            fr = self.loader.load(frame, self.indices[rec.index])
            out = self._render(self.pose_of(rec))
            name = f"{rec.index:06d}"
            write_image(rdir / f"{name}.png", (out.rgb.clamp(0, 1) * 255).round().byte().cpu().numpy())
            write_image(gdir / f"{name}.png", fr.sharp)
            n += 1
        return {"heldout": rdir, "heldout_gt": gdir} if n else None

    def _evaluate(self, renders) -> dict[str, Any] | None:
        from ..evaluation.run import EvalConfig, evaluate, write_results
        from ..trajectory import write_tum_trajectory

        gt_T = [self.seq[self.indices[r.index]].T_wc for r in self.records]
        have = [g is not None for g in gt_T]
        if sum(have) < 3 and renders is None:
            return None
        ev = self.out / "eval"
        ev.mkdir(exist_ok=True)
        gt_path = None
        if sum(have) >= 3:
            ts = np.array([r.timestamp_s for r, h in zip(self.records, have) if h])
            write_tum_trajectory(ev / "groundtruth.txt", ts, np.stack([g for g in gt_T if g is not None]))
            gt_path = ev / "groundtruth.txt"
        cfg = EvalConfig(alignment="se3", max_diff_s=0.005, exposure_compensation=True)
        kf_renders = renders is not None and "renders" in renders
        if gt_path is None and not kf_renders:
            return None
        res = evaluate(self.out / "trajectory.txt" if gt_path else None, gt_path, cfg,
                       renders=renders["renders"] if kf_renders else None,
                       gt_images=renders["gt"] if kf_renders else None,
                       keyframes=self.out / "keyframes.txt" if gt_path and len(self.keyframes) >= 3 else None)
        if renders is not None and "heldout" in renders:
            res["heldout"] = self._score_heldout(renders["heldout"], renders["heldout_gt"])
        res["contract"]["frame_subset"] = ("all frames; keyframes block: keyframe poses only" if gt_path else
                                           "keyframe renders only")
        res["contract"]["resolution"] = f"{self.cfg.width}x{self.cfg.height}"
        res["contract"]["device"] = str(self.device)
        res["contract"]["ground_truth_pose"] = "mid-exposure pose of each frame (the sequence's T_wc)"
        from ..datasets.base import data_kind

        res["contract"]["data_kind"] = data_kind(self.seq)
        res["contract"]["system"] = "blurbench slam"
        if "heldout" in res:
            res["contract"]["heldout"] = (f"every {self.cfg.heldout_every}th frame (k mod {self.cfg.heldout_every} = "
                                          f"{self.cfg.heldout_every // 2}) is never a keyframe; the map is rendered at "
                                          "its estimated pose and scored against the sharp ground truth, with a "
                                          "per-image affine exposure fit (psnr_db, ssim) and without (*_raw)")
        write_results(res, self.out)
        import json

        return json.loads((self.out / "metrics.json").read_text())

    @staticmethod
    def _score_heldout(renders: Path, gt: Path) -> dict[str, Any]:
        """Held-out views with and without a per-image exposure fit (``metrics.json`` ``heldout`` block)."""
        from ..evaluation.images import evaluate_folders

        fit = evaluate_folders(renders, gt, exposure_compensation=True)
        raw = evaluate_folders(renders, gt, exposure_compensation=False)
        return {"count": fit["count"], "psnr_db": fit["mean"].get("psnr_db"), "ssim": fit["mean"].get("ssim"),
                "lpips": fit["mean"].get("lpips"), "psnr_raw_db": raw["mean"].get("psnr_db"),
                "ssim_raw": raw["mean"].get("ssim"),
                "per_image": [{"name": r.get("name"), "psnr_db": r.get("psnr_db"), "psnr_raw_db": q.get("psnr_db")}
                              for r, q in zip(fit["rows"], raw["rows"])]}

    def _write_runtime(self, partial: bool) -> None:
        counts: dict[str, int] = {}
        for r in self.records:
            counts[r.frame_class] = counts.get(r.frame_class, 0) + 1
        n = len(self.records)
        info = {
            "schema": "blurbench.slam.runtime.v1", "partial": partial, "frames": n, "keyframes": len(self.keyframes),
            "gaussians": len(self.gmap), "loops": self.loops, "classes": counts,
            "wall_s": round(self.wall_s, 3), "fps": round(n / max(self.wall_s, 1e-9), 4),
            "stage_s": {k: round(v, 3) for k, v in self.sw.totals.items()},
            "mapping_iterations": self.mapper.iterations_done,
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
            "device": str(self.device), "threads": torch.get_num_threads(),
            "resolution": [self.cfg.width, self.cfg.height], "blur_handling": self.cfg.blur_handling,
            "detector": None if self.detector is None else {
                "metric": self.detector.metric, "calibrated_threshold": self.detector.threshold,
                "blurry_when": self.detector.blurry_when, "source": self.detector.source,
                "policy": self.cfg.threshold},
            "exposure_fraction": self.exposure_fraction,
            "versions": {"blurbench": __version__, "python": platform.python_version(), "torch": torch.__version__,
                         "numpy": np.__version__},
        }
        if self.device.type == "cuda":
            info["peak_gpu_mb"] = round(torch.cuda.max_memory_allocated(self.device) / 2 ** 20, 1)
        write_json_atomic(self.out / "runtime.json", info)

    # ------------------------------------------------------------------------------------------ checkpoints
    def _save_checkpoint(self) -> None:
        from ..io import atomic_path

        state = {
            "schema": CHECKPOINT_SCHEMA, "config": config_to_dict(self.cfg), "sequence": self.seq.name,
            "next": self.next, "wall_s": self.wall_s, "gmap": self.gmap.state_dict(),
            "keyframes": [{"kf_id": kf.kf_id, "frame_index": kf.frame_index, "T_wc": kf.T_wc,
                           "frame_class": kf.frame_class, "exposure": kf.exposure.detach().cpu(),
                           "subframes": None if not isinstance(kf.model, SubframeModel) else
                           (kf.model.T_mid_start, kf.model.T_mid_end, kf.model.n_sub),
                           "deblurred": kf.target_rgb.cpu() if kf.frame_class == "deblurred" else None}
                          for kf in self.keyframes],
            "records": [r.__dict__ for r in self.records], "loops": self.loops,
            "edges": [(e.i, e.j, e.T_i_j, e.information, e.kind) for e in self.graph.edges],
            "stage_s": self.sw.totals, "mapping_iterations": self.mapper.iterations_done,
            "router": self.router.state_dict() if hasattr(self.router, "state_dict") else None,
            "last_global_map_kf": self._last_global_map_kf,
        }
        with atomic_path(self.out / CHECKPOINT) as tmp:
            torch.save(state, tmp)

    def _load_checkpoint(self) -> None:
        state = torch.load(self.out / CHECKPOINT, map_location="cpu", weights_only=False)
        if state.get("schema") != CHECKPOINT_SCHEMA:
            raise BlurbenchError(f"{self.out / CHECKPOINT}: not a blurbench SLAM checkpoint")
        if state["sequence"] != self.seq.name or state["config"] != config_to_dict(self.cfg):
            raise ConfigError(f"{self.out / CHECKPOINT} was written for another sequence or configuration; "
                              "resume with the same options, or choose another --out")
        self.next = int(state["next"])
        self.wall_s = float(state["wall_s"])
        self.gmap = GaussianMap.from_state_dict(state["gmap"], self.device)
        self.records = [FrameRecord(**r) for r in state["records"]]
        self.loops = state["loops"]
        self.sw.totals = dict(state["stage_s"])
        self.mapper.iterations_done = int(state["mapping_iterations"])
        self._last_global_map_kf = int(state.get("last_global_map_kf", -(10 ** 9)))
        if state.get("router") is not None and hasattr(self.router, "load_state_dict"):
            self.router.load_state_dict(state["router"])
        self.keyframes, self.kf_frames = [], {}
        self._init_global()
        for d in state["keyframes"]:
            fr = self.loader.load(self.seq[d["frame_index"]], d["frame_index"])
            target = d["deblurred"].to(self.device) if d["deblurred"] is not None else self._tensor_rgb(fr.rgb)
            model = SubframeModel(*d["subframes"]) if d["subframes"] is not None else SharpFrameModel()
            kf = Keyframe(kf_id=d["kf_id"], frame_index=d["frame_index"], timestamp_s=fr.timestamp_s,
                          T_wc=np.asarray(d["T_wc"]), target_rgb=target,
                          depth_m=torch.as_tensor(fr.depth_m, device=self.device), frame_class=d["frame_class"],
                          model=model, exposure=d["exposure"].to(self.device))
            fr.track_image = ((target * 255).round().byte().cpu().numpy()
                              if d["deblurred"] is not None and self.cfg.track_on == "deblurred" else fr.rgb)
            fr.pyramid = None
            self.keyframes.append(kf)
            self.kf_frames[kf.kf_id] = fr
            self.graph.add_node(kf.T_wc)
            if self.loop_detector is not None:
                self.loop_detector.add_keyframe(kf.kf_id, kf.timestamp_s, fr.rgb, fr.depth_m, self.K, kf.T_wc)
        for (i, j, T, info, kind) in state["edges"]:
            self.graph.add_edge(i, j, T, information=info, kind=kind)


def run_slam(seq, cfg: SlamConfig, out_dir: str | Path, resume: bool = False, progress: bool = True) -> SlamResult:
    """Run the SLAM system on ``seq`` (a :class:`blurbench.datasets.Sequence`) and write ``out_dir``."""
    return SlamSystem(seq, cfg, out_dir, progress=progress).run(resume=resume)

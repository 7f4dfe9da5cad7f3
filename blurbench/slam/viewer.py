"""Watching a SLAM run: an observer interface the loop calls, a registry of viewers by name, and the rerun viewer.

The loop (:class:`~blurbench.slam.system.SlamSystem`) talks to one :class:`SlamViewer` through a
:class:`ViewerHook`, which reads what the viewer is shown on the main thread and throttles the expensive part:

- :meth:`SlamViewer.on_start` — once, with a :class:`RunInfo` (camera, processed frames, the run folder);
- :meth:`SlamViewer.on_frame` — every processed frame: its :class:`~blurbench.slam.records.FrameRecord` (class,
  detector score, threshold, ...), the input image at the processing size, the front end's pose estimate and the
  ground-truth pose (None without one);
- :meth:`SlamViewer.on_keyframe` — a frame became keyframe ``kf_id``;
- :meth:`SlamViewer.on_loop` — the back end closed a loop between keyframes ``i`` (query) and ``j`` (candidate);
- :meth:`SlamViewer.on_poses` — after a keyframe or a loop: the front end's current estimate of every keyframe and
  every frame so far (loop corrections and refinements applied);
- :meth:`SlamViewer.on_map` — the Gaussian centres and colours, at most every :attr:`SlamViewer.map_every`
  keyframes, evenly subsampled to :attr:`SlamViewer.map_points` (a copy of a few thousand rows: tracking is not
  slowed);
- :meth:`SlamViewer.on_end` — once, with the :class:`FinalState` (final trajectory, keyframes, map, metrics; the
  renders are in the run folder), then :meth:`SlamViewer.close`.

A viewer only reads: the run's outputs are the same with and without one (``tests/test_viewer.py`` compares the
trajectory bytes). In ``mode=parallel`` every call is still made on the main thread; what it shows of the back end
comes through the worker's snapshots (:mod:`blurbench.slam.backend`): keyframe poses, loops and a map preview taken
by the worker after each keyframe job, so a loop or a map may show a few frames after the keyframe that made it.

Viewers are chosen by name (:data:`VIEWERS`, ``blurbench slam --viewer none|rerun``); a new one subclasses
:class:`SlamViewer` and registers a factory with :func:`register_viewer`.

:class:`RerunViewer` logs to rerun-sdk (the optional extra ``blurbench[viewer]``) on two timelines, ``frame`` (the
processed-frame index) and ``time`` (the sequence timestamp as Unix time), under the entity paths of
:data:`RERUN_ENTITIES`. Trajectories are shown **raw**, not aligned, while the run goes: the first frame anchors the
estimate at its ground-truth pose, so both start together and their gap is the drift. At the end the final
trajectory is logged raw and aligned with the final evaluation's own SE(3) (``metrics.json`` ``contract.R_align``,
``t_align``).
"""

from __future__ import annotations

import difflib
import logging
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from ..errors import ConfigError, MissingDependencyError

if TYPE_CHECKING:
    from .records import FrameRecord

log = logging.getLogger(__name__)

__all__ = ["FinalState", "RERUN_ENTITIES", "RerunViewer", "RunInfo", "SlamViewer", "VIEWERS", "ViewerHook",
           "create_viewer", "map_preview", "register_viewer", "viewer_from_options"]

FRAME_CLASS_CODES = {"sharp": 0, "blurry": 1, "deblurred": 2, "failed": 3}
"""``frame/class_code``: the frame class as a number (a time series beside the score), in the order of
:data:`blurbench.slam.frontend.FRAME_CLASSES` (not imported: this module stays torch-free for the command line)."""

RERUN_ENTITIES = {
    "image": "world/camera/image",            # Pinhole (static) + the input image (JPEG or raw) per frame
    "camera": "world/camera",                 # Transform3D: the front end's estimate per frame
    "estimate": "world/estimate",             # LineStrips3D: the estimated trajectory so far (raw)
    "groundtruth": "world/groundtruth",       # LineStrips3D: the ground truth over the same frames
    "keyframes": "world/keyframes",           # Points3D: every keyframe's current position
    "keyframe_cameras": "world/keyframe_cameras",  # one child per keyframe: Transform3D + Pinhole (a frustum)
    "loops": "world/loops",                   # LineStrips3D: one segment per loop edge
    "map": "world/map",                       # Points3D: Gaussian centres, coloured
    "final_estimate": "world/final/estimate",           # LineStrips3D at the end: final trajectory, raw
    "final_aligned": "world/final/estimate_se3",        # ... aligned as metrics.json's evaluation aligned it
    "score": "frame/detector_score",          # Scalars per frame
    "threshold": "frame/threshold",           # Scalars per frame
    "class": "frame/class",                   # TextLog per frame: sharp | blurry | deblurred | failed
    "class_code": "frame/class_code",         # Scalars per frame (FRAME_CLASS_CODES)
    "render": "renders/keyframe/render",      # at the end, at each keyframe's frame: the map's render ...
    "render_gt": "renders/keyframe/groundtruth",        # ... beside the sharp ground truth
    "heldout": "renders/heldout/render",      # held-out views at their estimated poses ...
    "heldout_gt": "renders/heldout/groundtruth",        # ... and their sharp ground truth
    "events": "run/events",                   # TextLog: keyframes, loops, the summary
    "notes": "run/notes",                     # TextDocument (static): what is shown and how
}
"""Where :class:`RerunViewer` logs what (entity paths)."""


# ------------------------------------------------------------------------------------------------------ the data
@dataclass(frozen=True)
class RunInfo:
    """What a viewer learns at the start of a run."""

    sequence: str
    out_dir: Path
    K: np.ndarray
    """``[3, 3]`` float64 pinhole intrinsics at the processing size (``width x height``)."""
    width: int
    height: int
    num_frames: int
    """Frames the run processes."""
    mode: str
    """``sequential`` | ``parallel``."""
    resumed_frames: int = 0
    """Frames already done by the run this one resumes (0: a new run)."""


@dataclass(frozen=True)
class FinalState:
    """What a viewer learns at the end: the run's final estimates (after the final refinement)."""

    timestamps_s: np.ndarray
    """``[N]`` seconds, every processed frame."""
    T_wc: np.ndarray
    """``[N, 4, 4]`` float64 camera-to-world, every processed frame (``trajectory.txt``)."""
    gt_T_wc: list[np.ndarray | None]
    """Per processed frame: its ground-truth ``T_wc`` or None."""
    keyframe_T_wc: np.ndarray
    """``[K, 4, 4]`` every keyframe (``keyframes.txt``)."""
    keyframe_frames: list[int | None]
    """Per keyframe: the processed-frame index it was made from."""
    map_means: np.ndarray | None
    """``[M, 3]`` float32 metres, the Gaussian centres (subsampled to the viewer's cap), or None."""
    map_colours: np.ndarray | None
    """``[M, 3]`` float32 sRGB in [0, 1]."""
    map_size: int
    """Gaussians in the whole map."""
    loops: list[tuple[int, int]]
    metrics: dict[str, Any] | None
    """``metrics.json``'s content (None: no ground truth, or an interrupted run)."""
    out_dir: Path
    summary: str
    interrupted: bool


def map_preview(means, colours, cap: int) -> tuple[np.ndarray, np.ndarray, int] | None:
    """``(means [M, 3] float32, colours [M, 3] float32 in [0, 1], N)``: at most ``cap`` of the ``N`` Gaussians, evenly
    spaced along the map's order (deterministic: no random state is touched), copied to host memory; None for an
    empty map or ``cap <= 0``. ``means``, ``colours``: ``[N, 3]`` torch tensors or arrays."""
    n = int(means.shape[0])
    if n == 0 or cap <= 0:
        return None
    idx = np.unique(np.linspace(0, n - 1, min(n, int(cap))).round().astype(np.int64))

    def host(t) -> np.ndarray:
        if hasattr(t, "detach"):
            import torch

            t = t.detach()[torch.as_tensor(idx, device=t.device)].float().cpu().numpy()
            return np.ascontiguousarray(t, dtype=np.float32)
        return np.ascontiguousarray(np.asarray(t)[idx], dtype=np.float32)

    return host(means), np.clip(host(colours), 0.0, 1.0), n


# ------------------------------------------------------------------------------------------------------ interface
class SlamViewer:
    """The observer interface; every hook does nothing (``--viewer none``). Subclass and override what you show."""

    name = "none"
    map_every = 0
    """Show the map every this many keyframes (0: never during the run)."""
    map_points = 0
    """At most this many Gaussian centres per map update."""

    def on_start(self, info: RunInfo) -> None:
        """Once, before the first frame."""

    def on_frame(self, rec: FrameRecord, image_rgb: np.ndarray, T_wc_est: np.ndarray,
                 T_wc_gt: np.ndarray | None) -> None:
        """A processed frame: ``image_rgb [H, W, 3] uint8`` sRGB at the processing size, the front end's estimate
        ``T_wc_est [4, 4]`` and the ground truth ``T_wc_gt [4, 4]`` (or None)."""

    def on_keyframe(self, kf_id: int, rec: FrameRecord, T_wc: np.ndarray) -> None:
        """Frame ``rec`` became keyframe ``kf_id`` at ``T_wc [4, 4]``."""

    def on_loop(self, i: int, j: int) -> None:
        """A verified loop between keyframe ``i`` (the query) and keyframe ``j`` (the candidate)."""

    def on_poses(self, keyframe_T_wc: np.ndarray, trajectory_T_wc: np.ndarray) -> None:
        """The current estimate of every keyframe ``[K, 4, 4]`` and of every frame so far ``[N, 4, 4]``."""

    def on_map(self, means: np.ndarray, colours: np.ndarray, total: int) -> None:
        """Gaussian centres ``[M, 3]`` float32 metres and colours ``[M, 3]`` float32 sRGB in [0, 1], a subsample of
        the ``total`` Gaussians."""

    def on_end(self, final: FinalState) -> None:
        """Once, after the outputs are written."""

    def close(self) -> None:
        """Release what the viewer holds (called after :meth:`on_end`, and on an error); idempotent."""


VIEWERS: dict[str, Callable[..., SlamViewer]] = {}
"""Viewer name -> factory taking the viewer's keyword options."""


def register_viewer(name: str):
    """Decorator: register a :class:`SlamViewer` factory (a subclass, or a function returning one) as ``name``."""

    def deco(factory):
        VIEWERS[name] = factory
        return factory

    return deco


register_viewer("none")(SlamViewer)


def create_viewer(name: str | None = "none", **options) -> SlamViewer:
    """The viewer registered as ``name`` (None: ``none``) built with ``options`` (a :class:`ConfigError` for an unknown
    name, with the closest one)."""
    name = name or "none"
    if name not in VIEWERS:
        close = difflib.get_close_matches(name, VIEWERS, n=1)
        raise ConfigError(f"unknown viewer {name!r} (known: {', '.join(sorted(VIEWERS))})"
                          + (f"; did you mean {close[0]!r}?" if close else ""))
    return VIEWERS[name](**options)


def viewer_from_options(name: str | None = None, *, rerun_save: str | Path | None = None,
                        rerun_connect: str | None = None, image_scale: float = 1.0, map_every: int = 5,
                        map_points: int = 20000) -> SlamViewer | None:
    """The viewer ``blurbench slam`` options ask for (None: none). ``name`` None: ``rerun`` when ``rerun_save`` or
    ``rerun_connect`` is given, else none. Other registered viewers get ``image_scale``, ``map_every`` and
    ``map_points``."""
    rerun_opts = [f for f, v in (("--rerun-save", rerun_save), ("--rerun-connect", rerun_connect)) if v]
    if name is None:
        name = "rerun" if rerun_opts else "none"
    if name == "none":
        if rerun_opts:
            raise ConfigError(f"{' and '.join(rerun_opts)} need --viewer rerun (not --viewer none)")
        return None
    if name == "rerun":
        return create_viewer("rerun", save=rerun_save, connect=rerun_connect, image_scale=image_scale,
                             map_every=map_every, map_points=map_points)
    if rerun_opts:
        raise ConfigError(f"{' and '.join(rerun_opts)} belong to --viewer rerun, not --viewer {name}")
    return create_viewer(name, image_scale=image_scale, map_every=map_every, map_points=map_points)


# ------------------------------------------------------------------------------------------------------ system side
class ViewerHook:
    """Calls ``viewer`` from the SLAM loop of ``system`` (a :class:`~blurbench.slam.system.SlamSystem`): everything it
    passes is read on the main thread, the back end through the front end's view of it (parallel mode: the worker's
    snapshot)."""

    def __init__(self, viewer: SlamViewer | None, system):
        self.viewer = viewer if viewer is not None else SlamViewer()
        self.system = system
        self.active = type(self.viewer) is not SlamViewer
        self._loops_seen = 0
        self._map_kfs: int | None = None  # keyframes made at the last map update
        self._closed = False
        if self.active and system.worker is not None and self.viewer.map_every:
            system.worker.preview_points = int(self.viewer.map_points)

    # ---------------------------------------------------------------------------------------------- reads
    def _gt(self, k: int) -> np.ndarray | None:
        s = self.system
        T = s.seq[s.indices[k]].T_wc
        return None if T is None else np.asarray(T, dtype=np.float64)

    def _keyframe_poses(self) -> np.ndarray:
        s = self.system
        if s.worker is None:
            poses = [kf.T_wc for kf in s.backend.keyframes]
        else:
            poses = [s.worker.keyframe(i).T_wc for i in range(s.worker.num_keyframes)]
        return np.stack(poses) if poses else np.zeros((0, 4, 4))

    def _trajectory(self) -> np.ndarray:
        s = self.system
        return np.stack([s.pose_of(r) for r in s.records]) if s.records else np.zeros((0, 4, 4))

    def _loops(self) -> list[dict[str, Any]]:
        s = self.system
        return list(s.backend.loops) if s.worker is None else list(s.worker.loops)

    def _map(self):
        s = self.system
        cap = int(self.viewer.map_points)
        if s.worker is None:
            return map_preview(s.backend.gmap.means, s.backend.gmap.colors, cap)
        return s.worker.map_preview

    def _poses(self) -> None:
        self.viewer.on_poses(self._keyframe_poses(), self._trajectory())

    def _new_loops(self) -> bool:
        loops = self._loops()
        for lp in loops[self._loops_seen:]:
            self.viewer.on_loop(int(lp["query_kf"]), int(lp["candidate_kf"]))
        new = len(loops) > self._loops_seen
        self._loops_seen = len(loops)
        return new

    # ---------------------------------------------------------------------------------------------- calls
    def start(self) -> None:
        if not self.active:
            return
        s = self.system
        self.viewer.on_start(RunInfo(sequence=s.seq.name, out_dir=s.out, K=np.asarray(s.K, dtype=np.float64),
                                     width=int(s.cfg.width), height=int(s.cfg.height), num_frames=len(s.indices),
                                     mode=s.cfg.mode, resumed_frames=len(s.records)))
        if s.records:  # a resumed run: what the checkpoint holds
            self._new_loops()
            self._poses()

    def frame(self, rec: FrameRecord) -> None:
        """After frame ``rec`` is done (and appended to the system's records)."""
        if not self.active:
            return
        s = self.system
        if s.worker is not None:  # the front end's view with this frame's keyframe (the next frame retakes it)
            s.worker.begin_frame()
        self.viewer.on_frame(rec, s.last_frame.rgb, s.pose_of(rec), self._gt(rec.index))
        moved = False
        if rec.keyframe:
            self.viewer.on_keyframe(rec.ref_kf, rec, s.pose_of(rec))
            moved = True
        if self.viewer.map_every:  # keyframes in the map (parallel mode: as of this frame's snapshot)
            n = s.num_keyframes if s.worker is None else s.worker.mapped_keyframes
            if n and (self._map_kfs is None or n - self._map_kfs >= self.viewer.map_every):
                m = self._map()
                if m is not None:
                    self.viewer.on_map(*m)
                    self._map_kfs = n
        if self._new_loops():
            moved = True
        if moved:
            self._poses()

    def end(self, result) -> None:
        """After the outputs are written (``result``: the :class:`~blurbench.slam.system.SlamResult`)."""
        if not self.active or self._closed:
            return
        s = self.system
        try:
            ts, T = s.trajectory()
            kf_frames = {r.ref_kf: r.index for r in s.records if r.keyframe}
            kfs = list(s.backend.keyframes)
            m = map_preview(s.backend.gmap.means, s.backend.gmap.colors, int(self.viewer.map_points))
            self._new_loops()
            final = FinalState(
                timestamps_s=np.asarray(ts), T_wc=np.asarray(T), gt_T_wc=[self._gt(r.index) for r in s.records],
                keyframe_T_wc=np.stack([kf.T_wc for kf in kfs]) if kfs else np.zeros((0, 4, 4)),
                keyframe_frames=[kf_frames.get(kf.kf_id) for kf in kfs],
                map_means=None if m is None else m[0], map_colours=None if m is None else m[1],
                map_size=len(s.backend.gmap),
                loops=[(int(lp["query_kf"]), int(lp["candidate_kf"])) for lp in s.backend.loops],
                metrics=result.metrics, out_dir=s.out, summary=result.summary(), interrupted=result.interrupted)
            self.viewer.on_end(final)
        finally:
            self.close()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.viewer.close()


# ------------------------------------------------------------------------------------------------------ rerun
def _import_rerun():
    try:
        import rerun as rr
    except ImportError as e:
        raise MissingDependencyError(f"--viewer rerun needs rerun-sdk ({e}): pip install 'blurbench[viewer]' "
                                     "(or pip install rerun-sdk)") from None
    return rr


def has_display() -> bool:
    """Whether a spawned viewer window can open here (Linux: ``$DISPLAY`` or ``$WAYLAND_DISPLAY``)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def grpc_url(addr: str) -> str:
    """A rerun viewer's gRPC URL from ``addr``: a URL as given (``rerun+http://host:9876/relay``), else ``host:port``
    or ``port`` (host 127.0.0.1)."""
    addr = str(addr).strip()
    if "://" in addr:
        return addr
    host, _, port = addr.rpartition(":")
    if not port.isdigit():
        raise ConfigError(f"--rerun-connect {addr!r}: give HOST:PORT (e.g. 127.0.0.1:9876) or a rerun URL "
                          "(rerun+http://HOST:PORT/relay)")
    return f"rerun+http://{host or '127.0.0.1'}:{port}/relay"


def _positions(T: np.ndarray) -> np.ndarray:
    return np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)[:, :3, 3].astype(np.float32)


def _rgb8(colours: np.ndarray) -> np.ndarray:
    return (np.clip(colours, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


@register_viewer("rerun")
class RerunViewer(SlamViewer):
    """Logs the run with rerun-sdk (see the module docstring for what goes where).

    Sinks: ``save`` (an ``.rrd`` file, written to a temporary name and renamed when the run ends; works headless),
    ``connect`` (a running viewer: ``HOST:PORT`` or a ``rerun+http://`` URL), ``spawn`` (start a viewer window;
    ``None``: when neither ``save`` nor ``connect`` is given and a display is there). ``image_scale`` (0, 1]: the input
    image is logged downscaled by it (area resampling); ``jpeg_quality``: 1-100 logs JPEG, None raw pixels.
    ``map_every`` / ``map_points``: the map throttle (:class:`SlamViewer`)."""

    name = "rerun"

    def __init__(self, save: str | Path | None = None, connect: str | None = None, spawn: bool | None = None,
                 image_scale: float = 1.0, jpeg_quality: int | None = 85, map_every: int = 5,
                 map_points: int = 20000, application_id: str = "blurbench-slam"):
        if not 0.0 < float(image_scale) <= 1.0:
            raise ConfigError(f"viewer image_scale must lie in (0, 1], not {image_scale}")
        if jpeg_quality is not None and not 1 <= int(jpeg_quality) <= 100:
            raise ConfigError(f"viewer jpeg_quality must lie in 1..100 (or None: raw pixels), not {jpeg_quality}")
        if int(map_every) < 0 or int(map_points) < 0:
            raise ConfigError(f"viewer map_every ({map_every}) and map_points ({map_points}) must be >= 0")
        self.save = None if save is None else Path(save)
        self.connect = None if connect is None else grpc_url(connect)
        if spawn is None:
            spawn = self.save is None and self.connect is None and has_display()
        if not spawn and self.save is None and self.connect is None:
            raise ConfigError("--viewer rerun has nowhere to send the run: no display to spawn a viewer on; give "
                              "--rerun-save FILE.rrd (headless; open it later with `rerun FILE.rrd`) or "
                              "--rerun-connect HOST:PORT (a viewer started elsewhere with `rerun`)")
        self.spawn = bool(spawn)
        self.image_scale = float(image_scale)
        self.jpeg_quality = None if jpeg_quality is None else int(jpeg_quality)
        self.map_every = int(map_every)
        self.map_points = int(map_points)
        self.application_id = application_id
        self.rr = _import_rerun()  # fail before the run starts, not at its first frame
        self.rec = None
        self._cm = None  # the atomic_path context of the recording file
        self._tmp: Path | None = None
        self._ended = False
        self._est: list[np.ndarray] = []  # positions of the estimate so far
        self._gt: list[np.ndarray] = []  # ground-truth positions of the same frames (frames without one: skipped)
        self._kf_pos = np.zeros((0, 3), np.float32)
        self._loops: list[tuple[int, int]] = []
        self._info: RunInfo | None = None
        self._frame = 0
        self._time_s: float | None = None

    # ---------------------------------------------------------------------------------------------- helpers
    def _time(self, frame: int, t_s: float | None) -> None:
        self.rec.set_time("frame", sequence=int(frame))
        if t_s is not None and math.isfinite(t_s):
            self.rec.set_time("time", timestamp=float(t_s))

    def _image(self, rgb: np.ndarray):
        rr = self.rr
        if self.image_scale < 1.0:
            import cv2

            h, w = rgb.shape[:2]
            size = (max(1, round(w * self.image_scale)), max(1, round(h * self.image_scale)))
            rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        img = rr.Image(np.ascontiguousarray(rgb), color_model="RGB")
        return img.compress(jpeg_quality=self.jpeg_quality) if self.jpeg_quality is not None else img

    def _pinhole(self, K: np.ndarray, w: int, h: int, plane: float | None = None):
        return self.rr.Pinhole(image_from_camera=K, resolution=[w, h], camera_xyz=self.rr.ViewCoordinates.RDF,
                               image_plane_distance=plane)

    def _transform(self, T: np.ndarray):
        T = np.asarray(T, dtype=np.float64)
        return self.rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])

    def _strips(self) -> None:
        rr, E = self.rr, RERUN_ENTITIES
        if self._est:
            self.rec.log(E["estimate"], rr.LineStrips3D([np.stack(self._est)], colors=[[255, 140, 0]],
                                                        radii=0.003, labels=["estimate"]))
        if self._gt:
            self.rec.log(E["groundtruth"], rr.LineStrips3D([np.stack(self._gt)], colors=[[60, 180, 75]],
                                                           radii=0.003, labels=["ground truth"]))

    def _loop_segments(self) -> None:
        if not self._loops:
            return
        n = len(self._kf_pos)
        segs = [np.stack([self._kf_pos[i], self._kf_pos[j]]) for i, j in self._loops if i < n and j < n]
        if segs:
            self.rec.log(RERUN_ENTITIES["loops"], self.rr.LineStrips3D(segs, colors=[[230, 25, 75]], radii=0.004))

    # ---------------------------------------------------------------------------------------------- hooks
    def on_start(self, info: RunInfo) -> None:
        rr, E = self.rr, RERUN_ENTITIES
        self._info = info
        self.rec = rec = rr.RecordingStream(self.application_id)
        sinks = []
        if self.save is not None:
            from ..io import atomic_path

            self._cm = atomic_path(self.save, suffix=".rrd")
            self._tmp = self._cm.__enter__()
            sinks.append(rr.FileSink(str(self._tmp)))
        if self.connect is not None:
            sinks.append(rr.GrpcSink(self.connect))
        if self.spawn:
            rec.spawn(connect=not sinks)
            if sinks:
                sinks.append(rr.GrpcSink())  # the spawned viewer's default address
        if sinks:
            rec.set_sinks(*sinks)
        rec.send_recording_name(f"blurbench slam {info.sequence} -> {info.out_dir}")
        rec.log(E["notes"], rr.TextDocument(
            f"# blurbench slam: {info.sequence}\n\n"
            f"Run folder `{info.out_dir}`, {info.num_frames} frames at {info.width}x{info.height}, "
            f"{info.mode} mode.\n\n"
            "- `world/estimate` (orange): the front end's estimate of every frame so far, **raw** (not aligned): the "
            "first frame is anchored at its ground-truth pose, so the gap to `world/groundtruth` (green) is the "
            "drift; re-logged with the corrected poses after every keyframe and loop.\n"
            "- `world/final/estimate_se3`: the final trajectory aligned as the evaluation aligned it (metrics.json).\n"
            "- `frame/*`: detector score and threshold (the detector's units), class (0 sharp, 1 blurry: not "
            "deblurred, 2 deblurred, 3 failed).\n- `world/map`: Gaussian centres (a subsample), every few keyframes.\n"
            "- `renders/*`: at the end, the map rendered at each keyframe beside the sharp ground truth.\n",
            media_type="text/markdown"), static=True)
        w, h = info.width, info.height
        if self.image_scale < 1.0:
            w2, h2 = max(1, round(w * self.image_scale)), max(1, round(h * self.image_scale))
            sx, sy = w2 / w, h2 / h
            K = np.asarray(info.K, dtype=np.float64).copy()
            K[0, 0] *= sx
            K[1, 1] *= sy
            K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
            K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
            rec.log(E["image"], self._pinhole(K, w2, h2, 0.1), static=True)
        else:
            rec.log(E["image"], self._pinhole(info.K, w, h, 0.1), static=True)
        for key, name in (("score", "detector score"), ("threshold", "threshold"), ("class_code", "class")):
            rec.log(E[key], rr.SeriesLines(names=name), static=True)

    def on_frame(self, rec: FrameRecord, image_rgb, T_wc_est, T_wc_gt) -> None:
        rr, E, r = self.rr, RERUN_ENTITIES, self.rec
        self._frame, self._time_s = rec.index, rec.timestamp_s
        self._time(rec.index, rec.timestamp_s)
        r.log(E["camera"], self._transform(T_wc_est))
        r.log(E["image"], self._image(image_rgb))
        if rec.detector_score is not None and math.isfinite(rec.detector_score):
            r.log(E["score"], rr.Scalars(float(rec.detector_score)))
        if rec.threshold is not None and math.isfinite(rec.threshold):
            r.log(E["threshold"], rr.Scalars(float(rec.threshold)))
        r.log(E["class"], rr.TextLog(f"frame {rec.index}: {rec.frame_class}" + (" (keyframe)" if rec.keyframe else ""),
                                     level="WARN" if rec.frame_class == "failed" else "INFO"))
        if rec.frame_class in FRAME_CLASS_CODES:
            r.log(E["class_code"], rr.Scalars(float(FRAME_CLASS_CODES[rec.frame_class])))
        self._est.append(_positions(T_wc_est)[0])
        if T_wc_gt is not None:
            self._gt.append(_positions(T_wc_gt)[0])
        n = len(self._est)  # long runs: the growing strips are re-logged less often (bounded recording size)
        if n % max(1, math.ceil(n / 1000)) == 0:
            self._strips()

    def on_keyframe(self, kf_id: int, rec: FrameRecord, T_wc) -> None:
        rr, r = self.rr, self.rec
        info = self._info
        path = f"{RERUN_ENTITIES['keyframe_cameras']}/kf_{kf_id:05d}"
        r.log(path, self._transform(T_wc))
        r.log(path, self._pinhole(info.K, info.width, info.height, 0.05), static=True)
        r.log(RERUN_ENTITIES["events"], rr.TextLog(f"keyframe {kf_id} at frame {rec.index} ({rec.frame_class})"))

    def on_loop(self, i: int, j: int) -> None:
        self._loops.append((int(i), int(j)))
        self.rec.log(RERUN_ENTITIES["events"], self.rr.TextLog(f"loop closed: keyframe {i} -> {j}", level="WARN"))

    def on_poses(self, keyframe_T_wc, trajectory_T_wc) -> None:
        rr, E, r = self.rr, RERUN_ENTITIES, self.rec
        self._kf_pos = _positions(keyframe_T_wc)
        if len(self._kf_pos):
            r.log(E["keyframes"], rr.Points3D(self._kf_pos, colors=[[0, 130, 200]], radii=0.01,
                                              labels=[f"kf {i}" for i in range(len(self._kf_pos))],
                                              show_labels=False))
        self._est = list(_positions(trajectory_T_wc))
        self._strips()
        self._loop_segments()

    def on_map(self, means, colours, total: int) -> None:
        self.rec.log(RERUN_ENTITIES["map"], self.rr.Points3D(means, colors=_rgb8(colours), radii=0.004))

    def on_end(self, final: FinalState) -> None:
        from ..io import read_rgb

        rr, E, r = self.rr, RERUN_ENTITIES, self.rec
        last = len(final.T_wc) - 1
        self._time(max(last, self._frame), float(final.timestamps_s[-1]) if len(final.timestamps_s) else None)
        self._loops = list(final.loops)
        self.on_poses(final.keyframe_T_wc, final.T_wc)
        for kf_id, T in enumerate(final.keyframe_T_wc):
            r.log(f"{E['keyframe_cameras']}/kf_{kf_id:05d}", self._transform(T))
        P = _positions(final.T_wc)
        r.log(E["final_estimate"], rr.LineStrips3D([P], colors=[[255, 140, 0]], radii=0.003,
                                                   labels=["final estimate (raw)"]))
        c = (final.metrics or {}).get("contract") or {}
        if c.get("R_align") is not None and c.get("t_align") is not None:
            R, t = np.asarray(c["R_align"], np.float64), np.asarray(c["t_align"], np.float64)
            s = float((final.metrics or {}).get("scale") or 1.0)
            Pa = (s * (R @ P.astype(np.float64).T)).T + t
            r.log(E["final_aligned"], rr.LineStrips3D([Pa.astype(np.float32)], colors=[[145, 30, 180]], radii=0.003,
                                                      labels=[f"final estimate ({c.get('alignment', 'se3')}-aligned)"]))
        if final.map_means is not None:
            self.on_map(final.map_means, final.map_colours, final.map_size)
        r.log(E["events"], rr.TextLog(final.summary.replace("\n", "; ")))
        # renders beside their ground truth, each at the frame it shows
        out = Path(final.out_dir)
        for kf_id, k in enumerate(final.keyframe_frames):
            name = f"{kf_id:05d}.png"
            if k is None or not (out / "renders" / name).is_file():
                continue
            self._time(k, float(final.timestamps_s[k]))
            r.log(E["render"], self._image_full(read_rgb(out / "renders" / name)))
            if (out / "renders_gt" / name).is_file():
                r.log(E["render_gt"], self._image_full(read_rgb(out / "renders_gt" / name)))
        for p in sorted((out / "renders_heldout").glob("*.png")) if (out / "renders_heldout").is_dir() else []:
            k = int(p.stem)
            if k >= len(final.timestamps_s):
                continue
            self._time(k, float(final.timestamps_s[k]))
            r.log(E["heldout"], self._image_full(read_rgb(p)))
            g = out / "renders_heldout_gt" / p.name
            if g.is_file():
                r.log(E["heldout_gt"], self._image_full(read_rgb(g)))
        self._ended = True

    def _image_full(self, rgb: np.ndarray):
        """Renders at full processing size (lossless: PSNR is read from them)."""
        return self.rr.Image(np.ascontiguousarray(rgb), color_model="RGB")

    def close(self) -> None:
        """Flush and disconnect. After :meth:`on_end` the recording is renamed onto ``save``; a run that failed before
        its end leaves no file (the temporary one is removed). An unreachable ``connect`` viewer only warns: the file
        is still whole."""
        rec, self.rec = self.rec, None
        cm, self._cm = self._cm, None
        try:
            if rec is not None:
                try:
                    rec.flush(timeout_sec=30.0)
                except RuntimeError as e:  # a gRPC sink that never connected; the file sink has its data
                    log.warning("rerun: %s (the viewer at %s got nothing)", e, self.connect or "the spawned address")
                rec.disconnect()
        except BaseException:
            self._discard()
            raise
        if cm is None:
            return
        if self._ended:
            cm.__exit__(None, None, None)  # atomic_path: renames the temporary file onto save
            log.info("rerun recording: %s (open it with `rerun %s`)", self.save, self.save)
        else:
            self._discard()
            log.warning("the run stopped before its end: no rerun recording written to %s", self.save)

    def _discard(self) -> None:
        if self._tmp is not None:
            self._tmp.unlink(missing_ok=True)
            self._tmp = None

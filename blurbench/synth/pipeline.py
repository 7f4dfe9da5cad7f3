"""``synthesize``: sharp sequence -> blurry sequence with ground truth (paper Eq. blur_formation, discretised).

For output frame ``i`` at time ``t_i`` with exposure ``E`` (a fraction of the frame interval, or seconds):
the exposure window is ``[t_i − E/2, t_i + E/2]``; ``N`` sub-frames at the midpoints
``t_k = t_i + ((k + ½)/N − ½)·E`` are taken from the sub-frame source, each convolved with its
depth-dependent thin-lens kernel (optional), converted to linear light and averaged::

    B = (1/N) Σ_k  K_defocus(d_k) ⊗ γ(I(t_k))        then optional Poisson–Gaussian noise, γ⁻¹, JPEG

The sharp ground truth is the latent image at mid-exposure ``t_i`` (the middle sub-frame when N is odd),
all in focus and noise-free; its pose ``T_wc(t_i)`` goes to ``groundtruth.txt`` and the window's start
and end poses to ``exposure.txt``.

Output (TUM layout, readable by any TUM SLAM reader and by ``blurbench.datasets``)::

    rgb/<ts>.png  depth/<ts>.png  sharp/<ts>.png  rgb.txt  depth.txt  associations.txt  groundtruth.txt
    exposure.txt  intrinsics.json  manifest.json  config.yaml  preview.png

or, with ``pairs=True``: ``sharp/``, ``blur/``, ``pairs.csv``, ``manifest.json``, ``config.yaml``.

Every file is written under a temporary name and renamed. Finished frames are logged to
``.progress.jsonl``; ``resume=True`` continues an interrupted run without redoing them.
"""

from __future__ import annotations

import csv
import hashlib
import io as _io
import json
import logging
import math
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..camera import distort, has_distortion, undistort
from ..config import config_to_dict, write_config
from ..datasets.base import Sequence
from ..datasets.tum import TumWriter, depth_to_png16
from ..errors import ConfigError
from ..geometry import invert_T, pose_to_tum
from ..io import write_image, write_json_atomic, write_text_atomic
from ..motion import exposure_instants, frame_period_s
from ..progress import progress_bar, progress_counter
from .config import PAIR_JPEG_QUALITY, SynthConfig
from .defocus import ThinLens, apply_defocus, coc_diameter_px
from .noise import jpeg_roundtrip, poisson_gaussian
from .preview import write_preview
from .sensor import (SensorConfig, apply_depth_sensor, auto_exposure_gains, encode_response, integrate_depth,
                     luminance, vignetting_map)
from .sources import Latent, make_source

log = logging.getLogger(__name__)

PROGRESS_FILE = ".progress.jsonl"
STATE_FILE = ".synth_state.json"


@dataclass
class SynthResult:
    out_dir: Path
    manifest: dict[str, Any]

    def summary(self) -> str:
        m = self.manifest
        fr = m["frames"]
        paths = [f["blur_path_mean_px"] for f in fr if f.get("blur_path_mean_px") is not None]
        lines = [f"wrote {len(fr)} {'pairs' if m['config']['pairs'] else 'frames'} to {self.out_dir}",
                 f"  input: {m['input']['name']} ({m['input']['format']}, {m['input']['resolution'][0]}x"
                 f"{m['input']['resolution'][1]}), sub-frames from {m['source']}",
                 f"  {m['config']['subframes']} sub-frames, exposure {m['config']['exposure']:.2f} of the frame "
                 f"interval ({m['config']['schedule']}), defocus {'on' if m['config']['defocus'] else 'off'}, "
                 f"noise {'on' if m['config']['noise'] else 'off'}, seed {m['config']['seed']}"]
        if m["config"].get("pair_amounts"):
            c = m["config"]
            conds = ", ".join(c["pair_conditions"]) or "as configured"
            lines.append(f"  graded: amounts {', '.join(f'{a:g}' for a in c['pair_amounts'])} px, types "
                         f"{', '.join(c['pair_types'])}, conditions {conds} (exposure and f-number solved per "
                         "pair)")
        if paths:
            lines.append(f"  blur path length: mean {np.mean(paths):.2f} px, max "
                         f"{max(f['blur_path_max_px'] for f in fr if f.get('blur_path_max_px') is not None):.2f} px")
        lines.append("  contents: " + ", ".join(m["contents"]))
        return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------------
# schedules and blur measures


def exposure_fraction(cfg: SynthConfig, i: int, rng: np.random.Generator) -> float:
    """Exposure of output frame ``i`` as a fraction of the frame interval, by the configured schedule."""
    if cfg.schedule == "constant":
        return cfg.exposure
    if cfg.schedule == "random":
        return float(rng.uniform(cfg.exposure_min, cfg.exposure))
    # bursts: burst_length frames exposed for `exposure` every burst_every frames, `exposure_min` between them
    return cfg.exposure if in_burst(cfg, i) else cfg.exposure_min


def in_burst(cfg: SynthConfig, i: int) -> bool:
    """Input frame ``i`` lies in a burst of ``schedule=bursts``: ``burst_length`` frames every ``burst_every``,
    from :func:`burst_phase`."""
    return ((i - burst_phase(cfg)) % cfg.burst_every) < cfg.burst_length


def burst_phase(cfg: SynthConfig) -> int:
    """The input frame at which bursts start (modulo ``burst_every``): ``burst_phase``, or drawn from the seed."""
    if cfg.burst_phase is not None:
        return int(cfg.burst_phase) % cfg.burst_every
    return int(np.random.default_rng([cfg.seed, 0x6275]).integers(cfg.burst_every))


def subframe_times(t_mid: float, exposure_s: float, n: int, rule: str = "midpoint") -> np.ndarray:
    """``[n]`` instants (s) in the exposure ``[t_mid − E/2, t_mid + E/2]`` by the motion model's ``rule``
    (:func:`blurbench.motion.exposure_instants`): ``"midpoint"`` for the sub-frames that are averaged (each stands
    for ``1/n`` of the exposure), ``"endpoints"`` for a path sampled from its start to its end."""
    return t_mid + (exposure_instants(n, rule) - 0.5) * exposure_s


def blur_path_lengths(depth_m: np.ndarray, K: np.ndarray, T_mid: np.ndarray, poses: np.ndarray,
                      step_px: int = 8, distortion: tuple[float, ...] = ()) -> np.ndarray:
    """Image-space length (pixels) of the path each scene point travels during the exposure.

    Points: a grid every ``step_px`` pixels with valid depth in the mid-exposure frame, lifted to 3D with
    ``T_mid`` and projected into every pose of ``poses [M, 4, 4]`` (ordered in time, covering the window).
    Returns ``[P]`` path lengths (sum of the distances between successive projections). ``distortion``:
    the lens (OpenCV ``k1 k2 p1 p2 k3``), used both ways.
    """
    H, W = depth_m.shape
    ys, xs = np.mgrid[step_px // 2:H:step_px, step_px // 2:W:step_px]
    d = depth_m[ys, xs]
    ok = d > 0
    if not np.any(ok):
        return np.zeros(0)
    xn, yn = (xs[ok] - K[0, 2]) / K[0, 0], (ys[ok] - K[1, 2]) / K[1, 1]
    if has_distortion(distortion):
        xn, yn, _ = undistort(xn, yn, distortion)
    Xc = np.stack([xn, yn, np.ones_like(xn)], 0) * d[ok]
    Xw = T_mid[:3, :3] @ Xc + T_mid[:3, 3:4]
    uv = []
    for T in poses:
        T_cw = invert_T(T)
        Y = T_cw[:3, :3] @ Xw + T_cw[:3, 3:4]
        x, y = Y[0] / np.maximum(Y[2], 1e-9), Y[1] / np.maximum(Y[2], 1e-9)
        if has_distortion(distortion):
            x, y = distort(x, y, distortion)
        uv.append(np.stack([K[0, 0] * x + K[0, 2], K[1, 1] * y + K[1, 2]], 0))
    uv = np.stack(uv, 0)  # [M, 2, P]
    return np.linalg.norm(np.diff(uv, axis=0), axis=1).sum(0)


# ----------------------------------------------------------------------------------------------------------
# graded pairs (pair_amounts, pair_conditions)

PATH_SEARCH_TOLERANCE = 0.01
"""Relative tolerance of the exposure search for a blur-path length (graded motion pairs)."""


@dataclass(frozen=True)
class PairGrade:
    """What graded output frame gets: ``blur_type`` (None: drawn as without grades), ``amount_px`` (None: the
    configured exposure and lens) and ``condition`` (None: noise / JPEG on the blurry image only, as configured)."""

    blur_type: str | None
    amount_px: float | None
    condition: str | None


def pair_grade(cfg: SynthConfig, i: int) -> PairGrade:
    """The grade of output frame ``i``: frame ``k = (i − start) / stride`` of the selection takes the ``k``-th
    combination of ``pair_amounts`` × ``pair_types`` × ``pair_conditions`` (amounts varying fastest), so any
    ``|amounts|·|types|·|conditions|`` consecutive frames cover every combination once."""
    k = (i - cfg.start) // cfg.stride
    amounts = cfg.pair_amounts or (None,)
    types = tuple(cfg.pair_types) if cfg.pair_amounts else (None,)
    conds = cfg.pair_conditions or (None,)
    a = amounts[k % len(amounts)]
    k //= len(amounts)
    t = types[k % len(types)]
    k //= len(types)
    return PairGrade(t, None if a is None else float(a), conds[k % len(conds)])


def path_instants(exposure_s: float, dt: float) -> int:
    """Instants sampling a blur path from the exposure's start to its end: 17, plus 8 per frame interval beyond
    the first, so long exposures follow the trajectory's curvature."""
    return 17 + 8 * max(0, int(np.ceil(exposure_s / dt)) - 1) if dt > 0 else 17


def motion_path_px(seq: Sequence, depth_m: np.ndarray, K: np.ndarray, T_mid: np.ndarray, t_mid: float,
                   exposure_s: float, dt: float) -> float:
    """The **blur-path length** of a frame exposed for ``exposure_s`` around ``t_mid``, in pixels: the mean, over
    the scene points of the mid-exposure frame (a grid every 8 px where ``depth_m [H, W]`` is valid), of the
    image-space arc length each point's projection travels during ``[t_mid − E/2, t_mid + E/2]`` along the
    ground-truth trajectory (:meth:`Sequence.pose_at`, :func:`path_instants` instants from start to end;
    :func:`blur_path_lengths`). Points behind the camera or depth holes do not count; 0 when none is left."""
    if exposure_s <= 0:
        return 0.0
    poses = seq.pose_at(subframe_times(t_mid, exposure_s, path_instants(exposure_s, dt), "endpoints"))
    pl = blur_path_lengths(depth_m, K, T_mid, poses, distortion=seq.intrinsics.distortion)
    return float(pl.mean()) if pl.size else 0.0


def exposure_for_path(seq: Sequence, depth_m: np.ndarray, K: np.ndarray, T_mid: np.ndarray, t_mid: float,
                      target_px: float, dt: float, max_exposure_s: float) -> tuple[float, float]:
    """The exposure (s) whose :func:`motion_path_px` is ``target_px``, and the length it reaches.

    The path length never falls as the (centred) exposure grows, and grows in proportion at constant velocity, so
    the search steps ``E ← E · target / length(E)`` from one frame interval while it stays inside the bracket of
    exposures known to be too short / too long, and halves the bracket otherwise (a trajectory whose speed changes
    within the window). It stops within :data:`PATH_SEARCH_TOLERANCE` or at ``max_exposure_s`` (the camera moved
    too little: the returned length falls short of the target)."""
    lo, hi = 0.0, math.inf
    E = min(dt if dt > 0 else max_exposure_s, max_exposure_s)
    P = motion_path_px(seq, depth_m, K, T_mid, t_mid, E, dt)
    for _ in range(60):
        if abs(P - target_px) <= PATH_SEARCH_TOLERANCE * target_px:
            break
        if P < target_px:
            lo = E
            if E >= max_exposure_s:
                break
        else:
            hi = E
        step = E * target_px / P if P > 1e-9 else math.inf
        E_new = step if lo < step < hi else (0.5 * (lo + hi) if math.isfinite(hi) else 2.0 * E)
        E = min(E_new, max_exposure_s)
        P = motion_path_px(seq, depth_m, K, T_mid, t_mid, E, dt)
    return float(E), float(P)


def lens_for_radius(lens: ThinLens, depth_m: np.ndarray, fx: float, target_px: float,
                    max_radius_px: float) -> tuple[ThinLens, float]:
    """``lens`` with the f-number whose mean circle-of-confusion radius over the valid depth of ``depth_m`` is
    ``target_px`` (radii clipped at ``max_radius_px`` as :func:`apply_defocus` clips them), and the mean reached.

    The thin-lens radius is proportional to 1/N (:func:`coc_diameter_px`), so the clipped mean falls with N and
    a bisection on log N finds it; a target above what the clip and the in-focus pixels allow stops at the
    widest aperture tried (N = 0.01) and returns the smaller mean it reaches."""
    d = np.asarray(depth_m, dtype=np.float64)
    d = d[d > 0]
    if not d.size:
        raise ConfigError("a graded defocus pair needs valid depth in the mid-exposure frame")
    r1 = coc_diameter_px(d, ThinLens(lens.focal_length_mm, 1.0, lens.focus_m), fx) / 2.0  # radius at N = 1

    def mean_r(n: float) -> float:
        return float(np.minimum(r1 / n, max_radius_px).mean())

    lo, hi = np.log(0.01), np.log(1e4)
    if mean_r(np.exp(lo)) <= target_px:
        n = float(np.exp(lo))
    else:
        for _ in range(60):
            mid_ = 0.5 * (lo + hi)
            if mean_r(np.exp(mid_)) > target_px:
                lo = mid_
            else:
                hi = mid_
        n = float(np.exp(0.5 * (lo + hi)))
    return ThinLens(lens.focal_length_mm, n, lens.focus_m), mean_r(n)


# ----------------------------------------------------------------------------------------------------------


def _versions() -> dict[str, str]:
    import cv2
    import torch

    from ..color import _colour_models

    _colour_models()  # imports colour-science quietly
    import colour

    return {"blurbench": __version__, "python": platform.python_version(), "numpy": np.__version__,
            "torch": torch.__version__, "opencv": cv2.__version__, "colour-science": colour.__version__}


def _config_hash(cfg: SynthConfig, seq: Sequence) -> str:
    d = config_to_dict(cfg)
    for k in ("device", "workers", "preview"):  # how, not what: they do not change the frames
        d.pop(k, None)
    for k, default in (("pair_targets", []), ("mid_offset", 0.0)):  # newer options: unset, old hashes still match
        if d.get(k) in (default, (), None):
            d.pop(k, None)
    payload = json.dumps({"config": d, "input": [seq.name, seq.format, str(seq.root), len(seq)]}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def _prepare_out(out: Path, cfg: SynthConfig, seq: Sequence, resume: bool) -> dict[int, dict]:
    """Create ``out`` or validate it for resuming; return the finished frames' records keyed by index."""
    h = _config_hash(cfg, seq)
    state_path = out / STATE_FILE
    if out.exists() and any(out.iterdir()):
        if not resume:
            raise ConfigError(f"output folder {out} exists and is not empty; pass --resume to continue an "
                              "interrupted run there, or choose another --out")
        if not state_path.is_file():
            raise ConfigError(f"{out} was not written by blurbench synthesize ({STATE_FILE} missing); refusing to "
                              "write into it")
        state = json.loads(state_path.read_text())
        if state.get("config_hash") != h:
            raise ConfigError(f"{out} was synthesized with a different configuration or input "
                              f"(hash {state.get('config_hash')} vs {h}); use the same options or another --out")
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(state_path, {"config_hash": h, "started": time.strftime("%Y-%m-%dT%H:%M:%S")})
    done: dict[int, dict] = {}
    prog = out / PROGRESS_FILE
    if resume and prog.is_file():
        for line in prog.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by the interruption: that frame is redone
            if all((out / p).is_file() for p in rec["files"]):
                done[rec["index"]] = rec
    return done


def synthesize(seq: Sequence, cfg: SynthConfig, out_dir: str | Path, resume: bool = False,
               progress: bool = True) -> SynthResult:
    """Synthesize blur for ``seq`` into ``out_dir`` (see the module docstring). Deterministic for a seed."""
    out = Path(out_dir)
    if seq.root is not None and out.resolve() == Path(seq.root).resolve():
        raise ConfigError("--out must differ from the input folder (inputs are never modified)")
    n_in = len(seq)
    if n_in == 0:
        raise ConfigError(f"sequence {seq.name} has no frames")
    indices = list(range(cfg.start, n_in, cfg.stride))
    if cfg.max_frames is not None:
        indices = indices[: cfg.max_frames]
    if not indices:
        raise ConfigError(f"no frames selected (start={cfg.start}, stride={cfg.stride}, {n_in} input frames)")
    ctx = _frame_context(seq, cfg, indices)

    done = _prepare_out(out, cfg, seq, resume)
    if done:
        log.info("resuming: %d of %d frames already done", len(done), len(indices))
    writer = TumWriter(out, seq.intrinsics) if not cfg.pairs else None
    records: dict[int, dict] = dict(done)
    todo = [i for i in indices if i not in done]
    prog_f = open(out / PROGRESS_FILE, "a", encoding="utf-8")

    def log_done(rec: dict) -> None:  # called only once all of the frame's files are in place
        records[rec["index"]] = rec
        prog_f.write(json.dumps(rec) + "\n")
        prog_f.flush()
        os.fsync(prog_f.fileno())

    try:
        if cfg.workers > 1 and len(todo) > 1:
            _run_workers(seq, cfg, out, todo, log_done, progress, ctx.gains)
        else:
            for i in progress_bar(todo, desc="synthesize", unit="frame", enabled=progress):
                rec, writes = _synthesize_frame(seq, ctx, cfg, i, out)
                _write_all(writes)
                log_done(rec)
    finally:
        prog_f.close()

    recs = [records[i] for i in indices]
    contents = _finalize(out, seq, cfg, recs, writer, ctx.source.kind)
    if cfg.preview:
        sharp_files = [r["files"][0 if cfg.pairs else 1] for r in recs]
        blur_files = [r["files"][1 if cfg.pairs else 0] for r in recs]
        write_preview(out, recs, sharp_files, blur_files)
        contents.append("preview.png")
    manifest = {
        "tool": "blurbench synthesize",
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "versions": _versions(),
        "input": seq.info(),
        "source": ctx.source.kind,
        "config": config_to_dict(cfg),
        "sensor": ctx.sensor.as_dict(),
        "frame_interval_s": ctx.dt,
        "conventions": {"poses": "T_wc camera-to-world, OpenCV camera (x right, y down, z forward), metres",
                        "colour": "sRGB (IEC 61966-2-1) files; averaging in linear light",
                        "depth": "16-bit PNG, 5000 units per metre, 0 = invalid",
                        "exposure_window": "[t - E/2, t + E/2] centred on the frame timestamp t",
                        "sharp": "latent image at mid-exposure, all in focus, noise-free, through the same "
                                 "vignetting, gain and response as the blurry frame",
                        "depth_file": "exposure-integrated depth through the sensor model (see 'sensor')",
                        "gain": "auto-exposure gain applied in linear light (1 without auto_exposure)",
                        "blur_path_px": "image-space path length of scene points during the exposure "
                                        "(grid every 8 px), pixels"},
        "contents": contents,
        "frames": recs,
    }
    write_json_atomic(out / "manifest.json", manifest)
    write_config(out / "config.yaml", cfg, extra={"seq": seq.name, "input_format": seq.format,
                                                  "input_root": str(seq.root) if seq.root else None})
    return SynthResult(out, manifest)


def _write_all(writes: list[tuple[Path, np.ndarray, int]]) -> None:
    for path, img, quality in writes:
        write_image(path, img, jpeg_quality=quality)


# ----------------------------------------------------------------------------------------------------------
# worker processes: each reopens the sequence from its open_spec and takes runs of consecutive frames (so that
# its source cache of neighbouring frames stays warm); results do not depend on the split


_WORKER: dict[str, Any] = {}


@dataclass
class _Context:
    """What every frame of a run needs: the sub-frame source, the lens (defocus), the intrinsics, the input frame
    interval, the resolved sensor model, the per-frame gains (auto-exposure; keyed by input index) and the
    vignetting map."""

    source: Any
    lens: ThinLens | None
    K: np.ndarray
    fx: float
    dt: float
    sensor: SensorConfig
    gains: dict[int, float]
    vignette: np.ndarray | None


def _frame_context(seq: Sequence, cfg: SynthConfig, indices: list[int] | None = None,
                   gains: dict[int, float] | None = None) -> _Context:
    source = make_source(seq, cfg.source, cfg.device, cfg.fill_holes, cfg.flow_preset)
    wants_defocus = cfg.defocus or (cfg.pairs and any(t in ("defocus", "mixed") for t in cfg.pair_types))
    if wants_defocus and source.kind == "flow":
        raise ConfigError("defocus needs per-pixel depth; this input has none (use an RGB-D sequence or the demo)")
    lens = ThinLens(cfg.focal_length_mm, cfg.f_number, cfg.focus_m) if wants_defocus else None
    ts = seq.timestamps_s
    dt = frame_period_s(ts)
    sensor = cfg.sensor.resolved()
    if gains is None:
        gains = {}
        if sensor.auto_exposure and not cfg.pairs and indices:
            meter = [seq.metering_luminance(i) for i in progress_bar(indices, desc="exposure meter", unit="frame",
                                                                       enabled=False)]
            gains = {i: float(g) for i, g in zip(indices, auto_exposure_gains(np.asarray(meter), sensor))}
    k = seq.intrinsics
    vignette = vignetting_map(k.height, k.width, sensor.vignetting, k.cx, k.cy) if sensor.vignetting > 0 else None
    return _Context(source, lens, seq.intrinsics.K, seq.intrinsics.fx, dt, sensor, gains, vignette)


def _worker_init(spec: dict, cfg: SynthConfig, out: Path, threads: int, gains: dict[int, float]) -> None:
    import torch

    from ..datasets.registry import reopen_sequence

    torch.set_num_threads(threads)
    seq = reopen_sequence(spec)
    _WORKER.update(seq=seq, cfg=cfg, out=out, ctx=_frame_context(seq, cfg, gains=gains))


def _worker_run(chunk: list[int]) -> list[dict]:
    seq, cfg, out, ctx = _WORKER["seq"], _WORKER["cfg"], _WORKER["out"], _WORKER["ctx"]
    recs = []
    for i in chunk:
        rec, writes = _synthesize_frame(seq, ctx, cfg, i, out)
        _write_all(writes)
        recs.append(rec)
    return recs


def _run_workers(seq: Sequence, cfg: SynthConfig, out: Path, todo: list[int], log_done, progress: bool,
                 gains: dict[int, float]) -> None:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    if seq.open_spec is None:
        raise ConfigError("workers > 1 needs a sequence opened by name or path (open_sequence); this one was built "
                          "in memory — use workers=1")
    n = min(cfg.workers, len(todo))
    size = max(2, -(-len(todo) // (4 * n)))  # about four runs per worker
    chunks = [todo[k:k + size] for k in range(0, len(todo), size)]
    threads = max(1, (os.cpu_count() or 1) // n)
    mp_ctx = multiprocessing.get_context("spawn")  # never fork a process that has started torch threads
    with ProcessPoolExecutor(n, mp_context=mp_ctx, initializer=_worker_init,
                             initargs=(seq.open_spec, cfg, out, threads, gains)) as ex:
        futures = [ex.submit(_worker_run, c) for c in chunks]
        bar = progress_counter(len(todo), desc=f"synthesize ({n} workers)", unit="frame", enabled=progress)
        try:
            for fut in as_completed(futures):
                recs = fut.result()
                for rec in recs:
                    log_done(rec)
                bar.update(len(recs))
        except BaseException:
            for f in futures:
                f.cancel()
            raise
        finally:
            bar.close()


def _synthesize_frame(seq, ctx: _Context, cfg: SynthConfig, i: int, out: Path
                      ) -> tuple[dict, list[tuple[Path, np.ndarray, int]]]:
    """Compute output frame ``i``: its record (for the manifest) and the images to write (path, pixels,
    JPEG quality). No file is written here."""
    source, lens, K, fx, dt, sensor = ctx.source, ctx.lens, ctx.K, ctx.fx, ctx.dt, ctx.sensor
    frame = seq[i]
    rng = np.random.default_rng([cfg.seed, i])
    blur_type = "motion"
    grade = pair_grade(cfg, i) if cfg.pairs else PairGrade(None, None, None)
    if grade.blur_type is not None:
        blur_type = grade.blur_type
    elif cfg.pairs:
        blur_type = str(rng.choice(list(cfg.pair_types)))
    frac = exposure_fraction(cfg, i, rng)
    if cfg.exposure_s is None:
        E = frac * dt
    else:  # seconds; a schedule scales them by its per-frame fraction relative to --exposure
        E = cfg.exposure_s * (1.0 if cfg.schedule == "constant" else (frac / cfg.exposure if cfg.exposure > 0 else 0.0))
    use_defocus = lens is not None and (blur_type in ("defocus", "mixed") if cfg.pairs else
                                        cfg.defocus and (cfg.defocus_schedule == "all" or in_burst(cfg, i)))
    if cfg.pairs and blur_type == "defocus":
        E = 0.0
    if not cfg.pairs:
        blur_type = ("mixed" if E > 0 else "defocus") if use_defocus else ("motion" if E > 0 else "none")
    t_mid = frame.timestamp_s
    if cfg.mid_offset:  # mid-exposure off the capture instant (its own stream: the other draws are unchanged)
        t_mid = float(t_mid) + float(np.random.default_rng([cfg.seed, i, 4]).uniform(-1.0, 1.0)) * cfg.mid_offset * dt
    graded: dict[str, Any] = {}
    if grade.amount_px is not None:  # graded: the exposure and the lens solved for the amount
        lens, E, graded = _graded_blur(seq, ctx, cfg, i, blur_type, grade.amount_px, float(t_mid))
        use_defocus = lens is not None
    times = subframe_times(t_mid, E, cfg.subframes if E > 0 or grade.amount_px is None else 1)

    acc = None
    mid: Latent | None = None
    radii = []
    sub_depths = []
    k_random = int(np.random.default_rng([cfg.seed, i, 3]).integers(len(times))) if "random" in cfg.pair_targets \
        else -1
    random_lat: Latent | None = None
    for k, (tk, lat) in enumerate(zip(times, source.latents(i, times))):
        if k == k_random:
            random_lat = lat
        if tk == t_mid:
            mid = lat
        sub_depths.append(lat.depth_m)
        img = lat.rgb
        if use_defocus:
            if lat.depth_m is None:
                raise ConfigError("defocus needs per-pixel depth for every sub-frame")
            img, r = apply_defocus(img, lat.depth_m, lens, fx, max_radius_px=cfg.max_coc_radius_px)
            radii.append(r)
        if acc is None:
            acc = np.array(img, dtype=np.float32)
        else:
            np.add(acc, img, out=acc)
    blur_lin = (acc / len(times)).astype(np.float32)
    if mid is None:
        mid = source.latent(i, float(t_mid))
    # the camera: vignetting and gain in linear light, noise (its shot term scales with the gain), response
    gain = ctx.gains.get(i, 1.0) if not cfg.pairs else 1.0
    shade = gain if ctx.vignette is None else ctx.vignette[..., None] * gain
    blur_lin = blur_lin * shade if (gain != 1.0 or ctx.vignette is not None) else blur_lin
    sharp_lin = mid.rgb * shade if (gain != 1.0 or ctx.vignette is not None) else mid.rgb
    cond = grade.condition
    both_noise = cond in ("noise", "noise+jpeg")
    both_jpeg = (cfg.jpeg_quality or PAIR_JPEG_QUALITY) if cond in ("jpeg", "noise+jpeg") else None
    if cfg.noise if cond is None else both_noise:
        blur_lin = poisson_gaussian(blur_lin, cfg.noise_gain * gain, cfg.noise_read, rng)
    if both_noise:  # the sharp image through the same sensor at zero blur, its own noise draw
        sharp_lin = poisson_gaussian(sharp_lin, cfg.noise_gain * gain, cfg.noise_read,
                                     np.random.default_rng([cfg.seed, i, 2]))
    blur8 = encode_response(blur_lin, sensor)
    sharp8 = encode_response(sharp_lin, sensor)
    extra_targets: list[tuple[str, np.ndarray]] = []  # (folder, sRGB codes): in focus, noise-free, like sharp/
    target_rec: dict[str, Any] = {}
    if random_lat is not None:
        extra_targets.append(("random", encode_response(_shaded(random_lat.rgb, shade), sensor)))
        target_rec.update({"random_subframe": k_random, "random_t_s": float(times[k_random]),
                           "random_of": len(times)})
    if "nearest" in cfg.pair_targets:  # the captured frame nearest to mid-exposure (the frame itself, no warp)
        ts = seq.timestamps_s
        j = int(np.argmin(np.abs(ts - t_mid)))
        near = source.latent(j, float(ts[j]))
        extra_targets.append(("nearest", encode_response(_shaded(near.rgb, shade), sensor)))
        target_rec.update({"nearest_index": j, "nearest_t_s": float(ts[j])})
    if cond is None and cfg.jpeg_quality is not None:
        blur8 = jpeg_roundtrip(blur8, cfg.jpeg_quality)
    if both_jpeg is not None:  # both images JPEG-compressed; stored as PNG so nothing is compressed twice
        blur8, sharp8 = jpeg_roundtrip(blur8, both_jpeg), jpeg_roundtrip(sharp8, both_jpeg)

    # ground truth geometry and blur measures
    T_mid = mid.T_wc
    T_start = T_end = None
    path_mean = path_max = None
    if T_mid is not None:
        T_start, T_end = seq.pose_at(t_mid - E / 2), seq.pose_at(t_mid + E / 2)
        if E == 0:
            path_mean = path_max = 0.0
        elif mid.depth_m is not None:
            fine = seq.pose_at(subframe_times(t_mid, E, 17, "endpoints"))  # the whole path, finer than N
            pl = blur_path_lengths(mid.depth_m, K, T_mid, fine, distortion=seq.intrinsics.distortion)
            if pl.size:
                path_mean, path_max = float(pl.mean()), float(pl.max())
    elif source.kind == "flow" and E > 0 and len(seq) > 1:
        j = min(i + 1, len(seq) - 1)
        a, b = (i, j) if j != i else (i - 1, i)
        f01, _ = source.flow_pair(a, b)
        mag = np.linalg.norm(f01, axis=-1) * (E / max(seq[b].timestamp_s - seq[a].timestamp_s, 1e-9))
        path_mean, path_max = float(mag.mean()), float(mag.max())
    elif E == 0:
        path_mean = path_max = 0.0
    if graded:  # the searched length (sampled finely enough for long exposures) is the frame's blur path
        path_mean = graded["motion_path_px"]

    name = frame.name
    ext = ".jpg" if cfg.jpeg_quality is not None and cond is None else ".png"
    rec: dict[str, Any] = {"index": i, "timestamp_s": t_mid, "name": name, "blur_type": blur_type,
                           "exposure_fraction": float(E / dt) if dt > 0 else 0.0, "exposure_s": float(E),
                           "subframes": cfg.subframes, "blur_path_mean_px": path_mean, "blur_path_max_px": path_max,
                           "defocus_radius_mean_px": float(np.mean([r.mean() for r in radii])) if radii else 0.0,
                           "defocus_radius_max_px": float(max(r.max() for r in radii)) if radii else 0.0,
                           "gain": float(gain), "source_rgb": str(frame.rgb_path) if frame.rgb_path else None,
                           **target_rec}
    if cfg.mid_offset:
        rec["capture_timestamp_s"] = float(frame.timestamp_s)
    if cfg.pairs:  # what pairs.csv records of the sensor treatment (and, graded, the amount asked for and reached)
        rec.update({"amount_px": grade.amount_px, "condition": cond or "",
                    "noise": bool(cfg.noise if cond is None else both_noise),
                    "jpeg_quality": (cfg.jpeg_quality if cond is None else both_jpeg),
                    "sensor_sides": "blur" if cond is None else "both", **graded})
    if T_mid is not None:
        rec["T_wc"] = pose_to_tum(T_mid).tolist()
        rec["T_wc_start"] = pose_to_tum(T_start).tolist()
        rec["T_wc_end"] = pose_to_tum(T_end).tolist()
    q = 95 if cfg.jpeg_quality is None else cfg.jpeg_quality
    if cfg.pairs:
        files = [f"sharp/{name}.png", f"blur/{name}{ext}"]
        writes = [(out / files[0], sharp8, q), (out / files[1], blur8, q)]
        for folder, img8 in extra_targets:
            files.append(f"{folder}/{name}.png")
            writes.append((out / files[-1], img8, q))
    else:
        stem = TumWriter.file_stem(t_mid)
        files = [f"rgb/{stem}{ext}", f"sharp/{stem}.png"]
        writes = [(out / files[0], blur8, q), (out / files[1], sharp8, q)]
        depth = _sensor_depth(seq, ctx, frame, i, times, sub_depths, mid, rec, cfg.seed)
        if depth is not None:
            files.append(f"depth/{stem}.png")
            writes.append((out / files[-1], depth_to_png16(depth), q))
    rec["files"] = files
    return rec, writes


def _shaded(rgb_linear: np.ndarray, shade) -> np.ndarray:
    """A latent image through the camera's vignetting and gain (``shade``: a number or ``[H, W, 1]``), as sharp/."""
    return rgb_linear if isinstance(shade, float) and shade == 1.0 else rgb_linear * shade


def _graded_blur(seq, ctx: _Context, cfg: SynthConfig, i: int, blur_type: str, amount_px: float, t_mid: float
                 ) -> tuple[ThinLens | None, float, dict[str, Any]]:
    """Lens and exposure (s) of graded pair ``i``: motion = blur-path length ``amount_px``, defocus = mean
    circle-of-confusion radius ``amount_px``, mixed = half of each (so the recorded total, path + radius, is the
    amount). Returns ``(lens or None, exposure_s, record fields)``."""
    mid = ctx.source.latent(i, t_mid)
    if mid.depth_m is None or mid.T_wc is None:
        raise ConfigError(f"graded pairs need depth and a pose at frame {i} of {seq.name} (an RGB-D sequence with "
                          "poses, or the demo)")
    motion_px = amount_px if blur_type == "motion" else (amount_px / 2 if blur_type == "mixed" else 0.0)
    radius_px = amount_px if blur_type == "defocus" else (amount_px / 2 if blur_type == "mixed" else 0.0)
    E, path = 0.0, 0.0
    if motion_px > 0:
        E, path = exposure_for_path(seq, mid.depth_m, ctx.K, mid.T_wc, t_mid, motion_px, ctx.dt,
                                    cfg.pair_max_exposure * ctx.dt)
    lens, radius = None, 0.0
    if radius_px > 0:
        assert ctx.lens is not None
        lens, radius = lens_for_radius(ctx.lens, mid.depth_m, ctx.fx, radius_px, cfg.max_coc_radius_px)
    return lens, E, {"motion_path_px": path, "defocus_radius_px": radius,
                     "f_number": lens.f_number if lens is not None else None}


def _sensor_depth(seq, ctx: _Context, frame, i: int, times: np.ndarray, sub_depths: list, mid: Latent,
                  rec: dict, seed: int) -> np.ndarray | None:
    """The depth file of output frame ``i`` through the sensor model (module ``sensor``: exposure integration,
    misregistration, range, shadows, dropouts, noise, quantisation); records what it did in ``rec``. None when the
    input has no depth."""
    sensor = ctx.sensor
    raw = frame.depth_m() if ctx.source.kind == "reprojection" else None  # a real sensor's own holes
    if mid.depth_m is None and raw is None:
        return None
    offset = float(sensor.depth_time_offset_s)
    if offset:  # the depth exposure, shifted in time
        sub_depths = [lat.depth_m for lat in ctx.source.latents(i, times + offset)]
    if sensor.depth_integration == "exposure" and all(d is not None for d in sub_depths) and len(set(times)) > 1:
        depth = integrate_depth(sub_depths)
    elif offset:
        depth = ctx.source.latent(i, float(frame.timestamp_s + offset)).depth_m
    else:
        depth = raw if raw is not None else mid.depth_m
    if raw is not None:
        depth = np.where(raw > 0, depth, 0.0).astype(np.float32)
    if not sensor.has_depth_effects:
        rec["depth_valid_fraction"] = float((depth > 0).mean())
        return depth
    rng = np.random.default_rng([seed, i, 1])  # its own stream: depth effects leave the colour noise unchanged
    lum = luminance(mid.rgb) if sensor.depth_dark_threshold > 0 else None
    depth, lost = apply_depth_sensor(depth, lum, ctx.K, sensor, rng)
    rec["depth_valid_fraction"] = float((depth > 0).mean())
    rec["depth_invalidated"] = {k: round(v, 6) for k, v in lost.items()}
    return depth


PAIR_GRADE_COLUMNS = ("amount_px", "condition", "noise", "jpeg_quality", "sensor_sides", "motion_path_px",
                      "defocus_radius_px")
"""pairs.csv columns after the first nine: ``amount_px`` the graded amount asked for (empty: not graded),
``condition`` (clean | noise | jpeg | noise+jpeg; empty: not set), ``noise`` (1: Poisson–Gaussian noise),
``jpeg_quality`` (empty: none), ``sensor_sides`` (``both``: the sharp image had the same noise / JPEG; ``blur``:
only the blurry one), ``motion_path_px`` / ``defocus_radius_px`` (graded: the blur-path length and mean
circle-of-confusion radius reached; ``blur_amount_px`` is their sum)."""


def _grade_cells(r: dict) -> list[str]:
    def num(v):
        return "" if v is None else f"{v:.4f}"

    return [num(r.get("amount_px")), r.get("condition", ""), "1" if r.get("noise") else "0",
            "" if r.get("jpeg_quality") is None else str(r["jpeg_quality"]), r.get("sensor_sides", "blur"),
            num(r.get("motion_path_px")), num(r.get("defocus_radius_px"))]


def _finalize(out: Path, seq: Sequence, cfg: SynthConfig, recs: list[dict], writer: TumWriter | None,
              source_kind: str) -> list[str]:
    from ..geometry import pose_from_tum

    if cfg.pairs:
        buf = _io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["sharp", "blur", "blur_type", "blur_amount_px", "defocus_radius_max_px", "exposure_s", "source",
                    "source_frame", "timestamp_s"] + list(PAIR_GRADE_COLUMNS))
        for r in recs:
            amount = r["blur_path_mean_px"] if r["blur_type"] != "defocus" else 0.0
            if r["blur_type"] in ("defocus", "mixed"):
                amount = (amount or 0.0) + r["defocus_radius_mean_px"]
            if r.get("amount_px") is not None:  # graded: the path and the mean radius reached (valid depth)
                amount = r["motion_path_px"] + r["defocus_radius_px"]
            w.writerow([r["files"][0], r["files"][1], r["blur_type"],
                        "" if amount is None else f"{amount:.4f}", f"{r['defocus_radius_max_px']:.4f}",
                        f"{r['exposure_s']:.6f}", seq.name, r["source_rgb"] or f"{seq.name}:{r['index']}",
                        f"{r['timestamp_s']:.6f}"] + _grade_cells(r))
        write_text_atomic(out / "pairs.csv", buf.getvalue())
        return ["sharp/", "blur/", *(f"{t}/" for t in cfg.pair_targets), "pairs.csv", "manifest.json", "config.yaml"]
    assert writer is not None
    for r in recs:
        T = pose_from_tum(np.asarray(r["T_wc"])) if "T_wc" in r else None
        writer.rows[round(r["timestamp_s"], 6)] = {"t": r["timestamp_s"], "rgb": r["files"][0],
                                                   "depth": next((f for f in r["files"] if f.startswith("depth/")), None),
                                                   "T_wc": T}
    writer.finalize(header=f"blurbench synthesize from {seq.name}")
    contents = ["rgb/ (blurry)", "sharp/ (mid-exposure ground truth)", "rgb.txt"]
    if any(r["depth"] for r in writer.rows.values()):
        contents += ["depth/", "depth.txt", "associations.txt"]
    if any("T_wc" in r for r in recs):
        contents.append("groundtruth.txt (mid-exposure poses)")
        lines = ["# exposure start and end poses (T_wc) of every frame",
                 "# timestamp tx ty tz qx qy qz qw (start) tx ty tz qx qy qz qw (end)"]
        for r in recs:
            if "T_wc" in r:
                lines.append(f"{r['timestamp_s']:.6f} " + " ".join(f"{v:.12f}" for v in r["T_wc_start"] + r["T_wc_end"]))
        write_text_atomic(out / "exposure.txt", "\n".join(lines) + "\n")
        contents.append("exposure.txt")
    contents += ["intrinsics.json", "manifest.json", "config.yaml"]
    return contents

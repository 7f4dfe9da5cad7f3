"""``blurbench deblur IN OUT``: any registered deblurrer (:mod:`blurbench.slam.deblur`) applied to one image, a folder
of images or a whole sequence, written as files that the rest of blurbench reads again.

Inputs (:func:`deblur_path`)
    an image file (OUT: an image file, or a folder that receives ``IN``'s name); a folder of images (OUT: a folder,
    same file names); a sequence in any layout :func:`blurbench.datasets.open_sequence` reads. A sequence keeps its
    layout: every file under IN is copied to the same relative path under OUT except the frames' colour images,
    which are replaced by their deblurred versions (same name and format, so ``blurbench slam`` / ``eval`` /
    ``synthesize`` readers open OUT as they opened IN; depth, poses, lists, ``sharp/`` and ``manifest.json`` are
    copies). A sequence whose frames are not files under one folder (the demo scene, a video) is written in the TUM
    layout instead (colour, depth, ground truth). Colour is processed in linear light and written as 8-bit sRGB.

Blur fields (:class:`FieldSpec`)
    Non-blind deblurrers (``richardson_lucy``, ``wiener``: ``needs_field`` in the registry) need the per-pixel
    blur of each frame. Two sources: ``uniform`` — a user-given linear motion of ``motion_px`` pixels at
    ``angle_deg`` (centred on mid-exposure, the same everywhere); ``oracle`` — the input's recorded exposure:
    the ground-truth exposure start / end poses and the depth of each frame through
    :func:`blurbench.slam.deblur.motion_blur_field` (a synthesize output records them in ``exposure.txt``; the
    number of sub-instants is the synthesis' own, from ``manifest.json``). The oracle field is ground truth no real
    camera has: results with it are an upper bound for the non-blind methods, and every output says so. Without
    either a non-blind method is refused before any work starts.

Bad input (as ``blurbench score``): an image that cannot be read fails on its own, with its path and the reason;
the others are written; nothing under IN is written (OUT may not lie inside IN, nor IN inside OUT). Every file
is written to a temporary name and renamed. An existing, non-empty OUT is refused unless ``resume`` (finish what
an interrupted run with the same options left, skipping outputs already there) or ``overwrite`` (an OUT written by
``blurbench deblur`` is replaced). The work runs on any executor (:mod:`blurbench.executor`, ``--workers``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, DataMissingError

log = logging.getLogger(__name__)

STATE_FILE = ".deblur-state.json"
"""Marks an OUT folder as written by ``blurbench deblur`` (the options' hash: what ``resume`` checks)."""
REPORT_FILE = "deblur.json"
"""What was done: method, options, field source, per-frame failures (in an OUT folder)."""

METHOD_ALIASES = {"rl-tv": "richardson_lucy", "rl_tv": "richardson_lucy", "rltv": "richardson_lucy",
                  "rl": "richardson_lucy", "richardson-lucy": "richardson_lucy"}
"""Other spellings of registered deblurrer names (the issue's ``rl-tv``)."""

ORACLE_NOTE = ("oracle field: the input's ground-truth exposure start/end poses and depth (a real camera does not "
               "record them; an upper bound for the non-blind methods)")


def resolve_method(method: str) -> str:
    """The registry key of ``method`` (aliases such as ``rl-tv`` resolved; unknown names: "did you mean")."""
    from .deblur import DEBLURRERS, create_deblurrer

    key = method.strip().lower()
    key = METHOD_ALIASES.get(key, key.replace("-", "_"))
    if key not in DEBLURRERS:
        create_deblurrer(key)  # raises the registry's error with the known names and "did you mean"
    return key


def model_option(method: str) -> str:
    """Which option of deblurrer ``method`` takes a model file: ``model`` or ``path`` (the ``onnx`` deblurrer)."""
    from .deblur import DEBLURRERS

    spec = DEBLURRERS[resolve_method(method)]
    names = {f.name for f in dataclasses.fields(spec.options)} if spec.options is not None else set()
    if "model" in names or (spec.options is None and spec.name not in ("none", "richardson_lucy", "wiener")):
        return "model"
    if "path" in names:
        return "path"
    raise ConfigError(f"deblurrer {spec.name!r} takes no model file (--model applies to learned and onnx)")


def deblurrer_kwargs(method: str, model: str | Path | None = None, options: dict[str, Any] | None = None,
                     device: str = "cpu") -> tuple[str, dict[str, Any]]:
    """``(registry key, keyword arguments)`` for :func:`blurbench.slam.deblur.create_deblurrer`: ``options``
    (``--set key=value``) typed through the deblurrer's options dataclass (unknown keys: "did you mean"), ``model``
    put under the option that takes a file, ``device`` added for the torch deblurrers."""
    from ..config import build_config
    from .deblur import DEBLURRERS

    key = resolve_method(method)
    spec = DEBLURRERS[key]
    opts = dict(options or {})
    if model is not None:
        opts[model_option(key)] = str(Path(model).expanduser())
    if spec.options is not None:
        cfg = build_config(spec.options, opts)
        opts = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    if opts.get("providers") is not None:
        opts["providers"] = list(opts["providers"])
    if key == "onnx" and not opts.get("path"):
        raise ConfigError("--method onnx needs the network: --model FILE.onnx (or --set path=FILE.onnx)")
    if spec.takes_device:
        opts["device"] = device
    return key, opts


def needs_field(method: str) -> bool:
    from .deblur import DEBLURRERS

    return DEBLURRERS[resolve_method(method)].needs_field


# ----------------------------------------------------------------------------------------------------------------
# blur fields


@dataclass(frozen=True)
class FieldSpec:
    """Where a frame's blur field comes from: ``none`` (no field), ``uniform`` (``motion_px`` pixels of linear
    motion at ``angle_deg``, 0 = along +x, image y down; ``n_samples`` sub-instants, None: about one per pixel) or
    ``oracle`` (the frame's ground-truth exposure poses and depth, module docstring)."""

    kind: str = "none"
    motion_px: float = 0.0
    angle_deg: float = 0.0
    n_samples: int | None = None

    def __post_init__(self):
        if self.kind not in ("none", "uniform", "oracle"):
            raise ConfigError(f"field kind must be none, uniform or oracle, got {self.kind!r}")
        if self.kind == "uniform" and not (math.isfinite(self.motion_px) and self.motion_px >= 0):
            raise ConfigError(f"--motion-px must be a length >= 0 in pixels, got {self.motion_px}")

    def describe(self) -> str:
        if self.kind == "uniform":
            return f"uniform linear motion of {self.motion_px:g} px at {self.angle_deg:g} deg (user-given)"
        return ORACLE_NOTE if self.kind == "oracle" else "none"


def uniform_motion_field(height: int, width: int, motion_px: float, angle_deg: float = 0.0,
                         n_samples: int | None = None):
    """``[S, H, W, 2]`` field of a spatially uniform linear motion: sample ``s`` at ``(u_s − ½) · motion_px`` along
    ``angle_deg`` (``u_s``: the midpoint rule of :func:`blurbench.motion.exposure_instants`, so mid-exposure is the
    latent image, as in synthesis)."""
    from ..motion import exposure_instants
    from .deblur import auto_samples, uniform_field

    n = int(n_samples) if n_samples else auto_samples(motion_px)
    t = exposure_instants(n, "midpoint") - 0.5
    a = math.radians(angle_deg)
    disp = np.stack([t * motion_px * math.cos(a), t * motion_px * math.sin(a)], -1)
    return uniform_field(height, width, disp)


def has_exposure(frame: Any) -> bool:
    """Whether ``frame`` records what the oracle field needs: mid, start and end poses and depth."""
    return (frame.T_wc is not None and frame.T_wc_exposure_start is not None and frame.T_wc_exposure_end is not None
            and frame.has_depth)


def oracle_field(frame: Any, n_samples: int | None = None, width: int | None = None, height: int | None = None,
                 depth_m: np.ndarray | None = None):
    """The blur field of ``frame`` from its recorded exposure: ``motion_blur_field(depth, K, T_c_start_c_mid,
    T_c_end_c_mid)`` with ``T_c_x_c_mid = T_wc_x⁻¹ · T_wc_mid`` (the synthesis' exposure start / end poses relative
    to the mid-exposure pose, the frame's ground truth). ``width × height``: the image size the field is for
    (default: native; K scaled, depth resized without mixing invalid pixels). ``depth_m``: that depth when the
    caller has it already. ``n_samples``: sub-instants (None: about one per pixel of path). ``[S, H, W, 2]``."""
    from ..geometry import invert_T
    from .deblur import motion_blur_field

    if not has_exposure(frame):
        raise DataMissingError(f"frame {frame.name}: no recorded exposure (needs exposure start/end poses, a "
                               "mid-exposure pose and depth) for an oracle blur field",
                               hint="deblur a blurbench synthesize output (exposure.txt), or pass --motion-px L "
                                    "--angle-deg A for a uniform kernel")
    k = frame.intrinsics
    w, h = (k.width, k.height) if width is None else (int(width), int(height))
    if depth_m is None:
        depth_m = frame.depth_m()
        if depth_m.shape != (h, w):
            from .tracking import resize_depth

            depth_m = resize_depth(depth_m, w, h)
    T_mid = np.asarray(frame.T_wc, np.float64)
    T_start = invert_T(np.asarray(frame.T_wc_exposure_start, np.float64)) @ T_mid
    T_end = invert_T(np.asarray(frame.T_wc_exposure_end, np.float64)) @ T_mid
    return motion_blur_field(depth_m, k.scaled(w, h).K, T_start, T_end, n_samples=n_samples)


def manifest_subframes(root: Path | None) -> dict[float, int]:
    """``{timestamp_s: sub-frames}`` from a synthesize output's ``manifest.json`` (empty when there is none)."""
    if root is None or not (Path(root) / "manifest.json").is_file():
        return {}
    try:
        m = json.loads((Path(root) / "manifest.json").read_text())
        return {round(float(f["timestamp_s"]), 6): int(f["subframes"]) for f in m.get("frames", [])
                if f.get("subframes")}
    except (ValueError, KeyError, TypeError):
        return {}


def frame_field(frame: Any, spec: FieldSpec, height: int, width: int, n_samples: int | None = None):
    """The field ``spec`` gives for ``frame`` at ``width × height`` (None for ``none``)."""
    if spec.kind == "uniform":
        return uniform_motion_field(height, width, spec.motion_px, spec.angle_deg, spec.n_samples)
    if spec.kind == "oracle":
        return oracle_field(frame, spec.n_samples or n_samples, width, height)
    return None


# ----------------------------------------------------------------------------------------------------------------
# the work of one image (in a worker)

_DEBLURRER_CACHE: dict[str, Any] = {}
_SEQ_CACHE: dict[str, Any] = {}


def cached_deblurrer(key: str, options: dict[str, Any]):
    """One deblurrer per (name, options) and process (an ONNX session is built once per worker)."""
    from .deblur import create_deblurrer

    token = json.dumps([key, options], sort_keys=True, default=str)
    if token not in _DEBLURRER_CACHE:
        _DEBLURRER_CACHE[token] = create_deblurrer(key, **options)
    return _DEBLURRER_CACHE[token]


def _sequence(token: str):
    if token not in _SEQ_CACHE:
        from ..datasets.registry import reopen_sequence

        _SEQ_CACHE[token] = reopen_sequence(json.loads(token))
    return _SEQ_CACHE[token]


def deblur_task(job: dict[str, Any]) -> dict[str, Any]:
    """Deblur one image and write it (atomically) to ``job["dst"]``; module-level so that worker processes can
    run it. ``job``: ``src`` (an image file) or ``seq`` + ``index`` (a frame of a sequence), ``dst``, ``method``,
    ``options`` (from :func:`deblurrer_kwargs`), ``field`` (a :class:`FieldSpec` as a dict), ``n_samples``.
    Returns ``{"dst", "seconds", "field_seconds", "shape"}``; raises (with the file named) on a bad input."""
    from ..color import linear_to_srgb8, srgb8_to_linear
    from ..io import read_rgb, write_image

    spec = FieldSpec(**job["field"])
    frame = None
    if job.get("seq") is not None:
        frame = _sequence(job["seq"])[int(job["index"])]
        rgb = frame.rgb_linear()
    else:
        rgb = srgb8_to_linear(read_rgb(job["src"]))
    H, W = rgb.shape[:2]
    t0 = time.perf_counter()
    fld = frame_field(frame, spec, H, W, job.get("n_samples")) if spec.kind != "none" else None
    t1 = time.perf_counter()
    out = cached_deblurrer(job["method"], job["options"]).deblur(rgb, fld, None)
    t2 = time.perf_counter()
    write_image(job["dst"], linear_to_srgb8(np.clip(out, 0.0, 1.0)))
    return {"dst": job["dst"], "seconds": t2 - t1, "field_seconds": t1 - t0, "shape": [H, W]}


# ----------------------------------------------------------------------------------------------------------------
# the command


@dataclass
class DeblurResult:
    """What :func:`deblur_path` did: ``kind`` (image | folder | sequence), ``layout`` (copy | tum for sequences),
    images ``written`` and ``skipped`` (resume), ``failed`` ``[(input, reason)]``, the field description."""

    out: Path
    kind: str
    method: str
    options: dict[str, Any]
    field: str
    layout: str | None = None
    written: int = 0
    skipped: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)
    seconds_per_image: float | None = None
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["out"] = str(self.out)
        d["failed"] = [{"input": a, "reason": b} for a, b in self.failed]
        return d


def _inside(a: Path, b: Path) -> bool:
    """``a`` is ``b`` or lies under it."""
    a, b = a.resolve(), b.resolve()
    return a == b or b in a.parents


def input_kind(inp: Path, fmt: str | None = None) -> str:
    """``image``, ``folder`` (images directly inside, no other layout detected) or ``sequence``."""
    from ..io import IMAGE_EXTENSIONS

    if inp.is_file() and inp.suffix.lower() in IMAGE_EXTENSIONS and fmt is None:
        return "image"
    if inp.is_dir() and fmt is None:
        from ..datasets.registry import detect_format

        f = detect_format(inp)
        if f in (None, "images") and any(p.suffix.lower() in IMAGE_EXTENSIONS for p in inp.iterdir()):
            return "folder"
    return "sequence"


def _prepare_out_dir(out: Path, config_hash: str, resume: bool, overwrite: bool) -> None:
    state = out / STATE_FILE
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out} exists and is not a folder; choose another OUT")
    if out.is_dir() and any(out.iterdir()):
        if not state.is_file():
            raise ConfigError(f"{out} exists, is not empty and was not written by blurbench deblur ({STATE_FILE} "
                              "missing); choose another OUT (it is never cleared)")
        if overwrite:
            shutil.rmtree(out)
        elif resume:
            old = json.loads(state.read_text()).get("config_hash")
            if old != config_hash:
                raise ConfigError(f"{out} was written with other options or input (hash {old} vs {config_hash}); "
                                  "use the same options, --overwrite, or another OUT")
        else:
            raise ConfigError(f"{out} exists and is not empty; pass --resume to finish an interrupted run there, "
                              "--overwrite to replace it, or choose another OUT")
    from ..io import write_json_atomic

    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(state, {"config_hash": config_hash, "started": time.strftime("%Y-%m-%dT%H:%M:%S")})


def _copy_file(src: Path, dst: Path) -> None:
    from ..io import atomic_path

    if dst.is_file() and dst.stat().st_size == src.stat().st_size:
        return
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def _copy_layout(root: Path, out: Path, replaced: set[Path]) -> int:
    """Copy every file under ``root`` (hidden files and folders left out) to ``out`` except ``replaced``."""
    n = 0
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in sorted(filenames):
            p = Path(dirpath) / name
            if name.startswith(".") or p.resolve() in replaced:
                continue
            _copy_file(p, out / p.relative_to(root))
            n += 1
    return n


def deblur_path(inp: str | Path, out: str | Path, method: str = "richardson_lucy", model: str | Path | None = None,
                options: dict[str, Any] | None = None, motion_px: float | None = None, angle_deg: float = 0.0,
                n_samples: int | None = None, oracle: bool = True, fmt: str | None = None, device: str = "cpu",
                resume: bool = False, overwrite: bool = False, executor: Any = None, workers: int = 1,
                scheduler: str | None = None, progress: bool = True) -> DeblurResult:
    """Deblur ``inp`` (an image, a folder of images or a sequence) into ``out`` with deblurrer ``method``
    (module docstring). ``model``: a model file for ``learned`` / ``onnx``; ``options``: the deblurrer's options
    (``--set``); ``motion_px`` / ``angle_deg``: a uniform linear blur for the non-blind methods (wins over the
    oracle); ``oracle``: use the input's recorded exposure when it has one; ``fmt``: force a sequence reader."""
    from ..executor import TaskFailure, run_tasks
    from ..io import IMAGE_EXTENSIONS, list_images, write_json_atomic

    t_start = time.perf_counter()
    inp, out = Path(inp).expanduser(), Path(out).expanduser()
    if not inp.exists() and fmt is None and not str(inp).startswith("demo"):
        from ..datasets.registry import open_sequence

        open_sequence(str(inp))  # a named sequence, or the registry's "no such path" error
    if resume and overwrite:
        raise ConfigError("--resume and --overwrite exclude each other")
    if inp.exists() and (_inside(out, inp) or _inside(inp, out)):
        raise ConfigError(f"OUT ({out}) must lie outside IN ({inp}) and not contain it: inputs are never written")
    key, opts = deblurrer_kwargs(method, model, options, device)
    kind = input_kind(inp, fmt) if inp.exists() else "sequence"
    seq = None
    if kind == "sequence":
        from ..datasets import open_sequence

        seq = open_sequence(str(inp), fmt=fmt)
        if len(seq) == 0:
            raise DataMissingError(f"{inp}: the sequence has no frames")
        if seq.root is not None and Path(seq.root).exists() and (_inside(out, Path(seq.root)) or
                                                                 _inside(Path(seq.root), out)):
            raise ConfigError(f"OUT ({out}) must lie outside the sequence folder ({seq.root}) and not contain it: "
                              "inputs are never written")
    if needs_field(key):
        if motion_px is not None:
            fspec = FieldSpec("uniform", float(motion_px), float(angle_deg), n_samples)
        elif oracle and seq is not None and all(has_exposure(f) for f in seq):
            fspec = FieldSpec("oracle", n_samples=n_samples)
        else:
            why = ("the sequence records no exposure start/end poses with depth for every frame" if seq is not None
                   else "images carry no exposure record")
            raise ConfigError(f"deblurrer {key!r} is non-blind and needs a blur field: {why}. Pass --motion-px L "
                              "--angle-deg A (a uniform linear blur in pixels), or deblur a blurbench synthesize "
                              "output (its recorded exposure gives the oracle field), or use a blind method "
                              "(learned, onnx)")
    else:
        fspec = FieldSpec("none")
    cfg_hash = hashlib.sha256(json.dumps({"in": str(inp.resolve()) if inp.exists() else str(inp), "method": key,
                                          "options": opts, "field": dataclasses.asdict(fspec), "fmt": fmt},
                                         sort_keys=True, default=str).encode()).hexdigest()[:16]
    res = DeblurResult(out, kind, key, {k: v for k, v in opts.items()}, fspec.describe())
    jobs: dict[str, dict[str, Any]] = {}
    base = {"method": key, "options": opts, "field": dataclasses.asdict(fspec)}
    writer = None
    if kind == "image":
        dst = out if out.suffix.lower() in IMAGE_EXTENSIONS else out / inp.name
        if dst.exists() and not (overwrite or resume):
            raise ConfigError(f"{dst} exists; pass --overwrite to replace it, or choose another OUT")
        if not (resume and dst.exists()):
            jobs[str(inp)] = {**base, "src": str(inp), "dst": str(dst)}
        else:
            res.skipped += 1
    elif kind == "folder":
        _prepare_out_dir(out, cfg_hash, resume, overwrite)
        for p in list_images(inp):
            dst = out / p.name
            if resume and dst.is_file():
                res.skipped += 1
                continue
            jobs[str(p)] = {**base, "src": str(p), "dst": str(dst)}
    else:
        _prepare_out_dir(out, cfg_hash, resume, overwrite)
        root = Path(seq.root).resolve() if seq.root is not None and Path(seq.root).is_dir() else None
        files = [f.rgb_path for f in seq]
        copy = root is not None and all(p is not None and _inside(Path(p), root) for p in files)
        res.layout = "copy" if copy else "tum"
        subframes = manifest_subframes(root)
        token = json.dumps(seq.open_spec, sort_keys=True, default=str) if seq.open_spec else None
        if token is None:
            token = f"local:{id(seq)}"
        _SEQ_CACHE[token] = seq  # this process (local executor); worker processes reopen it from open_spec
        if token.startswith("local:") and (workers > 1 or executor not in (None, "local") or scheduler):
            raise ConfigError("this sequence was not opened by open_sequence (no open_spec): use the local executor")
        if copy:
            _copy_layout(root, out, {Path(p).resolve() for p in files})
        else:
            from ..datasets.tum import TumWriter

            writer = TumWriter(out, seq.intrinsics)
        for f in seq:
            if copy:
                dst = out / Path(f.rgb_path).resolve().relative_to(root)
            else:
                dst = out / "rgb" / f"{TumWriter.file_stem(f.timestamp_s)}.png"
            label = str(f.rgb_path or f"{seq.name} frame {f.index} ({f.name})")
            if resume and dst.is_file():
                res.skipped += 1
            else:
                jobs[label] = {**base, "seq": token, "index": f.index, "dst": str(dst),
                               "n_samples": subframes.get(round(f.timestamp_s, 6))}
    if not jobs and not res.skipped:
        raise DataMissingError(f"no images found in {inp}")
    times = []
    if len(jobs) <= 1 and executor is None and not scheduler:
        executor = "local"
    for label, r in run_tasks(deblur_task, {k: (j,) for k, j in jobs.items()}, executor=executor, workers=workers,
                              scheduler=scheduler, progress=progress, desc=f"deblur ({key})", unit="image"):
        if isinstance(r, TaskFailure):
            res.failed.append((str(label), str(r)))
            log.warning("deblur: %s failed: %s", label, r)
        else:
            res.written += 1
            times.append(r["seconds"])
    if writer is not None:
        for f in seq:
            writer.add(f.timestamp_s, None, f.depth_m(), f.T_wc, write_pixels=True)
        writer.finalize(header=f"blurbench deblur ({key}) of {seq.format} sequence {seq.name}")
    res.seconds_per_image = float(np.median(times)) if times else None
    res.seconds = time.perf_counter() - t_start
    if kind != "image":
        write_json_atomic(out / REPORT_FILE, {"tool": "blurbench deblur", "input": str(inp), **res.to_dict(),
                                              "note": "colour: deblurred in linear light, written as 8-bit sRGB"
                                              + ("; every other file of the input copied unchanged"
                                                 if res.layout == "copy" else "")})
    return res

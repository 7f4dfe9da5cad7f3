"""The learned deblurrer's training data: graded blurry / sharp pairs made by blurbench's own synthesis from the
TRAINING frames only, with three targets per pair, and the data manifest that proves where they came from.

Sources and the held-out rule (checked by :func:`check_plan` before synthesis and by :func:`check_manifest` on what
was used):

- 7-Scenes ``redkitchen`` (re-projection sub-frames: real frames warped with real depth to the sub-frame poses):
  frames in :data:`SEVENSCENES_RANGES` only, ``[0, 120)`` and ``[440, 500)``. Frames 120–439 are held out: the
  SLAM kitchen suite runs on 130–439, the deblur benchmark judges there, and the ground truth jumps at 121–122.
  Each range is its own sub-sequence, so re-projection never reaches into the held-out frames.
- the demo scene (exact sub-frames, 320×240, the whole path at 30 Hz: :data:`DEMO_PATH_FRAMES` frames): frames
  :data:`DEMO_RANGE` ``[0, 400)`` only; ``[400, 642)`` (which holds the last third, the benchmark's default) is
  held out.

Validation is a part of those ranges by index (:data:`SEVENSCENES_VAL`, :data:`DEMO_VAL`), synthesized from its own
sub-sequence; no frame is both trained and validated on.

Blur: graded (:func:`blurbench.synth.pipeline.pair_grade`) blur-path lengths :data:`AMOUNTS_PX` at 320×240 — for
7-Scenes (640×480) twice that, the pairs being shrunk to 320×240 when loaded — for types motion, motion, mixed
(motion + thin-lens defocus, f-number solved), 17 sub-frames, and Poisson–Gaussian noise on the blurred image only
(at 640×480 scaled so that it is the 320×240 noise after the 2×2 shrink). The exposure is centred
``u × 0.5`` frame intervals off the captured frame (``mid_offset``), so that the nearest captured frame differs from
the mid-exposure latent.

Targets (written by ``synthesize``, ``pair_targets``): ``mid`` = ``sharp/`` (the mid-exposure latent: the paper's
constraint), ``random`` = ``random/`` (one sub-frame of the exposure, drawn per pair), ``nearest`` = ``nearest/``
(the captured frame nearest to mid-exposure: the real 7-Scenes frame, the demo's exact render at that 30 Hz
instant).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from .. import __version__
from ..errors import ConfigError
from .data import SEVENSCENES, PairSet, blurbench_commit, files_digest

log = logging.getLogger(__name__)

SEVENSCENES_RANGES = ((0, 120), (440, 500))
"""7-Scenes frames ``[start, stop)`` the deblurrer may train and validate on."""
SEVENSCENES_HELDOUT = (120, 440)
"""7-Scenes frames ``[start, stop)`` never used (the SLAM kitchen suite's 130–439, the deblur benchmark's)."""
SEVENSCENES_VAL = (100, 120)
"""The 7-Scenes frames (inside :data:`SEVENSCENES_RANGES`) that validate."""
DEMO_PATH_FRAMES = 642
"""Frames of the demo's whole path at 30 Hz (``open_sequence("demo", num_frames=None)``)."""
DEMO_RANGE = (0, 400)
"""Demo frames ``[start, stop)`` the deblurrer may train and validate on (the rest, ``[400, 642)``, is held out)."""
DEMO_VAL = (340, 400)
"""The demo frames (inside :data:`DEMO_RANGE`) that validate."""
DEMO_SIZE = (320, 240)
AMOUNTS_PX = (1.0, 2.0, 4.0, 8.0, 12.0, 16.0)
"""Graded blur-path lengths, pixels at 320×240 (mixed pairs: half motion, half defocus radius)."""
TYPES = ("motion", "motion", "mixed")
"""Blur types cycled with the amounts (two motion pairs for one mixed)."""
TARGETS = ("mid", "random", "nearest")
"""``--target`` choices; the folder each reads: ``sharp/``, ``random/``, ``nearest/``."""
TARGET_FOLDER = {"mid": "sharp", "random": "random", "nearest": "nearest"}
SUBFRAMES = 17
FOCAL_LENGTH_MM = 25.0
MID_OFFSET = 0.5
"""Mid-exposure off the captured frame by up to this many frame intervals."""
NOISE_GAIN = 1.0 / 4000.0
"""Poisson gain of the blurred image's noise at 320×240 (full scale / full-well electrons)."""
NOISE_READ = 0.002
"""Read-noise standard deviation at 320×240 (full-scale units)."""
WORK_SIZE = (320, 240)
"""Size (w, h) every pair is used at."""


@dataclass
class DeblurData:
    """What the training set is made of (every field recorded in the manifest).

    shared: the shared data root (holding :data:`SEVENSCENES`); stride: every stride-th 7-Scenes frame becomes a
    pair; demo: also the demo scene (every ``demo_stride``-th frame of :data:`DEMO_RANGE`); max_pairs: cap per set
    (small runs); seed: synthesis seed (each set adds its own offset); workers: synthesis processes;
    sevenscenes_ranges / demo_range / sevenscenes_val / demo_val: the frames (checked against the module's rule)."""

    shared: str | Path
    stride: int = 2
    demo: bool = True
    demo_stride: int = 8
    max_pairs: int | None = None
    amounts_px: tuple[float, ...] = AMOUNTS_PX
    types: tuple[str, ...] = TYPES
    seed: int = 0
    workers: int = 1
    sevenscenes_ranges: tuple[tuple[int, int], ...] = SEVENSCENES_RANGES
    sevenscenes_val: tuple[int, int] = SEVENSCENES_VAL
    demo_range: tuple[int, int] = DEMO_RANGE
    demo_val: tuple[int, int] = DEMO_VAL


def _cut(rng: tuple[int, int], val: tuple[int, int]) -> list[tuple[str, tuple[int, int]]]:
    """``rng`` split around the validation frames ``val`` (which may lie inside it or not at all)."""
    a, b = rng
    lo, hi = max(a, val[0]), min(b, val[1])
    if lo >= hi:
        return [("train", rng)]
    return [(s, r) for s, r in (("train", (a, lo)), ("val", (lo, hi)), ("train", (hi, b))) if r[1] > r[0]]


def plan(data: DeblurData) -> list[PairSet]:
    """The sets :func:`build` synthesizes (checked by :func:`check_plan`)."""
    sets: list[PairSet] = []
    for k, rng in enumerate(data.sevenscenes_ranges):
        for split, r in _cut(tuple(rng), tuple(data.sevenscenes_val)):
            sets.append(PairSet(f"7scenes-{r[0]:03d}-{r[1]:03d}-{split}", split, SEVENSCENES, r, data.stride,
                                data.seed * 10 + len(sets), 1.0, 2.0))
    if data.demo:
        for split, r in _cut(tuple(data.demo_range), tuple(data.demo_val)):
            sets.append(PairSet(f"demo-{r[0]:03d}-{r[1]:03d}-{split}", split, "demo", r, data.demo_stride,
                                data.seed * 10 + len(sets), 0.8, 1.0))
    check_plan(sets)
    return sets


def _inside(frames: tuple[int, int], ranges) -> bool:
    a, b = frames
    return a < b and any(lo <= a and b <= hi for lo, hi in ranges)


def check_plan(sets: list[PairSet]) -> None:
    """:class:`ConfigError` when a set would read a 7-Scenes frame outside :data:`SEVENSCENES_RANGES` (frames
    120–439 are held out), a demo frame outside :data:`DEMO_RANGE`, another source, or when a frame would be in a
    training and a validation set."""
    for s in sets:
        if s.source == SEVENSCENES:
            if not _inside(s.frames, SEVENSCENES_RANGES):
                raise ConfigError(f"deblur training set {s.name}: 7-Scenes frames [{s.frames[0]}, {s.frames[1]}) leave "
                                  f"the training ranges {_ranges(SEVENSCENES_RANGES)} (frames "
                                  f"{SEVENSCENES_HELDOUT[0]}-{SEVENSCENES_HELDOUT[1] - 1} are held out)")
        elif s.source == "demo":
            if not _inside(s.frames, (DEMO_RANGE,)):
                raise ConfigError(f"deblur training set {s.name}: demo frames [{s.frames[0]}, {s.frames[1]}) leave "
                                  f"the training range {_ranges((DEMO_RANGE,))} (demo frames {DEMO_RANGE[1]}-"
                                  f"{DEMO_PATH_FRAMES - 1} are held out)")
        else:
            raise ConfigError(f"deblur training set {s.name}: unknown source {s.source!r} (7-Scenes or demo)")
        if s.split not in ("train", "val"):
            raise ConfigError(f"deblur training set {s.name}: split {s.split!r} is not train or val")
    for a in sets:
        for b in sets:
            if a.split == "train" and b.split == "val" and a.source == b.source and \
                    max(a.frames[0], b.frames[0]) < min(a.frames[1], b.frames[1]):
                raise ConfigError(f"deblur training sets {a.name} and {b.name} share {a.source} frames: a frame "
                                  "either trains or validates")


def _ranges(rs) -> str:
    return ", ".join(f"[{a}, {b})" for a, b in rs)


def synth_config(s: PairSet, data: DeblurData):
    """The :class:`~blurbench.synth.SynthConfig` of one set (amounts and noise scaled to the source's pixels)."""
    from ..synth import SynthConfig

    return SynthConfig(pairs=True, pair_types=tuple(data.types),
                       pair_amounts=tuple(float(a) * s.scale for a in data.amounts_px), subframes=SUBFRAMES,
                       stride=s.stride, max_frames=data.max_pairs, focal_length_mm=FOCAL_LENGTH_MM, focus_m=s.focus_m,
                       noise=True, noise_gain=NOISE_GAIN * s.scale ** 2, noise_read=NOISE_READ * s.scale,
                       seed=s.seed, workers=data.workers, preview=False, pair_targets=("random", "nearest"),
                       mid_offset=MID_OFFSET, max_coc_radius_px=24.0 * s.scale)


def open_source(s: PairSet, shared: str | Path):
    """The sub-sequence of one set (7-Scenes under ``shared``, or the demo path at 320×240)."""
    from .data import open_source as _open

    return _open(s.source, s.frames, shared, demo_frames=DEMO_PATH_FRAMES, demo_size=DEMO_SIZE)


def build(data: DeblurData, work: str | Path, progress: bool = True) -> dict[str, Any]:
    """Synthesize every set of :func:`plan` into ``work/<set>/`` (resumable: finished pairs are kept) and return the
    data manifest: the sets (source, frame range, stride, seed, pair count, the frames used as pairs and as nearest
    targets, SHA-256 of the input frames and of the output files), the held-out rule, blurbench's version and
    commit."""
    from ..synth import synthesize

    work = Path(work)
    out_sets = []
    for s in plan(data):
        seq = open_source(s, data.shared)
        log.info("deblur training data: %s (%s frames [%d, %d), stride %d)", s.name, s.source, *s.frames, s.stride)
        res = synthesize(seq, synth_config(s, data), work / s.name, resume=True, progress=progress)
        recs = res.manifest["frames"]
        inputs = [Path(p) for f in seq for p in (f.rgb_path, f.depth_path) if p is not None]
        in_digest = files_digest(inputs)[0] if inputs else ""
        folder = work / s.name
        outputs = sorted(p for sub in ("sharp", "blur", "random", "nearest") for p in (folder / sub).iterdir())
        out_digest, out_rows = files_digest(outputs + [folder / "pairs.csv"], folder)
        out_sets.append({**asdict(s), "frames": list(s.frames), "pairs": len(recs), "folder": s.name,
                         "pair_frames": sorted({int(s.frames[0] + r["index"]) for r in recs}),
                         "nearest_frames": sorted({int(s.frames[0] + r["nearest_index"]) for r in recs}),
                         "inputs_read": list(s.frames), "inputs_sha256": in_digest, "inputs": len(inputs),
                         "files_sha256": out_digest, "files": len(out_rows), "file_sha256": out_rows})
    d = asdict(data)
    d.pop("shared")
    manifest = {"tool": "blurbench train deblur", "blurbench": __version__, "commit": blurbench_commit(),
                "data": _lists(d), "sets": out_sets,
                "held_out": {SEVENSCENES: list(SEVENSCENES_HELDOUT), "demo": [DEMO_RANGE[1], DEMO_PATH_FRAMES],
                             "rule": f"7-Scenes frames only in {_ranges(SEVENSCENES_RANGES)}; demo frames only in "
                                     f"{_ranges((DEMO_RANGE,))} of the {DEMO_PATH_FRAMES}-frame 30 Hz path"},
                "recipe": {"subframes": SUBFRAMES, "focal_length_mm": FOCAL_LENGTH_MM, "mid_offset": MID_OFFSET,
                           "noise": {"gain": NOISE_GAIN, "read": NOISE_READ, "at": list(WORK_SIZE),
                                     "sides": "blurred input only"},
                           "work_size": list(WORK_SIZE), "targets": dict(TARGET_FOLDER),
                           "synthesis": "blurbench synthesize --pairs (graded amounts x types, noise on the blurry "
                                        "image, --pair-targets random,nearest, --mid-offset 0.5)"}}
    check_manifest(manifest)
    return manifest


def _lists(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _lists(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_lists(x) for x in v]
    return v


def check_manifest(manifest: dict[str, Any]) -> None:
    """:class:`ConfigError` when a manifest's sets break the rule of :func:`check_plan`, or when the frames they
    actually used (pairs, nearest targets, inputs read) leave their set's range."""
    sets = [PairSet(s["name"], s["split"], s["source"], tuple(s["frames"]), s["stride"], s["seed"], s["focus_m"],
                    s["scale"]) for s in manifest["sets"]]
    check_plan(sets)
    for s in manifest["sets"]:
        a, b = s["frames"]
        used = list(s["pair_frames"]) + list(s.get("nearest_frames", []))
        ra, rb = s["inputs_read"]
        bad = [i for i in used if not a <= i < b] + ([ra, rb] if (ra, rb) != (a, b) else [])
        if bad:
            raise ConfigError(f"deblur training set {s['name']} used {s['source']} frames {bad[:10]} outside its range "
                              f"[{a}, {b})")

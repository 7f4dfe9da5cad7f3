"""The learned detector's training data: graded pairs made by blurbench's own synthesis from the TRAINING sources
only, and the data manifest that proves it.

Training sources: the 7-Scenes ``redkitchen`` frames in :data:`TRAIN_FRAMES` (the first 60 %) and the embedded demo
scene. Each source's frame range is split in two contiguous parts: the first ``1 − val_fraction`` trains, the rest
validates (no frame feeds both: each part is synthesized from its own sub-sequence, so re-projection never reaches
into the other part, nor beyond the range). Pairs are graded as the study makes them (``reports/study.sh``):
motion / defocus / mixed, :data:`AMOUNTS` pixels, the four sensor conditions, 17 sub-frames, a 25 mm lens.

Never used (:data:`HELD_OUT`, checked by :func:`check_plan`): the 7-Scenes frames outside the range
(:data:`HELDOUT_FRAMES`), the GoPro pair, Levin's benchmark and real photographs, the GoPro blurry examples and the
labelled TUM frames; they are what :mod:`blurbench.learn.evaluate` judges the model on.
"""

from __future__ import annotations

import hashlib
import logging
import subprocess
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from .. import __version__
from ..errors import ConfigError, DataMissingError

log = logging.getLogger(__name__)

SEVENSCENES = "7scenes_redkitchen"
"""The 7-Scenes folder under the shared data root."""
TRAIN_FRAMES = (0, 300)
"""7-Scenes frames ``[start, stop)`` the detector may train on (the first 60 % of the 500)."""
HELDOUT_FRAMES = (300, 500)
"""7-Scenes frames ``[start, stop)`` kept for judging the model (never trained or validated on)."""
HELD_OUT = ("gopro_pairs", "levin09_camera_shake", "gopro_blurry_examples", "tum_fr3_office_rgb17",
            "i2slam_sharp_frames")
"""Shared-data folders the training never reads."""
AMOUNTS = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
"""Graded blur amounts, pixels (blur-path length for motion, mean circle-of-confusion radius for defocus)."""
TYPES = ("motion", "defocus", "mixed")
CONDITIONS = ("clean", "noise", "jpeg", "noise+jpeg")
SUBFRAMES = 17
FOCAL_LENGTH_MM = 25.0


@dataclass
class TrainData:
    """What the training set is made of (every field recorded in the manifest).

    shared: the shared data root (holding :data:`SEVENSCENES`); frames: 7-Scenes ``[start, stop)``; stride: every
    stride-th frame of it becomes a pair; val_fraction: the last part of each range that validates; demo: also the
    demo scene (``demo_frames`` rendered at ``demo_size`` (w, h), every ``demo_stride``-th a pair); max_pairs: cap
    per set (small runs); seed: synthesis seed (each set adds its own offset); workers: synthesis processes."""

    shared: str | Path
    frames: tuple[int, int] = TRAIN_FRAMES
    stride: int = 1
    val_fraction: float = 0.15
    demo: bool = True
    demo_frames: int = 300
    demo_stride: int = 4
    demo_size: tuple[int, int] = (320, 240)
    max_pairs: int | None = None
    amounts: tuple[float, ...] = AMOUNTS
    types: tuple[str, ...] = TYPES
    conditions: tuple[str, ...] = CONDITIONS
    seed: int = 0
    workers: int = 1


@dataclass(frozen=True)
class PairSet:
    """One synthesized set: ``name`` (folder), ``split`` (train | val), ``source`` (7-Scenes folder or ``demo``),
    ``frames`` ``[start, stop)`` of the source, ``stride``, ``seed``, ``focus_m``, ``scale`` (source pixels per
    pixel of the size the set is used at: 1 for the detector; the deblurrer shrinks 7-Scenes by 2)."""

    name: str
    split: str
    source: str
    frames: tuple[int, int]
    stride: int
    seed: int
    focus_m: float
    scale: float = 1.0


def _split(lo: int, hi: int, val_fraction: float) -> tuple[tuple[int, int], tuple[int, int]]:
    cut = hi - max(1, int(round((hi - lo) * val_fraction))) if val_fraction > 0 else hi
    if cut <= lo:
        raise ConfigError(f"frames [{lo}, {hi}) are too few to split off a validation part of {val_fraction:g}")
    return (lo, cut), (cut, hi)


def plan(data: TrainData) -> list[PairSet]:
    """The sets :func:`build` synthesizes, checked by :func:`check_plan`."""
    lo, hi = data.frames
    sets = []
    for split, rng, off in zip(("train", "val"), _split(lo, hi, data.val_fraction), (0, 1)):
        if rng[1] > rng[0]:
            sets.append(PairSet(f"7scenes-{split}", split, SEVENSCENES, rng, data.stride, data.seed * 10 + off, 1.0))
    if data.demo:
        for split, rng, off in zip(("train", "val"), _split(0, data.demo_frames, data.val_fraction), (2, 3)):
            if rng[1] > rng[0]:
                sets.append(PairSet(f"demo-{split}", split, "demo", rng, data.demo_stride, data.seed * 10 + off, 0.8))
    check_plan(sets)
    return sets


def check_plan(sets: list[PairSet]) -> None:
    """:class:`ConfigError` when a set would read a held-out source or a 7-Scenes frame outside
    :data:`TRAIN_FRAMES`."""
    for s in sets:
        if Path(s.source).name in HELD_OUT:
            raise ConfigError(f"training set {s.name}: {s.source} is a held-out source (never trained on: "
                              f"{', '.join(HELD_OUT)})")
        if s.source == SEVENSCENES:
            a, b = s.frames
            if a < TRAIN_FRAMES[0] or b > TRAIN_FRAMES[1] or a >= b:
                raise ConfigError(f"training set {s.name}: 7-Scenes frames [{a}, {b}) leave the training range "
                                  f"[{TRAIN_FRAMES[0]}, {TRAIN_FRAMES[1]}) (frames {HELDOUT_FRAMES[0]}-"
                                  f"{HELDOUT_FRAMES[1] - 1} are held out)")
        elif s.source != "demo":
            raise ConfigError(f"training set {s.name}: unknown source {s.source!r} (7-Scenes or demo)")


def open_source(source: str, frames: tuple[int, int], shared: str | Path, demo_frames: int = 300,
                demo_size: tuple[int, int] = (320, 240)):
    """The sub-sequence ``frames`` of a source (7-Scenes under ``shared``, or the demo scene)."""
    from ..datasets import open_sequence

    if source == "demo":
        seq = open_sequence("demo", width=demo_size[0], height=demo_size[1], num_frames=demo_frames)
    else:
        root = Path(shared) / source
        if not root.is_dir():
            raise DataMissingError(f"training source {root} not found", hint="give --shared-data DIR, the folder "
                                   f"that holds {source}/ (the repository's ../shared/data)")
        seq = open_sequence(root)
    if frames[1] > len(seq):
        raise ConfigError(f"{source} has {len(seq)} frames; frames [{frames[0]}, {frames[1]}) asked for")
    return seq.subset(frames[0], frames[1])


def files_digest(paths: list[Path], root: Path | None = None) -> tuple[str, list[list[str]]]:
    """``(SHA-256 over the sorted (name, file SHA-256) lines, [[name, sha256], ...])`` of files."""
    rows = []
    for p in paths:
        name = str(p.relative_to(root)) if root is not None else str(p)
        rows.append([name, hashlib.sha256(Path(p).read_bytes()).hexdigest()])
    rows.sort()
    h = hashlib.sha256("".join(f"{n}  {d}\n" for n, d in rows).encode()).hexdigest()
    return h, rows


def manifest_digest(manifest: dict[str, Any]) -> str:
    """SHA-256 of what defines a training set (the sets, their file digests, the data settings): the ``data_key``
    a checkpoint must match and the ``digest`` a sidecar records (the detector's and the deblurrer's manifests)."""
    import json

    key = {"data": manifest["data"], "sets": [{k: s[k] for k in ("name", "source", "frames", "stride", "seed",
                                                                 "pairs", "files_sha256")} for s in manifest["sets"]]}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()


def blurbench_commit() -> str:
    """The checkout's ``git`` commit (``+dirty`` with local changes), or ``unknown`` outside a checkout."""
    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=20).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def build(data: TrainData, work: str | Path, progress: bool = True) -> dict[str, Any]:
    """Synthesize every set of :func:`plan` into ``work/<set>/`` (resumable: finished pairs are kept) and return the
    data manifest: the sets (source, frame range, stride, seed, pair count, amounts, types, conditions, SHA-256 of
    the input frames and of the output files), the held-out list, blurbench's version and commit."""
    from ..synth import SynthConfig, synthesize

    work = Path(work)
    sets = plan(data)
    out_sets = []
    for s in sets:
        seq = open_source(s.source, s.frames, data.shared, data.demo_frames, data.demo_size)
        cfg = SynthConfig(pairs=True, pair_types=tuple(data.types), pair_amounts=tuple(data.amounts),
                          pair_conditions=tuple(data.conditions), subframes=SUBFRAMES, stride=s.stride,
                          max_frames=data.max_pairs, focal_length_mm=FOCAL_LENGTH_MM, focus_m=s.focus_m, seed=s.seed,
                          workers=data.workers, preview=False)
        log.info("training data: %s (%s frames [%d, %d), stride %d)", s.name, s.source, *s.frames, s.stride)
        res = synthesize(seq, cfg, work / s.name, resume=True, progress=progress)
        recs = res.manifest["frames"]
        # every frame of the sub-sequence may feed a pair (re-projected sub-frames), so all of them are hashed
        inputs = [Path(p) for f in seq for p in (f.rgb_path, f.depth_path) if p is not None]
        in_digest, _ = files_digest(inputs) if inputs else ("", [])
        folder = work / s.name
        outputs = sorted(p for p in (folder / "sharp").iterdir()) + sorted(p for p in (folder / "blur").iterdir())
        out_digest, out_rows = files_digest(outputs + [folder / "pairs.csv"], folder)
        out_sets.append({**asdict(s), "frames": list(s.frames), "pairs": len(recs), "folder": s.name,
                         "pair_frames": sorted({int(s.frames[0] + r["index"]) for r in recs}),
                         "inputs_read": list(s.frames), "inputs_sha256": in_digest, "inputs": len(inputs),
                         "files_sha256": out_digest, "files": len(out_rows), "file_sha256": out_rows})
    manifest = {"tool": "blurbench train detector", "blurbench": __version__, "commit": blurbench_commit(),
                "data": {**{k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(data).items()
                            if k != "shared"}},
                "sets": out_sets, "held_out": {"sources": list(HELD_OUT), SEVENSCENES: list(HELDOUT_FRAMES)},
                "recipe": {"subframes": SUBFRAMES, "focal_length_mm": FOCAL_LENGTH_MM,
                           "synthesis": "blurbench synthesize --pairs (graded: amount x type x condition cycled)"}}
    check_manifest(manifest)
    return manifest


def check_manifest(manifest: dict[str, Any]) -> None:
    """:class:`ConfigError` when a manifest lists a held-out source or a 7-Scenes frame outside the training
    range (the same rule as :func:`check_plan`, on what was actually used)."""
    for s in manifest["sets"]:
        check_plan([PairSet(s["name"], s["split"], s["source"], tuple(s["frames"]), s["stride"], s["seed"],
                            s["focus_m"])])
        if s["source"] == SEVENSCENES:
            a, b = s["inputs_read"]
            bad = [i for i in s["pair_frames"] if not a <= i < b] + ([a, b] if a < TRAIN_FRAMES[0] or
                                                                       b > TRAIN_FRAMES[1] else [])
            if bad:
                raise ConfigError(f"training set {s['name']} used held-out 7-Scenes frames {bad[:10]}")

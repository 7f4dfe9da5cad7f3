"""Judging the learned detector on held-out sources only (``blurbench train detector --evaluate``).

Held-out sources (none of them trained or validated on, :data:`blurbench.learn.data.HELD_OUT`): graded pairs
synthesized from the 7-Scenes frames :data:`~blurbench.learn.data.HELDOUT_FRAMES` (the same recipe as the training
data, another seed), the GoPro pair, Levin et al.'s camera-shake pairs, the real blurry photographs (GoPro blurry
examples, Levin's real photographs) and the TUM fr3_office frames labelled by the I2-SLAM lists. The learned
metric and a few of the classical panel's best are scored on every image (:func:`blurbench.metrics.scoring.
score_files`); per source and pooled: unpaired AUC and best balanced accuracy (:func:`blurbench.metrics.rank.
detector_study`) and pair accuracy (:func:`blurbench.metrics.study.pair_statistics`). No new statistics here.
"""

from __future__ import annotations

import csv
import io as _io
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DataMissingError
from ..io import write_json_atomic, write_text_atomic
from .data import AMOUNTS, CONDITIONS, FOCAL_LENGTH_MM, HELDOUT_FRAMES, SEVENSCENES, SUBFRAMES, TYPES, open_source

log = logging.getLogger(__name__)

CLASSICAL = ("s3", "jnb", "mlv", "fish_bb", "blur_effect", "cpbd", "lapv")
"""The classical metrics compared by default (the study's best by consistency, and lapv, the common baseline)."""
HELDOUT_SEED = 97
HELDOUT_STRIDE = 2
SEVENSCENES_HELDOUT = f"{SEVENSCENES}[{HELDOUT_FRAMES[0]}:{HELDOUT_FRAMES[1]}]"
"""The source name of the held-out 7-Scenes graded pairs in the tables."""


def heldout_data(shared: str | Path, work: str | Path, stride: int = HELDOUT_STRIDE, max_pairs: int | None = None,
                 workers: int = 1, progress: bool = True, sevenscenes: bool = True):
    """``(pairs, labels)`` of every held-out source (module docstring); the 7-Scenes held-out pairs are
    synthesized into ``work/7scenes-heldout`` (resumable)."""
    from ..metrics.rank import Pair, association_positions, labels_from_frame_lists, load_labels, load_pairs
    from ..synth import SynthConfig, synthesize

    shared, work = Path(shared), Path(work)
    pairs: list[Pair] = []
    if sevenscenes:
        seq = open_source(SEVENSCENES, HELDOUT_FRAMES, shared)
        cfg = SynthConfig(pairs=True, pair_types=TYPES, pair_amounts=AMOUNTS, pair_conditions=CONDITIONS,
                          subframes=SUBFRAMES, stride=stride, max_frames=max_pairs, focal_length_mm=FOCAL_LENGTH_MM,
                          focus_m=1.0, seed=HELDOUT_SEED, workers=workers, preview=False)
        synthesize(seq, cfg, work / "7scenes-heldout", resume=True, progress=progress)
        pairs += [Pair(p.name, p.sharp, p.blur, p.blur_type, p.amount, SEVENSCENES_HELDOUT, p.grade_px, p.condition)
                  for p in load_pairs(work / "7scenes-heldout")]
    for name in ("gopro_pairs", "levin09_camera_shake"):
        if not (shared / name).is_dir():
            raise DataMissingError(f"held-out source {shared / name} not found", hint="give --shared-data DIR")
        pairs += load_pairs(shared / name)
    labels = []
    for spec in ("gopro_blurry_examples/blur_lin", "gopro_blurry_examples/blur_gamma",
                 "levin09_camera_shake/real_blurry_no_reference"):
        labels += load_labels(f"blurry={shared / spec}")
    imgs = sorted((shared / "tum_fr3_office_rgb17" / "rgb").glob("*.png"))
    if imgs:
        pos = association_positions(imgs, shared / "tum_associations" / "fr3_office.txt")
        labels += labels_from_frame_lists(imgs, pos, shared / "i2slam_sharp_frames" / "fr3_office_indices_sharp.txt",
                                          shared / "i2slam_sharp_frames" / "fr3_office_indices.txt", "tum_fr3_office")
    return pairs, labels


def evaluate_detector(shared: str | Path, out: str | Path, work: str | Path, model: str | Path | None = None,
                      classical: tuple[str, ...] | list[str] = CLASSICAL, workers: int = 1, progress: bool = True,
                      max_pairs: int | None = None, sevenscenes: bool = True, cache: str | Path | None = "default"
                      ) -> dict[str, Any]:
    """Score the held-out sources with the learned model (``model``: an exported ``.onnx`` with its sidecar;
    None: the shipped one) and ``classical``; write ``out/heldout.csv``, ``heldout.md`` and ``heldout.json``
    (rows: metric × source, and ``all held-out`` pooled). ``cache``: the score cache (``"default"``: the user's;
    None: none). Returns ``{"rows", "pooled", "model"}``."""
    from ..metrics.deep import register_onnx_file
    from ..metrics.learned import METRIC_NAME, MODEL_FILE, verify_model
    from ..metrics.rank import detector_study, labelled_images
    from ..metrics.registry import REGISTRY
    from ..metrics.scoring import default_cache_path, score_files
    from ..metrics.study import pair_statistics

    model = Path(model) if model is not None else MODEL_FILE
    meta = verify_model(model)
    # the learned metric under a name carrying its file's digest: the score cache (keyed by metric name) can never
    # return another model's scores
    key = f"learned:{meta['sha256'][:16]}"
    if key not in REGISTRY:
        register_onnx_file(model, key, {**meta, "min_size": 32}, reference="evaluation copy")
    out, work = Path(out), Path(work)
    pairs, labels = heldout_data(shared, work, max_pairs=max_pairs, workers=workers, progress=progress,
                                 sevenscenes=sevenscenes)
    images = labelled_images(pairs, labels)
    files = [Path(x.path) for x in images]
    cache = default_cache_path() if cache == "default" else cache
    rows_l = score_files(files, [key], cache=cache, progress=progress, executor="local")  # registered in this process
    rows_c = score_files(files, list(classical), workers=workers, cache=cache, progress=progress) if classical else []
    values: dict[str, dict[str, float]] = {key: {r["image"]: _num(r[key]) for r in rows_l}}
    for m in classical:
        values[m] = {r["image"]: _num(r[m]) for r in rows_c}
    internal = [key, *classical]
    shown = {key: METRIC_NAME}
    study = detector_study(images, values, internal, None)
    by_src = {(r["metric"], r["source"]): r for r in study["by_source"]}
    pooled = {shown.get(r["metric"], r["metric"]): r for r in study["summary"]}
    names = [shown.get(m, m) for m in internal]
    rows = []
    sources = sorted({x.source for x in images})
    for m in internal:
        sign = -1.0 if REGISTRY[m].lower_better else 1.0
        for src in sources + ["all held-out"]:
            sel = [p for p in pairs if p.source == src or src == "all held-out"]
            s = np.array([sign * values[m].get(str(p.sharp), math.nan) for p in sel])
            b = np.array([sign * values[m].get(str(p.blur), math.nan) for p in sel])
            ok = np.isfinite(s) & np.isfinite(b)
            acc = pair_statistics(s[ok], b[ok])["accuracy"] if ok.any() else math.nan
            r = pooled[shown.get(m, m)] if src == "all held-out" else by_src.get((m, src), {})
            rows.append({"metric": shown.get(m, m), "source": src, "sharp": r.get("sharp", r.get("images_sharp", 0)),
                         "blurry": r.get("blurry", r.get("images_blurry", 0)), "pairs": int(ok.sum()),
                         "auc": r.get("auc", math.nan), "max_balanced_accuracy": r.get("max_balanced_accuracy",
                                                                                       math.nan),
                         "pair_accuracy": acc})
    from ..artifacts import environment

    res = {"environment": environment(), "model": str(model), "model_sha256": meta["sha256"], "rows": rows,
           "pooled": {m: {k: pooled[m].get(k) for k in ("auc", "max_balanced_accuracy", "loso_worst",
                                                        "loso_worst_source", "images_undefined")} for m in names},
           "sources": {src: {"images": sum(x.source == src for x in images)} for src in sources},
           "note": "none of these sources was trained or validated on (blurbench.learn.data.HELD_OUT)"}
    out.mkdir(parents=True, exist_ok=True)
    cols = ["metric", "source", "sharp", "blurry", "pairs", "auc", "max_balanced_accuracy", "pair_accuracy"]
    buf = _io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.4f}" if isinstance(v, float) else v) for k, v in r.items()})
    write_text_atomic(out / "heldout.csv", buf.getvalue())
    write_text_atomic(out / "heldout.md", heldout_markdown(rows, names, sources, res))
    write_json_atomic(out / "heldout.json", res)
    return res


def _num(v) -> float:
    return math.nan if v is None else float(v)


def _f(v: Any, fmt: str = ".3f") -> str:
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def heldout_markdown(rows: list[dict[str, Any]], names: list[str], sources: list[str], res: dict[str, Any]) -> str:
    """Three tables (unpaired AUC, best balanced accuracy, pair accuracy %): a row per metric, a column per
    held-out source and the pooled one."""
    cols = sources + ["all held-out"]
    idx = {(r["metric"], r["source"]): r for r in rows}
    lines = ["# Learned detector on held-out sources", "",
             f"Model `{Path(res['model']).name}` (SHA-256 `{res['model_sha256'][:16]}…`). None of these sources was "
             "trained or validated on. Images per source: " +
             ", ".join(f"{s} {v['images']}" for s, v in res["sources"].items()) + ".", ""]
    for key, title, fmt in (("auc", "Unpaired AUC (sharp vs blurry images)", ".3f"),
                            ("max_balanced_accuracy", "Best balanced accuracy (each source's own threshold)", ".3f"),
                            ("pair_accuracy", "Pair accuracy (%: sharp scored above its blurred partner)", ".1f")):
        lines += [f"## {title}", "", "| metric | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
        for m in names:
            lines.append(f"| {m} | " + " | ".join(_f(idx.get((m, c), {}).get(key), fmt) for c in cols) + " |")
        lines.append("")
    lines += ["Pooled threshold transfer (leave one source out, the worst source's balanced accuracy): " +
              ", ".join(f"{m} {_f(res['pooled'][m].get('loso_worst'))} ({res['pooled'][m].get('loso_worst_source')})"
                        for m in names), ""]
    return "\n".join(lines)

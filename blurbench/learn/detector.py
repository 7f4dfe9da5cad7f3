"""``blurbench train detector`` end to end: training data (:mod:`.data`), training (:mod:`.train`), export and
sidecar (:mod:`.export`), optionally shipping into the package and judging on held-out sources
(:mod:`.evaluate`).

Outputs (``out/``): ``data/`` (the synthesized pair sets), ``data_manifest.json`` (sources, frame ranges, amounts,
counts, seeds, SHA-256 of inputs and outputs, per-file digests, commit), ``checkpoint.pt``, ``curves.png`` (loss
and validation figures per step), ``detector_cnn.onnx`` + ``detector_cnn.json`` (the sidecar: name, input,
polarity, training manifest summary, configuration, validation figures, timing, SHA-256), ``training.json``
(history and validation rows), and with ``evaluate``: ``heldout.csv`` / ``.md`` / ``.json``.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from ..io import write_json_atomic
from .data import TrainData, build, check_manifest, manifest_digest, plan
from .loop import jsonable as _jsonable, training_record
from .train import TrainConfig, load_pair_arrays, plot_curves, train_on_pairs

log = logging.getLogger(__name__)


def train_detector(data: TrainData, cfg: TrainConfig, out: str | Path, resume: bool = False, progress: bool = True,
                   ship: bool = False, evaluate: bool = False, eval_workers: int | None = None) -> dict[str, Any]:
    """Build the training data, train, export ``out/detector_cnn.onnx`` + sidecar, and optionally ``ship`` it into
    the package and ``evaluate`` it on the held-out sources. Returns a summary dict (paths, figures)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    manifest = build(data, out / "data", progress=progress)
    digest = manifest_digest(manifest)
    manifest["digest"] = digest
    write_json_atomic(out / "data_manifest.json", manifest)
    sets = {s.name: s for s in plan(data)}
    train, val = [], []
    for s in manifest["sets"]:
        arrays = load_pair_arrays(out / "data" / s["folder"], source=f"{s['source']}:{s['split']}")
        (train if sets[s["name"]].split == "train" else val).extend(arrays)
    log.info("training on %d pairs, validating on %d", len(train), len(val))
    res = train_on_pairs(train, val, cfg, out, resume=resume, progress=progress, data_key=digest)
    plot_curves(res, out / "curves.png")
    info = training_record(manifest, res, {"train": len(train), "val": len(val)}, "blurbench train detector")
    check_images = [p.sharp for p in val[:2]] + [p.blur for p in val[:2]]
    from .export import export_model, ship_model

    onnx_path, meta = export_model(res.model, out, check_images, info)
    write_json_atomic(out / "training.json", {"history": res.history, "validation": [_jsonable(v)
                                                                                      for v in res.validation]})
    summary: dict[str, Any] = {"out": str(out), "onnx": str(onnx_path), "sha256": meta["sha256"],
                               "parameters": meta["architecture"]["parameters"], "steps": res.steps,
                               "stopped": res.stopped, "seconds": res.seconds, "validation": _jsonable(res.best),
                               "timing": meta["timing_onnxruntime"], "pairs": {"train": len(train), "val": len(val)}}
    if ship:
        summary["shipped"] = str(ship_model(onnx_path))
    if evaluate:
        from .evaluate import evaluate_detector

        ev = evaluate_detector(data.shared, out, out / "heldout-data", model=onnx_path,
                               workers=eval_workers or data.workers, progress=progress)
        summary["heldout"] = ev["pooled"]
    return summary


__all__ = ["train_detector", "manifest_digest", "check_manifest", "TrainData", "TrainConfig"]

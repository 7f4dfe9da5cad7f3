"""The learned detector as a file: ONNX export checked against torch, the sidecar JSON, onnxruntime timing and
shipping into the package (``blurbench/data/models/``, where :mod:`blurbench.metrics.learned` registers it)."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np

from ..io import atomic_path, write_json_atomic

MODEL_NAME = "detector_cnn"
"""File stem of the exported model (``<out>/detector_cnn.onnx`` + ``.json``)."""
ONNX_TOLERANCE = 1e-4
"""Largest |onnxruntime − torch| score difference an export may show on its check images."""
TIMING_SIZE = (320, 240)
"""Frame size (width, height) the sidecar's timing is measured at."""
TIMING_CALLS = 20


def onnx_vs_torch(model, onnx_path: str | Path, images: list[np.ndarray]) -> float:
    """Largest absolute difference between torch's and onnxruntime's scores over ``[H, W, 3] uint8`` images."""
    from ..metrics.learned import open_session
    from .train import score_images

    sess = open_session(onnx_path, verify=False)
    t = score_images(model, images, "cpu")
    o = np.array([float(sess.run(None, {"image": np.ascontiguousarray(im.transpose(2, 0, 1))[None]
                                        .astype(np.float32) / np.float32(255.0)})[0].reshape(-1)[0])
                  for im in images])
    return float(np.max(np.abs(o - t)))


def time_onnx(onnx_path: str | Path, threads: int, size: tuple[int, int] = TIMING_SIZE, calls: int = TIMING_CALLS
              ) -> float:
    """Median milliseconds of ``calls`` onnxruntime runs on one ``size`` (w, h) frame with ``threads`` intra-op
    threads (after two untimed warm-up runs)."""
    from ..metrics.learned import open_session

    from .loop import time_session

    return time_session(open_session(onnx_path, threads=threads, verify=False), "image", size, calls)


def export_model(model, out_dir: str | Path, check_images: list[np.ndarray], info: dict[str, Any],
                 name: str = MODEL_NAME) -> tuple[Path, dict[str, Any]]:
    """Write ``out_dir/<name>.onnx`` and its sidecar ``<name>.json``; the ONNX scores must equal torch's on
    ``check_images`` within :data:`ONNX_TOLERANCE` (else :class:`DataFormatError`). ``info``: what the sidecar
    records besides the fixed keys (training manifest, configuration, validation figures)."""
    from ..metrics.deep import file_sha256
    from ..metrics.learned import INPUT_NORMALISATION, MIN_SIZE
    from .model import CHANNELS, export_onnx, parameter_count

    out = Path(out_dir)
    path = out / f"{name}.onnx"
    from ..metrics.learned import open_session
    from .loop import export_checked, onnx_timing

    diff = export_checked(model, path, export_onnx, lambda m, p: onnx_vs_torch(m, p, check_images), ONNX_TOLERANCE,
                          "scores")

    timing = onnx_timing(lambda n: open_session(path, threads=n, verify=False), "image", TIMING_SIZE, TIMING_CALLS)
    meta = {"name": name, "metric": "learned_cnn", "lower_better": False, "size": None, "colour": "srgb",
            "range": [None, None], "min_size": MIN_SIZE,
            "polarity": "higher = sharper (a logit: > 0 the network calls the image sharp)",
            "input": INPUT_NORMALISATION,
            "architecture": {"class": "blurbench.learn.model.SharpnessNet", "channels": list(CHANNELS),
                             "parameters": parameter_count(model)},
            "citation": "blurbench learned detector (trained here: blurbench train detector)",
            "onnx_vs_torch_max_abs": diff, "timing_onnxruntime": timing, **info,
            "sha256": file_sha256(path)}
    write_json_atomic(out / f"{name}.json", meta)
    return path, meta


def ship_model(onnx_path: str | Path, dest_dir: str | Path | None = None, target: str | Path | None = None,
               verify=None) -> Path:
    """Copy an exported model and its sidecar into the package, each atomically; the sidecar's SHA-256 must match
    the file first (``verify(path)``, default :func:`blurbench.metrics.learned.verify_model`) and again after.
    ``target``: the shipped file (default: the learned detector's ``blurbench/data/models/detector_cnn.onnx``);
    ``dest_dir``: another folder for it (tests)."""
    from ..metrics.learned import MODEL_FILE, verify_model

    check = verify or verify_model
    src = Path(onnx_path)
    check(src)
    shipped = Path(target) if target is not None else MODEL_FILE
    dest = Path(dest_dir) if dest_dir is not None else shipped.parent
    target = dest / shipped.name
    for a, b in ((src, target), (src.with_suffix(".json"), target.with_suffix(".json"))):
        with atomic_path(b) as tmp:
            shutil.copyfile(a, tmp)
    check(target)
    return target

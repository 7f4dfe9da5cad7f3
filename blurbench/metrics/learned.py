"""The learned blur detector shipped with the package: a small CNN trained here by ``blurbench train detector``
(:mod:`blurbench.learn`) on blurbench's own graded pairs, exported to ONNX and run through onnxruntime.

Registered as ``learned_cnn`` (family ``deep``, backend ``onnx``; higher = sharper) from
``blurbench/data/models/detector_cnn.onnx`` and its sidecar ``detector_cnn.json`` (name, input, polarity, the
training manifest, the validation figures, the file's SHA-256). Nothing is downloaded; the metric is unavailable,
with the reason, when onnxruntime is missing (``pip install 'blurbench[onnx]'``) or when the file does not match
the SHA-256 its sidecar records (``blurbench weights verify learned_cnn`` checks both and scores a photograph).

The network's input is the metric panel's ``rgb`` image (``[H, W, 3]`` sRGB in [0, 1], any size) as
``[1, 3, H, W]`` float32; it converts to luma (:data:`INPUT_LUMA_WEIGHTS`, the panel's grey weights) and
normalises contrast itself, so the ONNX file holds the whole recipe (:data:`INPUT_NORMALISATION`).
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Any

from ..errors import DataFormatError, MissingDependencyError
from .deep import ONNX_INSTALL_HINT, onnx_file_problem, register_onnx_file
from .registry import GREY_WEIGHTS, REGISTRY

METRIC_NAME = "learned_cnn"
"""The registry name of the shipped model."""
MODELS_DIR = Path(__file__).resolve().parents[1] / "data" / "models"
"""Where the package's models live."""
MODEL_FILE = MODELS_DIR / "detector_cnn.onnx"
"""The shipped learned detector (its sidecar: the same name with ``.json``)."""
INPUT_LUMA_WEIGHTS = GREY_WEIGHTS
"""Weights of R, G, B in the luma the network computes first (the panel's ``grey`` input, MATLAB rgb2gray)."""
CONTRAST_EPS = 0.01
"""Added to the luma's standard deviation before dividing by it (flat images stay finite)."""
INPUT_NORMALISATION = (f"input [1, 3, H, W] float32 sRGB in [0, 1] (any H, W >= 32); inside the model: luma = "
                       f"{INPUT_LUMA_WEIGHTS[0]}R + {INPUT_LUMA_WEIGHTS[1]}G + {INPUT_LUMA_WEIGHTS[2]}B, then "
                       f"(luma - mean) / (std + {CONTRAST_EPS}) over the image")
"""What the sidecar says about the input (the model holds the normalisation, the caller passes plain sRGB)."""
MIN_SIZE = 32
"""Smallest image side the metric accepts (the network downsamples four times)."""


def sidecar_path(model: Path) -> Path:
    return Path(model).with_suffix(".json")


def read_sidecar(model: Path = MODEL_FILE) -> dict[str, Any]:
    """The sidecar of a learned-detector model (:class:`DataFormatError` naming the file when it is unreadable)."""
    path = sidecar_path(model)
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DataFormatError(path, f"cannot read the model sidecar ({e})",
                              expected="the JSON `blurbench train detector` writes beside the .onnx") from None
    for key, kind in (("lower_better", bool), ("sha256", str), ("name", str)):
        if not isinstance(meta.get(key), kind):
            raise DataFormatError(path, f"missing or invalid {key!r}", expected="the JSON `blurbench train detector` "
                                  "writes beside the .onnx (name, lower_better, sha256, training, validation, ...)")
    return meta


def verify_model(model: Path = MODEL_FILE) -> dict[str, Any]:
    """Check a model file against its sidecar's SHA-256; return the sidecar. A mismatch or a missing file is a
    :class:`DataFormatError` that names the file, both digests and what to do."""
    meta = read_sidecar(model)
    problem = onnx_file_problem(Path(model), meta)
    if problem:
        raise DataFormatError(model, problem, expected=f"the file whose SHA-256 is {meta['sha256']}")
    return meta


def open_session(model: Path = MODEL_FILE, threads: int | None = None, verify: bool = True):
    """An onnxruntime session of a model, checked against its sidecar's SHA-256 first unless ``verify`` is False
    (a fresh export before its sidecar exists); ``threads``: intra-op threads (None = onnxruntime's default).
    Missing onnxruntime is a :class:`MissingDependencyError` naming the ``onnx`` extra."""
    if importlib.util.find_spec("onnxruntime") is None:
        raise MissingDependencyError(f"the learned detector runs through onnxruntime, which is not installed: "
                                     f"{ONNX_INSTALL_HINT}")
    import onnxruntime as ort

    if verify:
        verify_model(model)
    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(model), sess_options=opts, providers=["CPUExecutionProvider"])


def register_learned(model: Path = MODEL_FILE, name: str = METRIC_NAME) -> str | None:
    """Register the shipped model as ``name`` (None when the package has no model file, e.g. before the first
    ``blurbench train detector --ship``)."""
    if name in REGISTRY or not sidecar_path(model).is_file():
        return None
    meta = read_sidecar(model)
    meta = {**meta, "min_size": MIN_SIZE, "citation": meta.get("citation") or "blurbench learned detector "
            "(trained here: blurbench train detector)"}
    return register_onnx_file(Path(model), name, meta, reference="its torch network (tests: ONNX vs torch within 1e-4)")


register_learned()

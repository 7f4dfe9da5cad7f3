"""Deep no-reference metrics as optional back-ends: pyiqa (when installed, with its weights on disk) and ONNX
models the user exports (through onnxruntime). Neither is ever required; a missing piece fails fast with what
is missing and where it goes.

pyiqa: the metrics of the paper's study (``arniqa-csiq``, ``maniqa-kadid``, ``clipiqa+``, ``musiq``) and other
pyiqa no-reference metrics are registered as ``pyiqa:<name>`` (aliases: the plain name where no classical
metric has it). pyiqa (non-commercial licence) fetches its weights from the internet on first use; offline,
put them where it looks: ``$TORCH_HOME/hub/pyiqa/`` (default ``~/.cache/torch/hub/pyiqa/``).

ONNX: every ``<weights>/onnx/<name>.onnx`` with a sidecar ``<name>.json`` is registered as ``onnx:<name>``
(``<weights>`` = ``$BLURBENCH_WEIGHTS`` or ``~/.cache/blurbench/weights``). The model takes one float32 input
``[1, 3, H, W]`` (RGB, in [0, 1] unless the sidecar gives ``mean``/``std``) and returns one score. Sidecar keys:
``lower_better`` (bool, required), ``size`` ([H, W] to resize to, or null), ``mean``/``std`` (per channel),
``colour`` ("srgb" or "linear"), ``range``, ``citation``, ``sha256`` (optional: the model file's SHA-256; when
given, the metric is unavailable, with the reason, while the file does not match it).

:func:`register_onnx_file` registers one model under any name (the shipped learned detector,
:mod:`blurbench.metrics.learned`, goes through it too).
"""

from __future__ import annotations

import functools
import importlib.util
import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DataFormatError
from .registry import REGISTRY, MetricUnavailable, register_metric

log = logging.getLogger(__name__)

# pyiqa name -> (lower_better, citation)
PYIQA_METRICS: dict[str, tuple[bool, str]] = {
    "arniqa-csiq": (False, "Agnolucci et al., ARNIQA, WACV 2024 (CSIQ regressor)"),
    "maniqa-kadid": (False, "Yang et al., MANIQA, CVPRW 2022 (KADID-10k)"),
    "clipiqa+": (False, "Wang et al., CLIP-IQA+, AAAI 2023"),
    "musiq": (False, "Ke et al., MUSIQ, ICCV 2021"),
    "arniqa": (False, "Agnolucci et al., ARNIQA, WACV 2024"),
    "topiq_nr": (False, "Chen et al., TOPIQ, IEEE TIP 2024"),
    "liqe": (False, "Zhang et al., LIQE, CVPR 2023"),
    "dbcnn": (False, "Zhang et al., DBCNN, IEEE TCSVT 2020"),
    "hyperiqa": (False, "Su et al., HyperIQA, CVPR 2020"),
    "nima": (False, "Talebi & Milanfar, NIMA, IEEE TIP 2018"),
    "paq2piq": (False, "Ying et al., PaQ-2-PiQ, CVPR 2020"),
    "cnniqa": (False, "Kang et al., CNNIQA, CVPR 2014"),
}


# The weight files pyiqa loads for the paper's four metrics (file names as pyiqa publishes them; it looks for them
# in pyiqa_cache_dir() before downloading). Other pyiqa metrics: see pyiqa's model zoo for their files.
PYIQA_WEIGHTS: dict[str, tuple[str, ...]] = {
    "arniqa-csiq": ("ARNIQA.pth", "regressor_csiq.pth"),
    "maniqa-kadid": ("ckpt_kadid10k.pt",),
    "clipiqa+": ("CLIP-IQA+_learned_prompts-603f3273.pth",),  # plus OpenAI CLIP's RN50 backbone, fetched by pyiqa
    "musiq": ("musiq_koniq_ckpt-e95806b9.pth",),
}


def weights_dir() -> Path:
    from ..paths import cache_dir

    return Path(os.environ.get("BLURBENCH_WEIGHTS") or cache_dir() / "weights")


def pyiqa_cache_dir() -> Path:
    torch_home = os.environ.get("TORCH_HOME") or str(Path.home() / ".cache" / "torch")
    return Path(torch_home) / "hub" / "pyiqa"


def _pyiqa_available(name: str | None = None) -> tuple[bool, str]:
    files = PYIQA_WEIGHTS.get(name or "", ())
    missing = [str(pyiqa_cache_dir() / f) for f in files if not (pyiqa_cache_dir() / f).is_file()]
    where = ("; weights: " + ", ".join(missing)) if missing else f"; its weights go to {pyiqa_cache_dir()}"
    if importlib.util.find_spec("pyiqa") is None:
        return False, ("pyiqa is not installed (pip install pyiqa — non-commercial licence, needs a torchvision that "
                       "matches your torch)" + where)
    if missing:
        return False, "missing weight file(s) " + ", ".join(missing) + " (pyiqa downloads them there when online)"
    return True, ""


@functools.cache
def _pyiqa_model(name: str, device: str):
    import pyiqa

    try:
        return pyiqa.create_metric(name, device=device, as_loss=False)
    except Exception as e:  # offline without the weights, pyiqa fails while downloading
        raise MetricUnavailable(f"pyiqa could not build {name!r} ({type(e).__name__}: {e}); put its weight files in "
                                f"{pyiqa_cache_dir()} (pyiqa downloads them there when online)") from None


def _register_pyiqa() -> None:
    for name, (lower, cite) in PYIQA_METRICS.items():
        key = f"pyiqa:{name}"
        if key in REGISTRY:
            continue
        alias = () if name in REGISTRY else (name,)

        def fn(x: np.ndarray, _name: str = name, device: str = "cpu") -> float:
            import torch

            t = torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None].float()
            model = _pyiqa_model(_name, device)
            with torch.no_grad():
                return float(model(t.to(device)).reshape(-1)[0])

        register_metric(key, lower_better=lower, score_range=(None, None), input="rgb", colour="srgb", family="deep",
                        citation=cite, backend="pyiqa", aliases=alias, reference="pyiqa", min_size=32,
                        available=functools.partial(_pyiqa_available, name))(fn)


ONNX_INSTALL_HINT = "pip install 'blurbench[onnx]' (onnxruntime)"
"""What to install for every ONNX-backed metric."""


def _onnx_available() -> tuple[bool, str]:
    if importlib.util.find_spec("onnxruntime") is None:
        return False, f"onnxruntime is not installed ({ONNX_INSTALL_HINT})"
    return True, ""


def file_sha256(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


_SHA_CACHE: dict[tuple[str, int, int], str] = {}
"""(path, size, mtime_ns) -> SHA-256: a metric is built per image, its file hashed once while unchanged."""


def onnx_file_problem(model: Path, meta: dict[str, Any]) -> str:
    """Why the model file cannot be used ("" when it can): missing, or not the SHA-256 its sidecar records."""
    if not model.is_file():
        return f"model file {model} is missing"
    want = meta.get("sha256")
    if want:
        st = model.stat()
        k = (str(model), st.st_size, st.st_mtime_ns)
        got = _SHA_CACHE.get(k) or _SHA_CACHE.setdefault(k, file_sha256(model))
        if got != want:
            return (f"{model}: SHA-256 {got} does not match the {want} its sidecar {model.with_suffix('.json').name} "
                    "records (a corrupted or replaced file; reinstall it or retrain)")
    return ""


@functools.cache
def _onnx_session(path: str):
    import onnxruntime as ort

    return ort.InferenceSession(path, providers=["CPUExecutionProvider"])


def _read_sidecar(path: Path) -> dict[str, Any]:
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DataFormatError(path, f"cannot read the ONNX sidecar ({e})",
                              expected='{"lower_better": true|false, "size": [H, W] or null, "mean": [...], ...}') from None
    if not isinstance(meta, dict) or not isinstance(meta.get("lower_better"), bool):
        raise DataFormatError(path, "missing boolean 'lower_better'", expected='{"lower_better": false, ...}')
    return meta


ONNX_FILES: dict[str, Path] = {}
"""Registered ONNX metric -> its model file (``weights list``)."""


def training_sources(meta: dict[str, Any]) -> tuple[str, ...]:
    """The data sources of a sidecar's training manifest (``training.data.sets[*].source``, every split: a
    validation set steered the training too); empty when the sidecar records none."""
    sets = ((meta.get("training") or {}).get("data") or {}).get("sets") or []
    return tuple(sorted({str(x["source"]) for x in sets if isinstance(x, dict) and x.get("source")}))


def register_onnx_file(model: Path, key: str, meta: dict[str, Any], *, aliases: tuple[str, ...] = (),
                       reference: str = "user model") -> str:
    """Register ``model`` (an ONNX file, sidecar keys in the module docstring, already read into ``meta``) as
    metric ``key``: one float32 input ``[1, 3, H, W]``, one score out, through onnxruntime on the CPU."""
    model = Path(model)

    def fn(x: np.ndarray, _path: str = str(model), _meta: dict = meta, device: str = "cpu") -> float:
        img = x.astype(np.float32)
        if _meta.get("size"):
            import cv2

            h, w = _meta["size"]
            img = cv2.resize(img, (int(w), int(h)), interpolation=cv2.INTER_AREA)
        if _meta.get("mean") is not None:
            img = (img - np.asarray(_meta["mean"], np.float32)) / np.asarray(_meta.get("std", [1, 1, 1]), np.float32)
        sess = _onnx_session(_path)
        inp = sess.get_inputs()[0].name
        out = sess.run(None, {inp: np.ascontiguousarray(img.transpose(2, 0, 1))[None]})
        return float(np.asarray(out[0]).reshape(-1)[0])

    def available() -> tuple[bool, str]:
        ok, why = _onnx_available()
        if not ok:
            return ok, why
        problem = onnx_file_problem(model, meta)
        return (not problem), problem

    rng = tuple(meta.get("range", (None, None)))
    register_metric(key, lower_better=meta["lower_better"], score_range=(rng[0], rng[1]), input="rgb",
                    colour=meta.get("colour", "srgb"), family="deep", citation=meta.get("citation", str(model)),
                    backend="onnx", aliases=aliases, reference=reference, min_size=int(meta.get("min_size", 8)),
                    available=available, trained_on=training_sources(meta))(fn)
    ONNX_FILES[key] = model
    return key


def register_onnx_models(folder: Path | None = None) -> list[str]:
    """Register every ``<name>.onnx`` + ``<name>.json`` in ``folder`` (default ``<weights>/onnx``)."""
    folder = folder or weights_dir() / "onnx"
    names = []
    if not folder.is_dir():
        return names
    for model in sorted(folder.glob("*.onnx")):
        side = model.with_suffix(".json")
        key = f"onnx:{model.stem}"
        if key in REGISTRY:
            continue
        if not side.is_file():
            log.warning("%s has no sidecar %s (lower_better, size, mean/std); not registered", model, side.name)
            continue
        names.append(register_onnx_file(model, key, _read_sidecar(side)))
    return names


def weights_table() -> list[dict[str, Any]]:
    """What each deep metric needs and whether it is there (``blurbench weights list``)."""
    rows = []
    for key, spec in sorted(REGISTRY.items()):
        if spec.family != "deep":
            continue
        ok, why = spec.available()
        if spec.backend == "pyiqa":
            files = PYIQA_WEIGHTS.get(key[6:])
            where = ", ".join(str(pyiqa_cache_dir() / f) for f in files) if files else f"{pyiqa_cache_dir()}/ " \
                "(files: see pyiqa's model zoo)"
        else:
            where = str(ONNX_FILES.get(key, weights_dir() / "onnx" / f"{key[5:]}.onnx"))
        rows.append({"metric": key, "backend": spec.backend, "weights": where, "package": ok, "why_not": why})
    return rows


_register_pyiqa()
register_onnx_models()

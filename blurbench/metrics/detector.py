"""The ``detector.json`` format: the blur detector ``blurbench rank-metrics`` calibrates and the SLAM front end
loads. This module owns the format — :mod:`blurbench.metrics.rank` writes through :class:`DetectorFile`,
:class:`blurbench.slam.frontend.Detector` reads through it.

Schema ``blurbench.detector.v1`` (a JSON object, keys in this order; ``metric``, ``lower_better`` and ``threshold``
required, the rest optional — written when known):

=====================  ==========================================================================================
``schema``             ``"blurbench.detector.v1"`` (the format's version)
``metric``             registered metric name (:func:`blurbench.metrics.resolve`)
``lower_better``       the metric's polarity (must agree with the registry)
``threshold``          the calibrated threshold, **in the metric's own units** (its native score scale)
``blurry_when``        ``"below"`` (higher = sharper metric) or ``"above"`` (lower = sharper): blurry when the
                       score is below / above ``threshold``; follows from ``lower_better`` (derived when absent)
``rule``               the same in words, ``"a frame is blurry when <metric> <|> <threshold:.6g>"`` (derived;
                       a stored one must match)
``calibration``        ``{"method": text, "balanced_accuracy", "tpr", "tnr", "auc": fractions in [0, 1], "pairs":
                       count}``: how the threshold was chosen and how well it separates the study's images (TPR:
                       sharp called sharp; TNR: blurry called blurry)
``consistency``        the study's consistency of the metric, accuracy · \\|d\\| / 100 (unitless; may be ``Infinity``)
``accuracy``           pair accuracy in **percent** (blurry image scored worse than its sharp partner)
``effect_size``        Cohen's d of the paired differences (unitless; may be ``Infinity``)
``created``            local time the study wrote the file, ``YYYY-MM-DDTHH:MM:SS``
``blurbench``          the blurbench version that wrote it
``data``               the sources of the study's pairs (sorted names)
``sources``            per source of the study's labelled images: ``{name: {"sharp", "blurry": counts, "tpr",
                       "tnr", "balanced_accuracy": fractions at this file's threshold, null for a class the
                       source lacks}}`` (how the threshold does on each kind of data)
``transfer``           threshold transfer, leave one source out: ``{"method": text, "held_out": {name:
                       {"threshold": number (the metric's units, calibrated on all other sources), "sharp",
                       "blurry": counts, "tpr", "tnr", "balanced_accuracy": fractions or null}}}``
``threshold_policy``   the policy the study found to hold on unseen sources: ``{"name": "fixed" | "relative",
                       "method": text, "min_blur_px": pixels, "held_out": {name: {"policy", "sharp", "blurry",
                       "tpr", "tnr", "balanced_accuracy", "threshold" (fixed, the metric's units) | "ratio"
                       (relative)}}}``; relative adds ``"ratio"`` in (0, 1], ``"percentile"`` in [0, 100] and
                       ``"balanced_accuracy"`` (calibrated on every source). The SLAM front end uses it unless
                       ``frontend.threshold_policy`` / ``relative_ratio`` / ``relative_percentile`` are set
``selection``          how the metric was chosen: ``{"rule": text, "policy_reason": text, "candidates": [{"metric",
                       "fixed_loso_worst", "relative_loso_worst", "consistency"}], "excluded": {metric: reason}}``
=====================  ==========================================================================================

Reading (:meth:`DetectorFile.load`, :meth:`DetectorFile.from_json`) validates every field and raises
:class:`~blurbench.errors.DataFormatError` naming the file and the field; unknown keys are refused (a typo would
otherwise be ignored silently). Writing (:meth:`DetectorFile.write`) is atomic. ``to_json(from_json(text))`` gives
``text`` back for any file this module wrote.
"""

from __future__ import annotations

import difflib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import ConfigError, DataFormatError, DataMissingError
from ..io import write_text_atomic

SCHEMA = "blurbench.detector.v1"
BLURRY_WHEN = ("below", "above")
EXPECTED = ('{"schema": "blurbench.detector.v1", "metric": NAME, "lower_better": BOOL, "threshold": NUMBER, '
            '"blurry_when": "below"|"above", ...} (blurbench.metrics.detector)')
CALIBRATION_METHOD = ("maximum balanced accuracy over the pooled sharp (positive) and blurry images of the pairs")
"""How :func:`blurbench.metrics.study.calibrate_threshold` chooses the threshold (the ``calibration.method`` text)."""

_KEYS = ("schema", "metric", "lower_better", "threshold", "blurry_when", "rule", "calibration", "consistency",
         "accuracy", "effect_size", "created", "blurbench", "data", "sources", "transfer", "threshold_policy",
         "selection")
_RATE_KEYS = ("sharp", "blurry", "tpr", "tnr", "balanced_accuracy")
TRANSFER_METHOD = ("leave one source out: the maximum-balanced-accuracy threshold of all other sources' images, "
                   "tested on the held-out source")
"""The ``transfer.method`` text :mod:`blurbench.metrics.rank` writes."""
POLICY_METHOD = ("leave one source out on the sources with both classes: fixed, the maximum-balanced-accuracy "
                 "threshold of the other sources' images; relative, the maximum-balanced-accuracy ratio of the other "
                 "sources, each image's sharpness taken relative to the percentile of its own source's images")
"""The ``threshold_policy.method`` text :mod:`blurbench.metrics.rank` writes."""
POLICY_NAMES = ("fixed", "relative")
_CALIBRATION_KEYS = ("method", "balanced_accuracy", "tpr", "tnr", "auc", "pairs")


@dataclass(frozen=True)
class Calibration:
    """How the threshold was calibrated and how it did on the study's images (rates are fractions in [0, 1])."""

    method: str
    balanced_accuracy: float
    tpr: float
    """Sharp images called sharp."""
    tnr: float
    """Blurry images called blurry."""
    auc: float
    pairs: int
    """Pairs whose both images the metric scored."""


@dataclass(frozen=True)
class DetectorFile:
    """The content of a ``detector.json`` (module docstring: fields, units, polarity)."""

    metric: str
    lower_better: bool
    threshold: float
    """In the metric's own units."""
    blurry_when: str | None = None
    """``"below"`` / ``"above"``; None: derived from ``lower_better``."""
    calibration: Calibration | None = None
    consistency: float | None = None
    accuracy: float | None = None
    """Percent."""
    effect_size: float | None = None
    created: str | None = None
    blurbench: str | None = None
    """The version of blurbench that wrote the file."""
    data: tuple[str, ...] | None = None
    sources: dict[str, dict[str, Any]] | None = None
    """Per source: counts and the rates of this threshold (module docstring)."""
    transfer: dict[str, Any] | None = None
    """Leave-one-source-out threshold transfer (module docstring)."""
    threshold_policy: dict[str, Any] | None = None
    """The threshold policy that held on unseen sources (module docstring)."""
    selection: dict[str, Any] | None = None
    """How the study chose this metric (module docstring)."""
    schema: str = field(default=SCHEMA)

    def __post_init__(self) -> None:
        if self.blurry_when is None:
            object.__setattr__(self, "blurry_when", "above" if self.lower_better else "below")
        if self.data is not None:
            object.__setattr__(self, "data", tuple(self.data))
        _validate(self)

    @property
    def rule(self) -> str:
        """The rule in words, e.g. ``"a frame is blurry when s3 < 0.3342"``."""
        return f"a frame is blurry when {self.metric} {'<' if self.blurry_when == 'below' else '>'} {self.threshold:.6g}"

    # -- writing
    def to_dict(self) -> dict[str, Any]:
        """The JSON object, keys in the schema's order; optional fields that are None are left out."""
        d: dict[str, Any] = {"schema": self.schema, "metric": self.metric, "lower_better": self.lower_better,
                             "threshold": self.threshold, "blurry_when": self.blurry_when, "rule": self.rule}
        if self.calibration is not None:
            d["calibration"] = {k: getattr(self.calibration, k) for k in _CALIBRATION_KEYS}
        for k in ("consistency", "accuracy", "effect_size", "created", "blurbench"):
            if getattr(self, k) is not None:
                d[k] = getattr(self, k)
        if self.data is not None:
            d["data"] = list(self.data)
        if self.sources is not None:
            d["sources"] = {k: {r: _finite_or_none(v[r]) for r in _RATE_KEYS} for k, v in self.sources.items()}
        if self.transfer is not None:
            d["transfer"] = {"method": self.transfer["method"], "held_out": {
                k: {"threshold": v["threshold"], **{r: _finite_or_none(v[r]) for r in _RATE_KEYS}}
                for k, v in self.transfer["held_out"].items()}}
        if self.threshold_policy is not None:
            d["threshold_policy"] = _clean_json(self.threshold_policy)
        if self.selection is not None:
            d["selection"] = _clean_json(self.selection)
        return d

    def to_json(self) -> str:
        """The file's text: the object indented by 2, one trailing newline (what :meth:`write` writes)."""
        return json.dumps(self.to_dict(), indent=2) + "\n"

    def write(self, path: str | Path) -> Path:
        """Write the file atomically (a temporary name, then renamed); returns ``path``."""
        write_text_atomic(path, self.to_json())
        return Path(path)

    # -- reading
    @classmethod
    def from_dict(cls, d: Any, source: str | Path | None = None, registry: bool = True) -> "DetectorFile":
        """Validate a parsed ``detector.json``; ``source`` names it in errors. ``registry``: also check that the
        metric is registered here with the file's polarity."""
        where = source or "<detector>"

        def bad(key: str, msg: str) -> DataFormatError:
            return DataFormatError(where, f"field {key!r}: {msg}", expected=EXPECTED)

        if not isinstance(d, dict):
            raise DataFormatError(where, f"a detector must be a JSON object, got {type(d).__name__}",
                                  expected=EXPECTED)
        unknown = [k for k in d if k not in _KEYS]
        if unknown:
            hints = []
            for k in unknown:
                close = difflib.get_close_matches(str(k), _KEYS, n=1)
                hints.append(f"{k!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
            raise DataFormatError(where, f"unknown field(s) {', '.join(hints)}", expected=EXPECTED)
        if d.get("schema") != SCHEMA:
            raise bad("schema", f"schema is {d.get('schema')!r}, not {SCHEMA!r}")
        for key in ("metric", "lower_better", "threshold"):
            if key not in d:
                raise bad(key, "missing")
        if not isinstance(d["metric"], str) or not d["metric"].strip():
            raise bad("metric", f"must be a metric name, got {d['metric']!r}")
        if not isinstance(d["lower_better"], bool):
            raise bad("lower_better", f"must be true or false, got {d['lower_better']!r}")
        if not _is_number(d["threshold"]) or not math.isfinite(d["threshold"]):
            raise bad("threshold", f"must be a finite number (the metric's own units), got {d['threshold']!r}")
        cal = d.get("calibration")
        if cal is not None:
            if not isinstance(cal, dict):
                raise bad("calibration", f"must be an object {{{', '.join(_CALIBRATION_KEYS)}}}, got {cal!r}")
            odd = sorted(set(_CALIBRATION_KEYS) ^ set(cal))
            if odd:
                raise bad("calibration", f"keys {', '.join(map(repr, odd))} missing or unknown "
                                         f"(needs exactly {', '.join(_CALIBRATION_KEYS)})")
            if not isinstance(cal["method"], str):
                raise bad("calibration.method", f"must be text, got {cal['method']!r}")
            if not isinstance(cal["pairs"], int) or isinstance(cal["pairs"], bool) or cal["pairs"] < 0:
                raise bad("calibration.pairs", f"must be a count (integer >= 0), got {cal['pairs']!r}")
            for k in ("balanced_accuracy", "tpr", "tnr", "auc"):
                if not _is_number(cal[k]) or not 0.0 <= cal[k] <= 1.0:
                    raise bad(f"calibration.{k}", f"must be a fraction in [0, 1], got {cal[k]!r}")
            cal = Calibration(cal["method"], float(cal["balanced_accuracy"]), float(cal["tpr"]), float(cal["tnr"]),
                              float(cal["auc"]), cal["pairs"])
        for k in ("consistency", "accuracy", "effect_size"):
            if k in d and not _is_number(d[k]):
                raise bad(k, f"must be a number, got {d[k]!r}")
        for k in ("created", "blurbench"):
            if k in d and not isinstance(d[k], str):
                raise bad(k, f"must be text, got {d[k]!r}")
        if "data" in d and (not isinstance(d["data"], list) or not all(isinstance(x, str) for x in d["data"])):
            raise bad("data", f"must be a list of source names, got {d['data']!r}")
        if "sources" in d:
            _check_rate_map(d["sources"], "sources", bad)
        if "transfer" in d:
            tr = d["transfer"]
            if not isinstance(tr, dict) or sorted(tr) != ["held_out", "method"] or not isinstance(tr["method"], str):
                raise bad("transfer", f"must be an object {{\"method\": text, \"held_out\": {{...}}}}, got {tr!r}")
            _check_rate_map(tr["held_out"], "transfer.held_out", bad, threshold=True)
        if "threshold_policy" in d:
            _check_policy(d["threshold_policy"], bad)
        if "selection" in d:
            _check_selection(d["selection"], bad)
        if "blurry_when" in d and d["blurry_when"] not in BLURRY_WHEN:
            raise bad("blurry_when", f"blurry_when is {d['blurry_when']!r}, not 'below' or 'above'")
        if registry:  # before the consistency of blurry_when with lower_better: the registry knows the polarity
            _check_registry(d["metric"], d["lower_better"], where)
        try:
            out = cls(d["metric"], d["lower_better"], float(d["threshold"]), d.get("blurry_when"), cal,
                      *(float(d[k]) if k in d else None for k in ("consistency", "accuracy", "effect_size")),
                      d.get("created"), d.get("blurbench"), tuple(d["data"]) if "data" in d else None,
                      d.get("sources"), d.get("transfer"), d.get("threshold_policy"), d.get("selection"))
        except _FieldError as e:
            raise bad(e.key, e.msg) from None
        if "rule" in d and d["rule"] != out.rule:
            raise bad("rule", f"{d['rule']!r} does not match metric, blurry_when and threshold (expected "
                              f"{out.rule!r})")
        return out

    @classmethod
    def from_json(cls, text: str, source: str | Path | None = None, registry: bool = True) -> "DetectorFile":
        """Parse and validate the text of a ``detector.json`` (:meth:`from_dict`)."""
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise DataFormatError(source or "<detector>", f"not valid JSON ({e.msg}, column {e.colno})",
                                  line=e.lineno, expected="a JSON object") from None
        return cls.from_dict(d, source=source, registry=registry)

    @classmethod
    def load(cls, path: str | Path, registry: bool = True) -> "DetectorFile":
        """Read and validate a ``detector.json``; :class:`~blurbench.errors.DataMissingError` when it is not there."""
        p = Path(path).expanduser()
        if not p.is_file():
            raise DataMissingError(f"detector file not found: {p}",
                                   hint="run `blurbench rank-metrics PAIRS --out DIR` to make DIR/detector.json, or "
                                        "leave --detector unset for the committed default")
        try:
            text = p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise DataFormatError(p, f"cannot read the detector ({e})", expected="a JSON object") from None
        return cls.from_json(text, source=p, registry=registry)

    def check_registry(self, source: str | Path | None = None) -> None:
        """The metric is registered here and its polarity is the file's (else a :class:`DataFormatError`)."""
        _check_registry(self.metric, self.lower_better, source or "<detector>")


def _check_registry(metric: str, lower_better: bool, where: str | Path) -> None:
    from .registry import resolve

    try:
        spec = resolve(metric)
    except ConfigError as e:
        raise DataFormatError(where, f"field 'metric': {e}", expected=EXPECTED) from None
    if spec.lower_better != lower_better:
        raise DataFormatError(where, f"field 'lower_better': the file says {str(lower_better).lower()} but metric "
                                     f"{spec.name} has lower_better={str(spec.lower_better).lower()} in the registry "
                                     "(a detector.json from another version?)", expected=EXPECTED)


class _FieldError(ValueError):
    def __init__(self, key: str, msg: str):
        super().__init__(f"field {key!r}: {msg}")
        self.key, self.msg = key, msg


def _finite_or_none(v: Any) -> Any:
    return None if isinstance(v, float) and not math.isfinite(v) else v


def _check_rate_map(m: Any, key: str, bad, threshold: bool = False) -> None:
    """``{source: {"sharp", "blurry": counts, "tpr", "tnr", "balanced_accuracy": fraction | null[, "threshold"]}}``."""
    keys = sorted(_RATE_KEYS + (("threshold",) if threshold else ()))
    if not isinstance(m, dict):
        raise bad(key, f"must be an object keyed by source name, got {m!r}")
    for name, v in m.items():
        if not isinstance(v, dict) or sorted(v) != keys:
            raise bad(f"{key}.{name}", f"must be an object with exactly {', '.join(keys)}, got {v!r}")
        for c in ("sharp", "blurry"):
            if not isinstance(v[c], int) or isinstance(v[c], bool) or v[c] < 0:
                raise bad(f"{key}.{name}.{c}", f"must be a count (integer >= 0), got {v[c]!r}")
        for r in ("tpr", "tnr", "balanced_accuracy"):
            if v[r] is not None and (not _is_number(v[r]) or not 0.0 <= v[r] <= 1.0):
                raise bad(f"{key}.{name}.{r}", f"must be a fraction in [0, 1] or null, got {v[r]!r}")
        if threshold and (not _is_number(v["threshold"]) or not math.isfinite(v["threshold"])):
            raise bad(f"{key}.{name}.threshold", f"must be a finite number, got {v['threshold']!r}")


def _clean_json(v: Any) -> Any:
    """``v`` with non-finite floats as null (JSON has no NaN)."""
    if isinstance(v, dict):
        return {k: _clean_json(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean_json(x) for x in v]
    return _finite_or_none(v)


def _check_policy(p: Any, bad) -> None:
    """``threshold_policy`` (module docstring)."""
    if not isinstance(p, dict) or p.get("name") not in POLICY_NAMES:
        raise bad("threshold_policy", f"must be an object whose name is {' or '.join(POLICY_NAMES)}, got {p!r}")
    allowed = {"name", "method", "min_blur_px", "held_out"} | (
        {"ratio", "percentile", "balanced_accuracy"} if p["name"] == "relative" else set())
    odd = sorted(set(p) - allowed)
    if odd:
        raise bad("threshold_policy", f"unknown key(s) {', '.join(map(repr, odd))} for the {p['name']} policy")
    if not isinstance(p.get("method", ""), str):
        raise bad("threshold_policy.method", f"must be text, got {p['method']!r}")
    if "min_blur_px" in p and (not _is_number(p["min_blur_px"]) or p["min_blur_px"] < 0):
        raise bad("threshold_policy.min_blur_px", f"must be a number of pixels >= 0, got {p['min_blur_px']!r}")
    if p["name"] == "relative":
        for k, lo, hi, lo_open in (("ratio", 0.0, 1.0, True), ("percentile", 0.0, 100.0, False)):
            v = p.get(k)
            if not _is_number(v) or not ((lo < v) if lo_open else (lo <= v)) or v > hi:
                raise bad(f"threshold_policy.{k}", f"must be a number in {'(' if lo_open else '['}{lo:g}, {hi:g}], "
                                                   f"got {v!r}")
        ba = p.get("balanced_accuracy")
        if ba is not None and (not _is_number(ba) or not 0.0 <= ba <= 1.0):
            raise bad("threshold_policy.balanced_accuracy", f"must be a fraction in [0, 1], got {ba!r}")
    ho = p.get("held_out", {})
    if not isinstance(ho, dict):
        raise bad("threshold_policy.held_out", f"must be an object keyed by source name, got {ho!r}")
    for name, v in ho.items():
        where = f"threshold_policy.held_out.{name}"
        if not isinstance(v, dict) or v.get("policy") not in POLICY_NAMES:
            raise bad(where, f"must be an object with a policy ({' or '.join(POLICY_NAMES)}), got {v!r}")
        level = "threshold" if v["policy"] == "fixed" else "ratio"
        keys = sorted(_RATE_KEYS + ("policy", level))
        if sorted(v) != keys:
            raise bad(where, f"must have exactly {', '.join(keys)}, got {sorted(v)}")
        _check_rate_map({name: {k: v[k] for k in _RATE_KEYS}}, "threshold_policy.held_out", bad)
        if not _is_number(v[level]) or not math.isfinite(v[level]):
            raise bad(f"{where}.{level}", f"must be a finite number, got {v[level]!r}")


def _check_selection(sel: Any, bad) -> None:
    """``selection`` (module docstring)."""
    keys = ["candidates", "excluded", "policy_reason", "rule"]
    if not isinstance(sel, dict) or sorted(sel) != keys:
        raise bad("selection", f"must be an object with exactly {', '.join(keys)}, got {sel!r}")
    if not isinstance(sel["rule"], str) or not isinstance(sel["policy_reason"], str):
        raise bad("selection", "rule and policy_reason must be text")
    if not isinstance(sel["excluded"], dict) or not all(isinstance(v, str) for v in sel["excluded"].values()):
        raise bad("selection.excluded", f"must map metric names to reasons, got {sel['excluded']!r}")
    cand = sel["candidates"]
    ckeys = ["consistency", "fixed_loso_worst", "metric", "relative_loso_worst"]
    if not isinstance(cand, list) or not all(isinstance(c, dict) and sorted(c) == ckeys for c in cand):
        raise bad("selection.candidates", f"must be a list of objects with exactly {', '.join(ckeys)}")
    for c in cand:
        if not isinstance(c["metric"], str) or not all(c[k] is None or _is_number(c[k]) for k in ckeys if k != "metric"):
            raise bad("selection.candidates", f"a candidate needs a metric name and numbers (or null), got {c!r}")


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _validate(f: DetectorFile) -> None:
    """Checks of a constructed :class:`DetectorFile` (also when built in code, e.g. by the study)."""
    if f.schema != SCHEMA:
        raise _FieldError("schema", f"schema is {f.schema!r}, not {SCHEMA!r}")
    if not isinstance(f.metric, str) or not f.metric.strip():
        raise _FieldError("metric", f"must be a metric name, got {f.metric!r}")
    if not isinstance(f.lower_better, bool):
        raise _FieldError("lower_better", f"must be a bool, got {f.lower_better!r}")
    if not _is_number(f.threshold) or not math.isfinite(f.threshold):
        raise _FieldError("threshold", f"must be a finite number (the metric's own units), got {f.threshold!r}")
    if f.blurry_when not in BLURRY_WHEN:
        raise _FieldError("blurry_when", f"blurry_when is {f.blurry_when!r}, not 'below' or 'above'")
    expect = "above" if f.lower_better else "below"
    if f.blurry_when != expect:
        raise _FieldError("blurry_when", f"blurry_when={f.blurry_when!r} contradicts lower_better="
                                         f"{str(f.lower_better).lower()} (expected {expect!r})")

"""blurbench.metrics.detector: the detector.json format — the committed files round-trip byte for byte, a file
written through it loads back equal, and every malformed file gives an error naming the file and the field."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from blurbench.errors import DataFormatError, DataMissingError
from blurbench.metrics.detector import SCHEMA, Calibration, DetectorFile

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = [ROOT / "reports" / "study" / "detector.json", ROOT / "blurbench" / "data" / "detector_default.json"]

GOOD = {"schema": SCHEMA, "metric": "s3", "lower_better": False, "threshold": 0.3, "blurry_when": "below",
        "rule": "a frame is blurry when s3 < 0.3",
        "calibration": {"method": "m", "balanced_accuracy": 0.75, "tpr": 0.9, "tnr": 0.6, "auc": 0.8, "pairs": 10},
        "consistency": 2.5, "accuracy": 100.0, "effect_size": 2.5, "created": "2026-01-01T00:00:00",
        "blurbench": "0.1.0", "data": ["demo"]}


@pytest.mark.parametrize("path", COMMITTED, ids=lambda p: p.parent.name)
def test_committed_detectors_round_trip_unchanged(path):
    text = path.read_text()
    d = DetectorFile.load(path)
    assert d.to_json() == text  # byte for byte: same keys, order, numbers, indentation, trailing newline
    committed = json.loads(text)
    assert d.metric == committed["metric"] and d.blurry_when == ("above" if d.lower_better else "below")
    assert d.threshold_policy == committed["threshold_policy"] and d.selection == committed["selection"]
    assert d.rule == json.loads(text)["rule"] and d.calibration.pairs == json.loads(text)["calibration"]["pairs"]


def test_write_and_load_give_the_same_detector(tmp_path):
    d = DetectorFile("blur_effect", True, 0.35, calibration=Calibration("m", 0.8, 0.7, 0.9, 0.85, 12),
                     consistency=math.inf, accuracy=97.5, effect_size=math.inf, created="2026-01-01T00:00:00",
                     blurbench="0.1.0", data=("a", "b"))
    assert d.blurry_when == "above" and d.rule == "a frame is blurry when blur_effect > 0.35"  # from the polarity
    p = d.write(tmp_path / "out" / "detector.json")
    assert [q.name for q in p.parent.iterdir()] == ["detector.json"]  # atomic: no temporary left behind
    back = DetectorFile.load(p)
    assert back == d and back.to_json() == p.read_text()
    # a minimal file: the optional fields stay out when written again
    m = DetectorFile.from_dict({"schema": SCHEMA, "metric": "s3", "lower_better": False, "threshold": 0.3})
    assert list(m.to_dict()) == ["schema", "metric", "lower_better", "threshold", "blurry_when", "rule"]
    assert DetectorFile.from_dict(GOOD).to_dict() == GOOD


def test_the_front_end_spells_the_same_schema():
    from blurbench.slam import frontend

    assert frontend.DETECTOR_SCHEMA == SCHEMA


def _set(path: str, value):
    d = json.loads(json.dumps(GOOD))
    keys = path.split(".")
    target = d
    for k in keys[:-1]:
        target = target[k]
    if value is _DELETE:
        del target[keys[-1]]
    else:
        target[keys[-1]] = value
    return d


_DELETE = object()

MALFORMED = [
    # (field, value, the bad field named in the message, a phrase of the message)
    ("schema", "blurbench.detector.v0", "schema", "not 'blurbench.detector.v1'"),
    ("schema", _DELETE, "schema", "None"),
    ("metric", _DELETE, "metric", "missing"),
    ("metric", 3, "metric", "metric name"),
    ("metric", "", "metric", "metric name"),
    ("metric", "s33", "metric", "did you mean s3"),
    ("lower_better", _DELETE, "lower_better", "missing"),
    ("lower_better", "no", "lower_better", "true or false"),
    ("lower_better", True, "lower_better", "in the registry"),
    ("threshold", _DELETE, "threshold", "missing"),
    ("threshold", "x", "threshold", "finite number"),
    ("threshold", True, "threshold", "finite number"),
    ("threshold", math.nan, "threshold", "finite number"),
    ("threshold", math.inf, "threshold", "finite number"),
    ("blurry_when", "under", "blurry_when", "not 'below' or 'above'"),
    ("blurry_when", "above", "blurry_when", "contradicts"),
    ("rule", "a frame is blurry when s3 < 0.4", "rule", "does not match"),
    ("calibration", [1, 2], "calibration", "must be an object"),
    ("calibration.auc", _DELETE, "calibration", "'auc' missing or unknown"),
    ("calibration.extra", 1, "calibration", "'extra' missing or unknown"),
    ("calibration.tpr", 1.5, "calibration.tpr", "fraction in [0, 1]"),
    ("calibration.auc", "high", "calibration.auc", "fraction in [0, 1]"),
    ("calibration.pairs", -1, "calibration.pairs", "count"),
    ("calibration.pairs", 2.5, "calibration.pairs", "count"),
    ("calibration.method", None, "calibration.method", "text"),
    ("consistency", "high", "consistency", "number"),
    ("accuracy", True, "accuracy", "number"),
    ("created", 2026, "created", "text"),
    ("blurbench", 0.1, "blurbench", "text"),
    ("data", "demo", "data", "list of source names"),
    ("data", [1], "data", "list of source names"),
    ("treshold", 0.3, "'treshold'", "did you mean 'threshold'"),
]


# ids are the same in every process (pytest-xdist compares them): the sentinel is named, not shown by address
@pytest.mark.parametrize("key,value,field,phrase", MALFORMED,
                         ids=[f"{m[0]}=" + ("(missing)" if m[1] is _DELETE else repr(m[1])) for m in MALFORMED])
def test_every_malformed_field_is_named_with_the_file(tmp_path, key, value, field, phrase):
    p = tmp_path / "mine.json"
    p.write_text(json.dumps(_set(key, value)))
    with pytest.raises(DataFormatError) as e:
        DetectorFile.load(p)
    msg = str(e.value)
    assert str(p) in msg and field in msg and phrase in msg, msg


def test_unreadable_files(tmp_path):
    with pytest.raises(DataMissingError, match="rank-metrics"):
        DetectorFile.load(tmp_path / "nope.json")
    p = tmp_path / "d.json"
    p.write_text('{"schema": "blurbench.detector.v1",\n  "metric": }')
    with pytest.raises(DataFormatError, match=r"d\.json, line 2: not valid JSON"):
        DetectorFile.load(p)
    p.write_text("[1, 2]")
    with pytest.raises(DataFormatError, match=r"d\.json: a detector must be a JSON object, got list"):
        DetectorFile.load(p)
    p.write_bytes(b"\xff\xfe{")
    with pytest.raises(DataFormatError, match=r"d\.json: cannot read"):
        DetectorFile.load(p)


def test_the_registry_check_can_be_left_out():
    d = _set("metric", "not_registered_here")
    d.pop("rule")
    assert DetectorFile.from_dict(d, registry=False).metric == "not_registered_here"
    with pytest.raises(DataFormatError, match="unknown metric"):
        DetectorFile.from_dict(d)


def test_built_in_code_the_fields_are_checked_too():
    with pytest.raises(ValueError, match="threshold"):
        DetectorFile("s3", False, math.nan)
    with pytest.raises(ValueError, match="contradicts"):
        DetectorFile("s3", False, 0.3, blurry_when="above")
    with pytest.raises(ValueError, match="lower_better"):
        DetectorFile("s3", 0, 0.3)

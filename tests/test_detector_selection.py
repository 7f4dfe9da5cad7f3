"""The study's choice of the default detector (issue 13, part 5): the two threshold policies judged on held-out
sources, the documented selection rule, and the detector.json fields that carry both to the SLAM front end."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from blurbench.errors import DataFormatError
from blurbench.metrics.detector import DetectorFile
from blurbench.metrics.rank import SELECTION_RULE, SELECTION_TARGET, select_detector
from blurbench.metrics.study import policy_transfer, ratio_of_cut, relative_sharpness
from blurbench.slam.frontend import RelativeThreshold

ROOT = Path(__file__).resolve().parents[1]


def test_a_cut_on_relative_sharpness_is_the_front_ends_relative_rule():
    """u < r − 1 exactly when RelativeThreshold (window = the context, same percentile) calls the frame blurry."""
    rng = np.random.default_rng(0)
    for sign in (1.0, -1.0):  # positive sharpness (S3-like) and negative (a lower-is-better metric, negated)
        context = sign * rng.uniform(0.5, 2.0, 40)
        pol = RelativeThreshold(ratio=0.7, window=40, percentile=90.0, warmup=1)
        for v in context:
            pol.update(v)
        thr = pol.threshold(None)
        h = np.linspace(context.min() - 1, context.max() + 1, 301)
        u = relative_sharpness(h, context, 90.0)
        np.testing.assert_array_equal(u < ratio_of_cut(0.7 - 1.0) - 1.0 + 1e-12, h < thr + 1e-12 * abs(thr))
    assert ratio_of_cut(0.3) == 1.0 and ratio_of_cut(-0.25) == pytest.approx(0.75)


def _two_scenes(scale_b: float = 10.0, n: int = 20, seed: int = 0):
    """Two sources whose content differs in texture by ``scale_b``; blur halves the sharpness within each."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, scale in (("a", 1.0), ("b", scale_b), ("c", 3.0)):
        sharp = scale * rng.uniform(0.9, 1.1, n)
        blur = scale * rng.uniform(0.4, 0.6, n)
        out[name] = (sharp, blur)
    return out, {k: np.concatenate(v) for k, v in out.items()}


def test_policy_transfer_relative_survives_a_change_of_content_a_fixed_threshold_does_not():
    by_source, context = _two_scenes()
    pt = policy_transfer(by_source, context)
    assert set(pt["held_out"]) == {"a", "b", "c"}
    fixed = {k: v["fixed"]["balanced_accuracy"] for k, v in pt["held_out"].items()}
    rel = {k: v["relative"]["balanced_accuracy"] for k, v in pt["held_out"].items()}
    assert min(fixed.values()) <= 0.5 + 1e-9  # the 10x-textured scene: every frame sharp, or the plain one blurry
    assert min(rel.values()) == 1.0
    for v in pt["held_out"].values():
        assert 0.5 < v["relative"]["ratio"] < 0.9  # between the blurry level (0.5 x) and the sharp one
        assert v["relative"]["sharp"] == v["fixed"]["sharp"] == 20
    assert 0.5 < pt["pooled"]["relative"]["ratio"] < 0.9 and pt["pooled"]["relative"]["balanced_accuracy"] == 1.0


def _row(metric, fixed, rel, undefined=0):
    return {"metric": metric, "fixed_loso_worst": fixed, "relative_loso_worst": rel, "images_undefined": undefined}


def _ranking(**cons):
    return [{"metric": m, "n": 10, "consistency": c} for m, c in cons.items()]


def test_the_rule_takes_relative_when_no_fixed_threshold_transfers_and_breaks_ties_by_consistency():
    summary = [_row("s3", 0.50, 0.60), _row("teng", 0.52, 0.80), _row("tenv", 0.50, 0.795), _row("mlv", 0.6, 0.70)]
    c = select_detector(summary, _ranking(s3=1.2, teng=1.1, tenv=1.19, mlv=1.25), ["demo"])
    assert c["policy"] == "relative" and c["metric"] == "tenv"  # 0.795 ties 0.80 (within 0.01); higher consistency
    assert c["rule"] == SELECTION_RULE and "0.600 (< 0.85)" in c["policy_reason"]
    assert [x["metric"] for x in c["candidates"]][:2] == ["teng", "tenv"]
    c = select_detector([_row("s3", 0.50, 0.60), _row("teng", 0.52, 0.80), _row("tenv", 0.5, 0.78)],
                        _ranking(s3=1.2, teng=1.1, tenv=1.19), ["demo"])
    assert c["metric"] == "teng"  # outside the tie band the worst-case accuracy decides


def test_the_rule_keeps_the_fixed_policy_when_a_fixed_threshold_transfers():
    summary = [_row("s3", SELECTION_TARGET, 0.95), _row("teng", 0.70, 0.99)]
    c = select_detector(summary, _ranking(s3=1.0, teng=2.0), ["demo"])
    assert c["policy"] == "fixed" and c["metric"] == "s3"  # the best fixed worst case; relative is not used


def test_the_rule_excludes_a_metric_trained_on_the_studys_sources_and_one_undefined_on_images():
    from blurbench.metrics.registry import resolve

    trained = resolve("learned_cnn").trained_on
    assert "7scenes_redkitchen" in trained  # its sidecar's training manifest
    summary = [_row("learned_cnn", 0.9, 0.99), _row("niqe", 0.5, 0.95, undefined=3), _row("teng", 0.5, 0.7)]
    c = select_detector(summary, _ranking(learned_cnn=3.0, niqe=1.0, teng=1.0), ["7scenes_redkitchen", "levin"])
    assert c["metric"] == "teng" and c["policy"] == "relative"
    assert "trained on the study's source(s) 7scenes_redkitchen" in c["excluded"]["learned_cnn"]
    assert "undefined on 3" in c["excluded"]["niqe"]
    # on sources it never saw, the learned detector is eligible
    c = select_detector(summary, _ranking(learned_cnn=3.0, niqe=1.0, teng=1.0), ["levin"])
    assert c["metric"] == "learned_cnn" and c["policy"] == "fixed"


def test_without_a_policy_comparison_the_rule_falls_back_to_the_papers_choice():
    c = select_detector([{"metric": "s3", "images_undefined": 0}, {"metric": "teng", "images_undefined": 0}],
                        _ranking(s3=1.0, teng=2.0), ["demo"])
    assert (c["metric"], c["policy"]) == ("teng", "fixed") and "no policy comparison" in c["policy_reason"]


POLICY = {"name": "relative", "method": "m", "min_blur_px": 2.0, "ratio": 0.6, "percentile": 90.0,
          "balanced_accuracy": 0.9, "held_out": {"demo": {"policy": "relative", "sharp": 3, "blurry": 2, "tpr": 1.0,
                                                          "tnr": 0.5, "balanced_accuracy": 0.75, "ratio": 0.55}}}
SELECTION = {"rule": "r", "policy_reason": "p", "excluded": {"learned_cnn": "trained"},
             "candidates": [{"metric": "teng", "fixed_loso_worst": 0.5, "relative_loso_worst": 0.8,
                             "consistency": 1.1}]}


def test_policy_and_selection_round_trip_and_bad_values_are_refused():
    base = {"schema": "blurbench.detector.v1", "metric": "teng", "lower_better": False, "threshold": 0.1}
    d = DetectorFile.from_dict({**base, "threshold_policy": POLICY, "selection": SELECTION})
    assert DetectorFile.from_json(d.to_json()).to_dict() == d.to_dict()
    assert d.to_dict()["threshold_policy"]["ratio"] == 0.6
    for bad, match in ((dict(POLICY, ratio=1.5), "ratio"), (dict(POLICY, name="adaptive"), "fixed or relative"),
                       (dict(POLICY, window=3), "unknown key"), ({**POLICY, "name": "fixed"}, "unknown key"),
                       (dict(POLICY, held_out={"demo": {"policy": "relative"}}), "exactly")):
        with pytest.raises(DataFormatError, match=match):
            DetectorFile.from_dict({**base, "threshold_policy": bad})
    with pytest.raises(DataFormatError, match="selection"):
        DetectorFile.from_dict({**base, "selection": {"rule": "r"}})


def test_the_committed_detector_is_what_the_rule_picks_from_the_committed_study():
    """reports/study/detector.json agrees with reports/study/detection.csv + ranking.csv under the rule (so
    neither was edited by hand), and the package copy is the same file."""
    det = json.loads((ROOT / "reports" / "study" / "detector.json").read_text())
    assert det == json.loads((ROOT / "blurbench" / "data" / "detector_default.json").read_text())
    with open(ROOT / "reports" / "study" / "detection.csv", newline="") as f:
        summary = [{k: (float(v) if k.endswith(("worst", "undefined")) and v not in ("",) else v)
                    for k, v in r.items()} for r in csv.DictReader(f)]
    summary = [{k: v for k, v in r.items() if v != ""} for r in summary]
    with open(ROOT / "reports" / "study" / "ranking.csv", newline="") as f:
        ranking = [dict(r, n=int(r["n"]) if r["n"] else 0) for r in csv.DictReader(f)]
    c = select_detector(summary, ranking, det["data"])
    assert c["metric"] == det["metric"] and c["policy"] == det["threshold_policy"]["name"]
    assert det["selection"]["rule"] == SELECTION_RULE
    ho = det["threshold_policy"]["held_out"]
    assert min(v["balanced_accuracy"] for v in ho.values()) == pytest.approx(
        next(float(r[f"{c['policy']}_loso_worst"]) for r in summary if r["metric"] == c["metric"]))
    assert all(math.isfinite(v["balanced_accuracy"]) for v in ho.values())


def test_selection_stability_counts_how_often_the_rule_picks_each_metric():
    from blurbench.metrics.rank import selection_stability

    clear, ctx_clear = _two_scenes()
    rng = np.random.default_rng(1)
    noisy = {k: (s * rng.uniform(0.5, 1.5, len(s)), b * rng.uniform(0.7, 1.9, len(b))) for k, (s, b) in clear.items()}
    ctx_noisy = {k: np.concatenate(v) for k, v in noisy.items()}
    study = {"summary": [_row("teng", 0.5, 1.0), _row("tenv", 0.5, 0.7)],
             "policy_inputs": {"teng": (clear, ctx_clear), "tenv": (noisy, ctx_noisy)}}
    st = selection_stability(study, _ranking(teng=1.0, tenv=2.0), ["demo"], n_boot=40, seed=0)
    assert st["teng"] == {"chosen": 1.0, "resamples": 40} and "tenv" not in st
    assert selection_stability({"summary": [], "policy_inputs": {}}, [], ["demo"]) == {}

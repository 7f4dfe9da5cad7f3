"""Detector study v2 (issue 13, parts 1–2): graded pairs with noise / JPEG on both sides, and the statistics a
detector user needs, each checked against an independent computation (brute-force pair counting, enumeration of
every threshold, the thin-lens and pinhole formulas)."""

from __future__ import annotations

import csv
import itertools
import json
import math

import cv2
import numpy as np
import pytest

from blurbench.cli import build_parser
from blurbench.datasets.base import Frame, Intrinsics, Sequence
from blurbench.geometry import make_T
from blurbench.metrics import REGISTRY, register_metric
from blurbench.metrics.detector import DetectorFile
from blurbench.metrics.rank import (labels_from_frame_lists, load_labels, load_pairs, rank_metrics,
                                    write_labels)
from blurbench.metrics.study import (detection_limit, false_blurry_rates, max_balanced_accuracy, operating_points,
                                     rates_at, roc_auc, threshold_keeping_sharp, threshold_transfer)
from blurbench.synth import SynthConfig, synthesize
from blurbench.synth.noise import jpeg_roundtrip
from blurbench.synth.pipeline import PAIR_GRADE_COLUMNS, pair_grade

if "test_v2_lapvar" not in REGISTRY:
    @register_metric("test_v2_lapvar", lower_better=False, score_range=(0, None), input="grey", family="sharpness",
                     citation="variance of the Laplacian (test metric)", min_size=8)
    def _lapvar(x):
        return float(cv2.Laplacian(x, cv2.CV_64F).var())

FX = 60.0
W, H = 64, 48
DEPTH_M = 2.0
SPEED_M_S = 3.0  # camera translation along x: 90 px/s, 3 px per frame interval


def _texture(seed=0):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, size=(H // 4 + 1, W // 4 + 1, 3), dtype=np.uint8)
    return cv2.resize(base, (W, H), interpolation=cv2.INTER_NEAREST)


def _plane_sequence(n=18, fps=30.0) -> Sequence:
    """A fronto-parallel plane at DEPTH_M seen by a camera translating along x at SPEED_M_S: every point's image
    moves at FX·SPEED/DEPTH px/s, so the blur-path length of an exposure E is FX·SPEED·E/DEPTH exactly (while the
    exposure stays inside the sequence: the frames used start at 2 and end 4 frames before the last)."""
    K = Intrinsics(W, H, FX, FX, (W - 1) / 2, (H - 1) / 2)
    frames = []
    for i in range(n):
        im = _texture(i)
        d = np.full((H, W), DEPTH_M, dtype=np.float32)
        T = make_T(np.eye(3), np.array([SPEED_M_S * i / fps, 0.0, 0.0]))
        frames.append(Frame(i, i / fps, K, f"{i:06d}", rgb_loader=(lambda im=im: im.copy()),
                            depth_loader=(lambda d=d: d.copy()), T_wc=T))
    return Sequence("plane", "memory", frames)


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    out = tmp_path_factory.mktemp("graded") / "pairs"
    cfg = SynthConfig(pairs=True, subframes=5, pair_amounts=(1.0, 4.0), pair_types=("motion", "defocus"),
                      pair_conditions=("clean", "noise", "jpeg"), start=2, max_frames=12, focus_m=1.0,
                      preview=False, seed=4)
    seq = _plane_sequence()
    synthesize(seq, cfg, out, progress=False)
    rows = list(csv.DictReader(open(out / "pairs.csv")))
    return seq, cfg, out, rows


def test_graded_pairs_csv_columns_and_cycle(graded):
    seq, cfg, out, rows = graded
    assert list(rows[0])[-len(PAIR_GRADE_COLUMNS):] == list(PAIR_GRADE_COLUMNS)
    assert {"source", "blur_type", "blur_amount_px", "amount_px", "noise", "jpeg_quality"} <= set(rows[0])
    assert len(rows) == 12  # 2 amounts x 2 types x 3 conditions, each once
    combos = {(r["blur_type"], float(r["amount_px"]), r["condition"]) for r in rows}
    assert combos == set(itertools.product(("motion", "defocus"), (1.0, 4.0), ("clean", "noise", "jpeg")))
    for r in rows:
        assert r["source"] == "plane" and r["sensor_sides"] == "both"
        assert r["noise"] == ("1" if r["condition"] == "noise" else "0")
        assert r["jpeg_quality"] == ("75" if r["condition"] == "jpeg" else "")
    assert pair_grade(cfg, 2) == pair_grade(cfg, 2 + 12) and pair_grade(cfg, 2) != pair_grade(cfg, 3)


def test_graded_motion_has_the_requested_blur_path_length(graded):
    seq, cfg, out, rows = graded
    for r in (r for r in rows if r["blur_type"] == "motion"):
        want = float(r["amount_px"])
        assert float(r["motion_path_px"]) == pytest.approx(want, rel=0.011)
        assert float(r["blur_amount_px"]) == pytest.approx(want, rel=0.011)
        # independent of the code's path measure: the pinhole image speed times the exposure
        analytic = FX * SPEED_M_S * float(r["exposure_s"]) / DEPTH_M
        assert analytic == pytest.approx(want, rel=0.011)


def test_graded_defocus_has_the_requested_coc_radius(graded):
    seq, cfg, out, rows = graded
    man = json.loads((out / "manifest.json").read_text())
    f = cfg.focal_length_mm / 1000.0
    for rec in (r for r in man["frames"] if r["blur_type"] == "defocus"):
        n = rec["f_number"]
        # thin lens: c_px = fx·f / (N·(d_f − f)) · |d − d_f| / d ; radius = c/2 (constant depth: the mean)
        radius = FX * f / (n * (cfg.focus_m - f)) * abs(DEPTH_M - cfg.focus_m) / DEPTH_M / 2.0
        assert radius == pytest.approx(rec["amount_px"], rel=1e-6)
        assert rec["exposure_s"] == 0.0


def test_sensor_conditions_apply_to_both_images(graded):
    seq, cfg, out, rows = graded
    for r in rows:
        sharp = cv2.cvtColor(cv2.imread(str(out / r["sharp"])), cv2.COLOR_BGR2RGB)
        frame = seq[int(r["source_frame"].split(":")[1])].rgb()
        if r["condition"] == "clean":  # zero blur, no sensor treatment: the real frame itself
            assert np.array_equal(sharp, frame)
        elif r["condition"] == "jpeg":  # the same JPEG as the blurry side
            assert np.array_equal(sharp, jpeg_roundtrip(frame, 75))
        else:  # Poisson–Gaussian noise on the sharp side too
            assert np.abs(sharp.astype(int) - frame).mean() > 0.5
        assert r["blur"].endswith(".png")


def test_graded_options_are_validated():
    with pytest.raises(ValueError, match="pairs=True"):
        SynthConfig(pair_amounts=(1.0,))
    with pytest.raises(ValueError, match="condition"):
        SynthConfig(pairs=True, pair_conditions=("fog",))
    with pytest.raises(ValueError, match="positive"):
        SynthConfig(pairs=True, pair_amounts=(0.0,))


# ------------------------------------------------------------------------------------------- statistics


def _auc_brute(s, b):
    return np.mean([1.0 if x > y else (0.5 if x == y else 0.0) for x in s for y in b])


def test_roc_auc_equals_pair_counting_with_ties():
    rng = np.random.default_rng(0)
    for _ in range(20):
        s = rng.integers(0, 6, size=rng.integers(1, 15)).astype(float)
        b = rng.integers(0, 6, size=rng.integers(1, 15)).astype(float)
        assert roc_auc(s, b) == pytest.approx(_auc_brute(s, b), abs=1e-12)
    assert roc_auc(np.array([2.0, 3.0]), np.array([0.0, 1.0])) == 1.0
    assert math.isnan(roc_auc(np.array([]), np.array([1.0])))


def test_max_balanced_accuracy_equals_enumeration():
    rng = np.random.default_rng(1)
    for _ in range(20):
        s = rng.normal(1, 1, size=rng.integers(2, 12)).round(1)
        b = rng.normal(0, 1, size=rng.integers(2, 12)).round(1)
        # every threshold that can split the pooled scores differently: below all, at each value (score > value)
        best = max(((np.mean(s > c) + np.mean(b <= c)) / 2 for c in np.r_[-np.inf, np.concatenate([s, b])]))
        got = max_balanced_accuracy(s, b)
        assert got["balanced_accuracy"] == pytest.approx(best)
        r = rates_at(s, b, got["threshold"])
        assert r["balanced_accuracy"] == pytest.approx(best)
        assert got["auc"] == pytest.approx(_auc_brute(s, b))
    op = operating_points(np.array([1.0, 2.0]), np.array([0.0]))
    assert op.tpr[0] == 1.0 and op.tnr[0] == 0.0 and op.tpr[-1] == 0.0 and op.tnr[-1] == 1.0


def test_detection_limit_on_constructed_scores():
    sharp = np.arange(10, 20, dtype=float)  # 10..19: keeping 90 % sharp means the cut sits between 10 and 11
    assert threshold_keeping_sharp(sharp) == pytest.approx(10.5)
    blur = {0.5: np.array([9.0, 12, 13, 14]),  # 1 of 4 at or below the cut
            1.0: np.r_[np.full(9, 5.0), 15.0],  # 9 of 10 detected
            2.0: np.r_[np.full(8, 5.0), 15.0, 16.0],  # 8 of 10: a dip
            4.0: np.full(5, 1.0), 8.0: np.full(5, 0.0)}
    lim = detection_limit(sharp, blur)
    assert lim["detected"] == {0.5: 0.25, 1.0: 0.9, 2.0: 0.8, 4.0: 1.0, 8.0: 1.0}
    assert lim["limit_px"] == 4.0  # from 4 px on every amount is detected; 1 px alone does not count
    assert math.isnan(detection_limit(sharp, {1.0: np.array([15.0])})["limit_px"])


def test_threshold_transfer_leave_one_source_out_toy():
    # source A separates at 0.5, source B is A shifted by +10 (another camera's score scale), C has blurry only
    a = (np.array([1.0, 1.0, 1.0]), np.array([0.0, 0.0, 0.0]))
    b = (a[0] + 10, a[1] + 10)
    c = (np.zeros(0), np.array([5.0, 20.0]))
    rows = threshold_transfer({"A": a, "B": b, "C": c})
    get = {(r["calibrated_on"], r["tested_on"]): r for r in rows}
    assert set(get) == {("A", "B"), ("A", "C"), ("B", "A"), ("B", "C"), ("all but A", "A"), ("all but B", "B"),
                        ("all but C", "C")}
    assert get[("A", "B")]["balanced_accuracy"] == 0.5  # everything of B called sharp
    assert get[("A", "B")]["tpr"] == 1.0 and get[("A", "B")]["tnr"] == 0.0
    assert get[("B", "A")]["tnr"] == 1.0 and get[("B", "A")]["tpr"] == 0.0
    assert get[("A", "C")]["tnr"] == 0.0 and math.isnan(get[("A", "C")]["balanced_accuracy"])
    assert get[("B", "C")]["tnr"] == 0.5  # 5 called blurry, 20 called sharp
    # held-out A: calibrated on B + C pooled (sharp 11 x3; blurry 10 x3, 5, 20): the best cut is between 10 and 11
    assert get[("all but A", "A")]["threshold"] == pytest.approx(10.5)
    assert get[("all but A", "A")]["balanced_accuracy"] == 0.5


def test_false_blurry_rates_at_the_clean_threshold():
    rb = false_blurry_rates(np.array([10.0, 11, 12]), np.array([0.0, 1, 2]),
                            {"noise": np.array([3.0, 8.0, 11.0, 12.0]), "jpeg": np.array([12.0])})
    assert rb["threshold"] == pytest.approx(6.0)
    assert rb["false_blurry"] == {"clean": 0.0, "noise": 0.25, "jpeg": 0.0}


# ------------------------------------------------------------------------------------------- real-data loaders


def test_levin_layout_and_labels(tmp_path):
    root = tmp_path / "levin"
    (root / "gt").mkdir(parents=True)
    img = _texture(1)
    for name in ("gt/im1.png", "gt/im2.png", "im1_kernel1_img.png", "im2_kernel3_img.png"):
        cv2.imwrite(str(root / name), img)
    pairs = load_pairs(root)
    assert [(p.name, p.sharp.name, p.blur_type, p.source) for p in pairs] == [
        ("im1_kernel1_img", "im1.png", "camera_shake", "levin"), ("im2_kernel3_img", "im2.png", "camera_shake",
                                                                  "levin")]
    (tmp_path / "blurry").mkdir()
    cv2.imwrite(str(tmp_path / "blurry" / "x.png"), img)
    lab = load_labels(f"blurry={tmp_path / 'blurry'}")
    assert [(x.label, x.source) for x in lab] == [("blurry", f"{tmp_path.name}/blurry")]
    # frame lists: sharp when listed sharp, blurry when a keyframe not listed sharp, else unlabelled
    (tmp_path / "sharp.txt").write_text("0000\n0045\n")
    (tmp_path / "kf.txt").write_text("0000\n0030\n0045\n")
    imgs = [root / "gt" / "im1.png", root / "gt" / "im2.png", root / "im1_kernel1_img.png"]
    got = labels_from_frame_lists(imgs, [0, 30, 57], tmp_path / "sharp.txt", tmp_path / "kf.txt", "tum")
    assert [(x.path.name, x.label) for x in got] == [("im1.png", "sharp"), ("im2.png", "blurry")]
    csv_path = write_labels(tmp_path / "labels.csv", got)
    assert [(x.path.name, x.label, x.source) for x in load_labels(csv_path)] == [("im1.png", "sharp", "tum"),
                                                                                 ("im2.png", "blurry", "tum")]


def test_rank_metrics_writes_the_detector_study(graded, tmp_path):
    seq, cfg, out, rows = graded
    pairs = load_pairs(out)
    extra_dir = tmp_path / "real_blurry"
    extra_dir.mkdir()
    for k in range(3):
        cv2.imwrite(str(extra_dir / f"b{k}.png"), cv2.GaussianBlur(_texture(k), (0, 0), 3))
    labelled = load_labels(f"blurry={extra_dir}")
    res = rank_metrics(pairs, tmp_path / "study", metrics=["test_v2_lapvar"], n_boot=50, cache=None, progress=False,
                       labelled=labelled)
    st = tmp_path / "study"
    for name in ("detection.csv", "detection.md", "by_source.csv", "by_amount.csv", "transfer.csv", "robustness.csv",
                 "timing.csv", "roc_by_source.png", "accuracy_vs_amount.png", "transfer.png", "detector.json"):
        assert (st / name).is_file(), name
    summ = next(csv.DictReader(open(st / "detection.csv")))
    assert int(summ["images_sharp"]) == 12 and int(summ["images_blurry"]) == 15
    assert 0.5 <= float(summ["auc"]) <= 1.0
    timing = list(csv.DictReader(open(st / "timing.csv")))
    assert {(r["width"], r["height"]) for r in timing} == {("320", "240"), ("640", "480")}
    assert all(float(r["ms"]) > 0 for r in timing)
    rob = {r["condition"] for r in csv.DictReader(open(st / "robustness.csv"))}
    assert rob == {"clean", "noise", "jpeg"}
    amounts = {(r["blur_type"], float(r["amount_px"])) for r in csv.DictReader(open(st / "by_amount.csv"))}
    assert ("motion", 4.0) in amounts and ("all", 1.0) in amounts
    det = DetectorFile.load(st / "detector.json")
    assert set(det.sources) == {"plane", f"{tmp_path.name}/real_blurry"}
    assert det.sources[f"{tmp_path.name}/real_blurry"]["sharp"] == 0
    assert det.sources[f"{tmp_path.name}/real_blurry"]["balanced_accuracy"] is None
    # held out "plane", the rest has no sharp image to calibrate on: only the blurry source is held out
    assert set(det.transfer["held_out"]) == {f"{tmp_path.name}/real_blurry"}
    # one source with both classes: no policy comparison, so the paper's choice at its fixed threshold, said so
    assert det.threshold_policy["name"] == "fixed" and "no policy comparison" in det.selection["policy_reason"]
    assert not (st / "policy_transfer.csv").read_text().strip().splitlines()[1:]
    assert res["detection"][0]["metric"] == "test_v2_lapvar"
    groups = {r["group"] for r in csv.DictReader(open(st / "ranking_by_group.csv"))}
    assert {"amount_px=1", "amount_px=4", "condition=noise", "blur_type=motion,amount_px=4"} <= groups


def test_cli_options_have_help():
    p = build_parser()
    sub = next(a for a in p._actions if a.__class__.__name__ == "_SubParsersAction")
    syn = sub.choices["synthesize"].format_help()
    for flag in ("--pair-amounts", "--pair-conditions", "--pair-max-exposure"):
        assert flag in syn
    rk = sub.choices["rank-metrics"].format_help()
    assert "--labels" in rk and "--no-timing" in rk and "LABEL=DIR|CSV" in rk
    acts = {a.option_strings[0]: a for a in sub.choices["rank-metrics"]._actions if a.option_strings}
    assert acts["--labels"].help and acts["--no-timing"].help


def test_detector_file_sources_and_transfer_round_trip():
    from blurbench.errors import DataFormatError

    rates = {"sharp": 3, "blurry": 0, "tpr": 1.0, "tnr": math.nan, "balanced_accuracy": math.nan}
    det = DetectorFile("test_v2_lapvar", False, 12.5, sources={"a": rates},
                       transfer={"method": "loo", "held_out": {"a": {"threshold": 3.0, **rates}}})
    text = det.to_json()
    back = DetectorFile.from_json(text)
    assert back.to_json() == text and back.sources["a"]["tnr"] is None
    bad = json.loads(text)
    bad["transfer"]["held_out"]["a"]["sharp"] = -1
    with pytest.raises(DataFormatError, match=r"transfer\.held_out\.a\.sharp"):
        DetectorFile.from_dict(bad, source="x.json")


def test_conditions_without_amounts_keep_the_configured_exposure(tmp_path):
    cfg = SynthConfig(pairs=True, subframes=3, exposure=0.5, pair_types=("motion",), pair_conditions=("clean", "jpeg"),
                      start=2, max_frames=2, preview=False)
    synthesize(_plane_sequence(6), cfg, tmp_path / "p", progress=False)
    rows = list(csv.DictReader(open(tmp_path / "p" / "pairs.csv")))
    assert [r["condition"] for r in rows] == ["clean", "jpeg"] and all(r["amount_px"] == "" for r in rows)
    assert all(float(r["exposure_s"]) == pytest.approx(0.5 / 30.0, abs=1e-6) for r in rows)
    assert all(float(r["blur_amount_px"]) == pytest.approx(FX * SPEED_M_S * 0.5 / 30.0 / DEPTH_M, rel=1e-3)
               for r in rows)


def test_exposure_search_converges_when_the_speed_changes():
    from blurbench.synth.pipeline import exposure_for_path, motion_path_px

    fps, n = 30.0, 20
    K = Intrinsics(W, H, FX, FX, (W - 1) / 2, (H - 1) / 2)
    # slow (0.005 m per frame) within a frame of frame 8, 60x faster outside: the path length is not proportional
    # to the exposure, and the plain step E <- E * target / length(E) alone would oscillate across the kinks
    x = [0.3 * (i - 7) - 0.005 if i < 7 else (0.005 * (i - 8) if i <= 9 else 0.005 + 0.3 * (i - 9)) for i in range(n)]
    frames = [Frame(i, i / fps, K, f"{i:06d}", rgb_loader=lambda: np.zeros((H, W, 3), np.uint8),
                    T_wc=make_T(np.eye(3), np.array([x[i], 0.0, 0.0]))) for i in range(n)]
    seq = Sequence("jump", "memory", frames)
    depth = np.full((H, W), DEPTH_M)
    t = 8 / fps
    for target in (0.3, 5.0, 20.0):  # inside the slow stretch, just across the jump, well beyond it
        E, P = exposure_for_path(seq, depth, K.K, seq.pose_at(t), t, target, 1 / fps, 16 / fps)
        assert P == pytest.approx(target, rel=0.011)
        assert motion_path_px(seq, depth, K.K, seq.pose_at(t), t, E, 1 / fps) == pytest.approx(P)
    E, P = exposure_for_path(seq, depth, K.K, seq.pose_at(t), t, 1e4, 1 / fps, 2 / fps)  # out of reach: capped
    assert E == pytest.approx(2 / fps) and P < 1e4

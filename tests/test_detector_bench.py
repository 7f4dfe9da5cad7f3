"""``blurbench bench detectors`` (issue 13 part 4): the detector files built from a study, the rank statistics
(Spearman with ties, the exact permutation test, the critical values), the rows handed to ``bench slam``, and the
aggregation / artefact from fake per-seed SLAM results (the runner monkeypatched: no SLAM runs here)."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from blurbench.errors import ConfigError, DataFormatError, DataMissingError
from blurbench.metrics.detector import DetectorFile
from blurbench.slam import bench as B
from blurbench.slam import detector_bench as D

REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------------------------------------------
# statistics


def test_average_ranks_and_spearman_with_ties_by_hand():
    assert D.average_ranks(np.array([1.0, 2.0, 2.0, 3.0])).tolist() == [1.0, 2.5, 2.5, 4.0]
    assert D.average_ranks(np.array([5.0, 1.0, 5.0, 5.0])).tolist() == [3.0, 1.0, 3.0, 3.0]
    # ranks x: 1, 2.5, 2.5, 4; y: 1, 3, 2, 4; centred: (-1.5, 0, 0, 1.5) · (-1.5, 0.5, -0.5, 1.5) = 4.5,
    # |x|² = 4.5, |y|² = 5  ->  rho = 4.5 / sqrt(22.5) = 3 / sqrt(10)
    assert D.spearman([1, 2, 2, 3], [1, 3, 2, 4]) == pytest.approx(3 / math.sqrt(10), abs=1e-12)
    assert D.spearman([1, 2, 3], [30, 20, 10]) == pytest.approx(-1.0)
    assert math.isnan(D.spearman([1, 2, 3], [4, 4, 4]))  # a constant side has no ranks to correlate
    with pytest.raises(ValueError, match="one length"):
        D.spearman([1, 2], [1, 2, 3])


def test_spearman_agrees_with_scipy_on_tied_data():
    stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(3)
    for _ in range(20):
        n = int(rng.integers(3, 12))
        x, y = rng.integers(0, 4, n).astype(float), rng.normal(size=n).round(1)
        want = stats.spearmanr(x, y).statistic
        got = D.spearman(x, y)
        assert (math.isnan(want) and math.isnan(got)) or got == pytest.approx(want, abs=1e-12)


def test_the_permutation_p_value_of_known_cases():
    # a perfect ordering of 4: only the identity and its reverse reach |rho| = 1 among the 24 orderings
    r = D.permutation_p_value([1, 2, 3, 4], [10, 20, 30, 40])
    assert r["rho"] == pytest.approx(1.0) and r["p_value"] == pytest.approx(2 / 24)
    assert r["p_one_sided"] == pytest.approx(1 / 24) and r["method"] == "exact: all 24 orderings"
    assert D.permutation_p_value([1, 2, 3, 4], [40, 30, 20, 10])["p_one_sided"] == pytest.approx(1 / 24)
    assert D.permutation_p_value([1, 2], [1, 2])["p_value"] is None  # n < 3
    # with ties: the orderings of y's values themselves, each ranked by scipy (an independent route)
    stats = pytest.importorskip("scipy.stats")
    x, y = [1.0, 2.0, 3.0, 4.0, 5.0], [2.0, 1.0, 1.0, 4.0, 3.0]
    obs = stats.spearmanr(x, y).statistic
    rhos = [stats.spearmanr(x, list(p)).statistic for p in itertools.permutations(y)]
    want = np.mean(np.abs(rhos) >= abs(obs) - 1e-12)
    assert D.permutation_p_value(x, y)["p_value"] == pytest.approx(want)


def test_critical_values_are_the_published_exact_ones():
    c6 = D.critical_rho(6)  # tables of the exact null distribution: 0.886 two-sided, 0.829 one-sided (alpha 0.05)
    assert c6["two_sided"] == pytest.approx(0.886, abs=5e-4) and c6["one_sided"] == pytest.approx(0.829, abs=5e-4)
    assert D.critical_rho(5)["two_sided"] == pytest.approx(1.0) and D.critical_rho(5)["one_sided"] == 0.9
    assert D.critical_rho(3)["two_sided"] is None  # 2/6 orderings reach |rho| = 1: nothing is significant
    assert D.critical_rho(8)["two_sided"] == pytest.approx(0.738, abs=5e-4)


def test_correlate_says_which_sign_a_working_proxy_gives():
    c = D.correlate([3.0, 2.0, 1.0, 0.5, 0.1, 0.0], [1.0, 2.0, 3.0, 4.0, 5.0, 6.0], "lower")
    assert c["rho"] == pytest.approx(-1.0) and c["proxy_direction"] and c["significant"]
    assert c["p_value"] == pytest.approx(2 / 720) and c["critical_rho_two_sided"] == pytest.approx(0.886, abs=5e-4)
    c = D.correlate([3.0, 2.0, 1.0], [1.0, 2.0, 3.0], "higher")
    assert not c["proxy_direction"] and not c["significant"]


# ----------------------------------------------------------------------------------------------------------------
# a study folder with hand-computable thresholds


def _write_study(root: Path) -> Path:
    """Three metrics ranked tenv > blur_effect > s3; two pairs-sources; a transfer table for tenv."""
    root.mkdir(parents=True, exist_ok=True)
    cols = "metric,accuracy,mean_improvement,sigma_delta,effect_size,consistency,n,pairs_undefined,lower_better\n"
    (root / "ranking.csv").write_text(cols + "tenv,100.0,1,1,3.0,3.0,3,0,False\n"
                                             "blur_effect,100.0,1,1,2.0,2.0,3,0,True\n"
                                             "s3,66.7,1,1,1.5,1.0,3,0,False\n"
                                             "lapv,,,,,,0,3,False\n")
    sc = ["pair,metric,sharp_score,blur_score,blur_type,blur_amount_px,source"]
    for m, sharp, blur in (("tenv", (3, 4, 5), (1, 2, 3.5)), ("blur_effect", (0.1, 0.2, 0.3), (0.25, 0.4, 0.5)),
                           ("s3", (0.5, 0.6, 0.7), (0.4, 0.65, 0.3)), ("lapv", ("", "", ""), ("", "", ""))):
        for k, (s, b) in enumerate(zip(sharp, blur)):
            sc.append(f"p{k},{m},{s},{b},motion,2.0,{'demo' if k < 2 else 'gopro_pairs'}")
    (root / "scores.csv").write_text("\n".join(sc) + "\n")
    (root / "transfer.csv").write_text(
        "metric,calibrated_on,tested_on,threshold,tpr,tnr,balanced_accuracy,sharp,blurry\n"
        "tenv,all but demo,demo,2.5,1.0,0.5,0.75,2,2\n"
        "tenv,all but gopro_pairs,gopro_pairs,3.0,1.0,,,1,0\n"
        "tenv,demo,gopro_pairs,2.5,1.0,1.0,1.0,1,1\n")
    (root / "detection.csv").write_text("metric,auc,max_balanced_accuracy,loso_worst,loso_worst_source\n"
                                        "tenv,0.9,0.83,0.75,demo\n")
    return root


def test_detector_files_carry_the_studys_figures_and_validate(tmp_path):
    st = D.read_study(_write_study(tmp_path / "study"))
    assert [r["metric"] for r in st.ranking] == ["tenv", "blur_effect", "s3"] and st.pairs == 3
    dets = D.study_detectors(st, top=3, learned=False)
    paths = [D.write_detector(d, tmp_path / "det") for d in dets]
    files = [DetectorFile.load(p) for p in paths]  # validates every field against the registry
    tenv, be, _ = files
    # higher = sharper: sharp (3, 4, 5) vs blurry (1, 2, 3.5); the first cut of the best balanced accuracy (5/6)
    # lies between 2 and 3
    assert tenv.threshold == pytest.approx(2.5) and tenv.blurry_when == "below"
    assert tenv.calibration.balanced_accuracy == pytest.approx(5 / 6) and tenv.calibration.pairs == 3
    assert (tenv.consistency, tenv.accuracy, tenv.effect_size) == (3.0, 100.0, 3.0)
    assert tenv.data == ("demo", "gopro_pairs") and tenv.sources is None
    assert tenv.transfer["held_out"] == {
        "demo": {"threshold": 2.5, "sharp": 2, "blurry": 2, "tpr": 1.0, "tnr": 0.5, "balanced_accuracy": 0.75},
        "gopro_pairs": {"threshold": 3.0, "sharp": 1, "blurry": 0, "tpr": 1.0, "tnr": None,
                        "balanced_accuracy": None}}
    # lower = sharper: sharp (0.1, 0.2, 0.3) vs blurry (0.25, 0.4, 0.5) -> blurry above 0.35
    assert be.threshold == pytest.approx(0.35) and be.blurry_when == "above" and be.transfer is None
    assert dets[0].auc == 0.9 and dets[0].loso_worst == 0.75 and dets[1].auc is None
    assert [d.study_rank for d in dets] == [1, 2, 3]
    # content-addressed: the same calibration is the same file, a different one a new name
    assert D.write_detector(dets[0], tmp_path / "det") == paths[0]
    assert len({p.name for p in paths}) == 3 and paths[0].name.startswith("tenv-")


def test_the_committed_studys_detector_is_rebuilt_as_rank_metrics_wrote_it(tmp_path):
    study = REPO / "reports" / "study"
    ref = DetectorFile.load(study / "detector.json")
    st = D.read_study(study)
    rank = next(k for k, r in enumerate(st.ranking, start=1) if r["metric"] == ref.metric)
    mine = D._from_study(st, ref.metric, rank).file
    assert (mine.metric, mine.threshold, mine.calibration, mine.consistency, mine.accuracy, mine.data) == (
        ref.metric, ref.threshold, ref.calibration, ref.consistency, ref.accuracy, ref.data)
    assert mine.created == ref.created  # the study's time: the file's bytes do not change between invocations
    pick = ("name", "ratio", "percentile", "held_out")  # the policy the study chose, at this metric's own ratio
    assert {k: mine.threshold_policy.get(k) for k in pick} == {k: ref.threshold_policy.get(k) for k in pick}
    # the study's own detector joins the top by consistency when it is not among them
    dets = D.study_detectors(st, top=2, learned=False)
    assert [d.metric for d in dets][:2] == [r["metric"] for r in st.ranking[:2]]
    assert ref.metric in [d.metric for d in dets]
    assert all(d.file.threshold_policy["name"] == ref.threshold_policy["name"] for d in dets)


def test_the_learned_detector_takes_its_sidecars_threshold_when_the_study_did_not_score_it(tmp_path):
    from blurbench.metrics import REGISTRY

    if D.LEARNED not in REGISTRY or not REGISTRY[D.LEARNED].available()[0]:
        pytest.skip("learned_cnn is not runnable here (onnxruntime or the shipped model missing)")
    from blurbench.metrics.learned import MODEL_FILE, read_sidecar

    st = D.read_study(_write_study(tmp_path / "study"))
    dets = D.study_detectors(st, top=1, learned=True)
    assert [d.metric for d in dets] == ["tenv", D.LEARNED]
    lrn = dets[1]
    f = DetectorFile.load(D.write_detector(lrn, tmp_path / "det"))
    best = read_sidecar(MODEL_FILE)["validation"]["best"]
    assert lrn.calibrated_on == "sidecar" and f.threshold == best["threshold"] and f.calibration is None
    assert f.consistency is None and lrn.study_rank is None and "validation" in lrn.note


def test_bad_studies_are_refused_with_what_is_missing(tmp_path):
    with pytest.raises(DataMissingError, match="no ranking.csv"):
        D.read_study(tmp_path)
    st = D.read_study(_write_study(tmp_path / "s"))
    with pytest.raises(DataFormatError, match="top 5 metrics but the study ranks 3"):
        D.study_detectors(st, top=5, learned=False)
    with pytest.raises(ConfigError, match="nothing to benchmark"):
        D.study_detectors(st, top=0, learned=False)
    (tmp_path / "s" / "ranking.csv").write_text("metric,consistency\ntenv,1\n")
    with pytest.raises(DataFormatError, match="missing column"):
        D.read_study(tmp_path / "s")


# ----------------------------------------------------------------------------------------------------------------
# rows and the benchmark (SLAM runner faked)


def test_rows_name_each_detector_and_set_the_slam_config_key(tmp_path):
    from blurbench.config import build_config
    from blurbench.slam.config import SlamConfig

    st = D.read_study(_write_study(tmp_path / "study"))
    dets = D.study_detectors(st, top=2, learned=False)
    paths = [D.write_detector(d, tmp_path / "det") for d in dets]
    rows = D.detector_rows(dets, paths)
    assert [r.name for r in rows] == ["detector tenv", "detector blur_effect"]
    assert all(r.kind == "ours" and r.input == "blurred" for r in rows)
    assert rows[0].options == {"frontend.detector": str(paths[0].resolve())}
    cfg = build_config(SlamConfig, rows[0].options)  # the key is the SLAM config's
    assert cfg.frontend.detector == str(paths[0].resolve())
    fixed = D.detector_rows(dets, paths, "fixed")
    assert fixed[1].name == "detector blur_effect fixed" and fixed[1].options["frontend.threshold_policy"] == "fixed"
    assert build_config(SlamConfig, fixed[1].options).frontend.threshold_policy == "fixed"
    with pytest.raises(ConfigError, match="names of their own"):
        B.bench_slam(("kitchen-fast",), extra_rows=(B.Row("default", "ours"),), work=tmp_path, write=False,
                     progress=None)


ATE = {"tenv": 0.020, "blur_effect": 0.030, "s3": 0.040}
"""Fake ATE per detector: lower for higher consistency (rho = -1)."""


def _fake_runner(calls):
    def run(kind, seq_path, out, options):
        calls.append(options)
        seed = options["seed"]
        det = options.get("frontend.detector")
        metric = json.loads(Path(det).read_text())["metric"] if det else options.get("blur_handling", "default")
        ate = ATE.get(metric, 0.05) + 0.001 * seed
        psnr = 25.0 - 100 * ATE.get(metric, 0.05) + 0.1 * seed
        return {"ate_rmse_m": ate, "ate_sim3_rmse_m": ate, "heldout_psnr_db": psnr, "fps": 1.0,
                "classes": {"sharp": 10, "deblurred": 2 + seed}}
    return run


def test_the_benchmark_aggregates_correlates_writes_and_reuses(tmp_path, monkeypatch):
    calls: list = []
    monkeypatch.setattr(B, "make_input", lambda *a, **k: tmp_path / "input")
    monkeypatch.setattr(B, "run_isolated", _fake_runner(calls))
    study = _write_study(tmp_path / "study")
    kw = dict(top=3, learned=False, seeds=2, work=tmp_path / "w", out_dir=tmp_path / "bench", progress=None)
    p = D.bench_detectors(study, **kw)
    assert len(calls) == 5 * 2  # default, off, three detectors; two seeds
    assert {c.get("blur_handling") for c in calls} == {None, "off"}
    assert [d["metric"] for d in p["detectors"]] == ["tenv", "blur_effect", "s3"]
    tenv = p["detectors"][0]
    assert tenv["ate"]["mean"] == pytest.approx(0.0205) and tenv["ate"]["spread"] == pytest.approx(0.001 / 2 ** 0.5)
    assert tenv["classes"] == {"sharp": 20, "deblurred": 5} and tenv["consistency"] == 3.0 and tenv["auc"] == 0.9
    assert [r["row"] for r in p["reference"]] == ["default", "off"]
    assert p["ate"] == "ate_sim3_rmse_m" and p["suite"] == "kitchen-fast"
    ca, cp = p["correlations"]["ate_sim3_rmse_m"], p["correlations"]["heldout_psnr_db"]
    assert ca["rho"] == pytest.approx(-1.0) and ca["n"] == 3 and ca["proxy_direction"]
    assert ca["p_value"] == pytest.approx(2 / 6) and not ca["significant"]
    assert cp["rho"] == pytest.approx(1.0) and cp["proxy_direction"]
    art = json.loads((tmp_path / "bench" / "detectors-slam.json").read_text())
    assert art["environment"]["machine"]["cores"] and art["detectors"][2]["metric"] == "s3"
    md = (tmp_path / "bench" / "detectors-slam.md").read_text()
    assert "| tenv | 1 | 3.000 |" in md and "2.050 ± 0.071" in md and "*off*" in md and "0.886" in md
    assert (tmp_path / "bench" / "detectors-slam.png").stat().st_size > 1000
    # a rerun with the same work folder reuses every finished run
    calls.clear()
    again = D.bench_detectors(study, **{**kw, "out_dir": tmp_path / "bench2"})
    assert not calls and again["correlations"] == p["correlations"]


def test_the_cli_quick_run_uses_one_seed_and_the_top_two(tmp_path, monkeypatch, capsys):
    from blurbench.cli import main

    calls: list = []
    monkeypatch.setattr(B, "make_input", lambda *a, **k: tmp_path / "input")
    monkeypatch.setattr(B, "run_isolated", _fake_runner(calls))
    import blurbench.artifacts

    monkeypatch.setattr(blurbench.artifacts, "write_artifact", lambda *a, **k: pytest.fail("--quick wrote an artefact"))
    study = _write_study(tmp_path / "study")
    assert main(["bench", "detectors", "--study", str(study), "--no-learned", "--quick", "-q",
                 "--work", str(tmp_path / "w")]) == 0
    out = capsys.readouterr().out
    assert len(calls) == 4 and {c["seed"] for c in calls} == {0}  # default, off, tenv, blur_effect; seed 0
    assert "| tenv |" in out and "| s3 |" not in out
    with pytest.raises(SystemExit) as e:
        main(["bench", "detectors", "--help"])
    assert e.value.code == 0 and "--threshold-policy" in capsys.readouterr().out

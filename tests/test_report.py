"""``blurbench report``: leaderboard files, paper reference labelling, baseline regression check, suites."""

from __future__ import annotations

import json
import re

import pytest
import yaml

from blurbench.cli import main
from blurbench.evaluation import report as rep


def _suite(tmp_path, tum_groundtruth_dir):
    suite = {"jobs": [
        {"name": "tum/fr1_xyz-rgbdslam", "kind": "eval", "alignment": "se3",
         "est": str(tum_groundtruth_dir / "freiburg1_xyz-rgbdslam.txt"),
         "gt": str(tum_groundtruth_dir / "freiburg1_xyz-groundtruth.txt")},
        {"name": "synth/demo", "kind": "synthesize", "seq": "demo",
         "seq_options": {"width": 48, "height": 36, "num_frames": 3}, "subframes": 3, "exposure": 1.0,
         "preview": False},
        {"name": "absent", "kind": "eval", "est": "{shared}/nope.txt", "gt": "{shared}/nope.txt"},
    ]}
    p = tmp_path / "suite.yaml"
    p.write_text(yaml.safe_dump(suite))
    return p


def test_suite_leaderboard_and_baseline(tmp_path, tum_groundtruth_dir, capsys):
    suite = _suite(tmp_path, tum_groundtruth_dir)
    site, base = tmp_path / "site", tmp_path / "baseline.json"
    args = ["-q", "report", "--suite", str(suite), "--work", str(tmp_path / "work"), "--out", str(site),
            "--baseline", str(base)]
    assert main(args + ["--update-baseline"]) == 0
    md = (site / "leaderboard.md").read_text()
    assert "tum/fr1_xyz-rgbdslam" in md and "synth/demo" in md
    assert "reported by the authors, not measured here" in md and "0.336" in md  # paper figures, labelled
    assert "mean over 19 sequences" in md  # Table ate_mean: TUM ATE is the mean over 19 sequences
    assert "## Trajectories — data of unspecified kind" in md  # an eval job without data_kind
    assert "## Renderings — synthetic data" in md
    assert "ATE RMSE (mm)" in md and "| 13.470 |" in md  # rgbdslam on fr1_xyz: 0.013470 m, in millimetres
    page = (site / "index.html").read_text()
    assert "data:image/png;base64," in page and not re.search(r"(src|href)=['\"]https?://", page)
    b = json.loads(base.read_text())
    assert set(b) == {"tum/fr1_xyz-rgbdslam", "synth/demo"}
    assert main(args + ["--check"]) == 0
    assert "no regression" in capsys.readouterr().out
    # a worse figure beyond its tolerance fails the check, naming entry and figure
    b["tum/fr1_xyz-rgbdslam"]["ate_rmse_m"]["value"] -= 0.001
    b["lost/entry"] = {"psnr_db": {"value": 30.0, "tol": 0.05, "better": "higher"}}
    base.write_text(json.dumps(b))
    assert main(args + ["--check"]) == 1
    err = capsys.readouterr().err
    assert "tum/fr1_xyz-rgbdslam: ate_rmse_m" in err and "lost/entry: missing" in err


def test_check_baseline_directions():
    e = [rep.Entry("a", None, {"ate_rmse_m": 0.10, "psnr_db": 30.0})]
    ok = {"a": {"ate_rmse_m": {"value": 0.10, "tol": 1e-6, "better": "lower"},
                "psnr_db": {"value": 30.04, "tol": 0.05, "better": "higher"}}}
    assert rep.check_baseline(e, ok) == []
    better = {"a": {"ate_rmse_m": {"value": 0.2, "tol": 0.0, "better": "lower"}}}
    assert rep.check_baseline(e, better) == []
    worse = {"a": {"psnr_db": {"value": 31.0, "tol": 0.5, "better": "higher"}}}
    assert len(rep.check_baseline(e, worse)) == 1


def test_relative_tolerances_equal_figures_and_the_study_gate():
    e = [rep.Entry("slam/x", None, {"ate_rmse_m": 0.0104}),
         rep.Entry("study/s", None, rep.ranking_metrics([
             {"metric": "lapv", "consistency": "3.3", "accuracy": "100"},
             {"metric": "s3", "consistency": "1.5", "accuracy": "98"}]))]
    # relative: 0.0104 against 0.010 is 4 % worse: fails at rel 0.01, passes at rel 0.05 (the absolute floor is 1e-4)
    assert rep.check_baseline(e[:1], {"slam/x": {"ate_rmse_m": {"value": 0.010, "tol": 1e-4, "rel": 0.01,
                                                                "better": "lower"}}})
    assert not rep.check_baseline(e[:1], {"slam/x": {"ate_rmse_m": {"value": 0.010, "tol": 1e-4, "rel": 0.05,
                                                                    "better": "lower"}}})
    base = rep.make_baseline(e, spread={"slam/x": {"ate_rmse_m": {"spread": 0.001, "n": 3}}})
    assert base["slam/x"]["ate_rmse_m"]["rel"] == pytest.approx(3 * 0.001 / 0.0104, abs=1e-4)
    assert base["study/s"]["winner"] == {"value": "lapv", "better": "equal"}
    assert set(base["study/s"]) == {"winner", "consistency:lapv", "accuracy:lapv", "consistency:s3", "accuracy:s3"}
    assert rep.check_baseline(e, base) == []
    swapped = [e[0], rep.Entry("study/s", None, rep.ranking_metrics([
        {"metric": "lapv", "consistency": "1.0", "accuracy": "90"},
        {"metric": "s3", "consistency": "1.5", "accuracy": "98"}]))]
    problems = rep.check_baseline(swapped, base)
    assert any("winner" in p and "must not change" in p for p in problems)
    assert any("consistency:lapv" in p for p in problems) and any("accuracy:lapv" in p for p in problems)
    # without a measured spread, run entries get the default relative tolerance
    assert rep.make_baseline(e[:1])["slam/x"]["ate_rmse_m"]["rel"] == rep.RUN_REL["ate_rmse_m"]


def test_leaderboard_keeps_data_kinds_apart():
    def ent(name, ate, kind, system=None):
        c = {"data_kind": kind}
        if system:
            c["system"] = system
        return rep.Entry(name, None, {"ate_rmse_m": ate, "alignment": "se3", "num_associated": 10, "contract": c})

    md = rep.leaderboard_markdown([ent("slam/demo", 1e-5, "synthetic", "blurbench slam"),
                                   ent("tum/orb", 0.008, "real"), ent("slam/kitchen", 0.01, "semi-synthetic",
                                                                      "blurbench slam")])
    real = md.index("## Trajectories — real data")
    semi = md.index("## Trajectories — semi-synthetic")
    synth = md.index("## Trajectories — synthetic")
    assert real < semi < synth
    assert "tum/orb" in md[real:semi] and "slam/demo" in md[synth:] and "slam/demo" not in md[real:synth]
    assert "| tum/orb | external estimate |" in md and "| slam/demo | blurbench slam |" in md


def test_committed_baseline_matches_committed_suite():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    suite = yaml.safe_load((root / "reports" / "suite.yaml").read_text())
    base = json.loads((root / "reports" / "baseline.json").read_text())
    scored = {j["name"] for j in suite["jobs"] if j["kind"] in ("eval", "synthesize", "slam", "rank")}
    # every job is tracked (a rank job by its winner and top-5 figures), and so is the committed detector study
    # that .ci/run passes as a results folder (reports/study: the detector the SLAM front end loads)
    assert "reports/study" in (root / ".ci" / "run").read_text()
    assert scored | {"study"} == set(base)
    assert base["study"]["winner"]["better"] == "equal" and "consistency:" + base["study"]["winner"]["value"] in base["study"]
    for name, figs in base.items():
        if name.startswith("slam/"):  # run entries: tolerances relative to the value, set from the measured spread
            assert all(f.get("rel", 0) > 0 for f in figs.values() if f["better"] != "equal"), name
            assert all("spread" in f for k, f in figs.items() if k in ("ate_rmse_m", "psnr_db")), name


def test_measured_spread_sets_relative_tolerances_and_never_becomes_an_entry(tmp_path):
    suite = {"jobs": [
        {"name": "synth/tiny", "kind": "synthesize", "seq": "demo",
         "seq_options": {"width": 48, "height": 36, "num_frames": 5}, "subframes": 3, "exposure": 1.0,
         "noise": True, "preview": False},
        {"name": "slam/tiny", "kind": "slam", "seq": "{work}/synth/tiny-data", "width": 48, "height": 36,
         "threads": 1, "final_iterations": 5},
    ]}
    sp = tmp_path / "suite.yaml"
    sp.write_text(yaml.safe_dump(suite))
    work, base, spread = tmp_path / "work", tmp_path / "baseline.json", tmp_path / "spread.json"
    assert main(["-q", "report", "--suite", str(sp), "--work", str(work), "--out", str(tmp_path / "site"),
                 "--baseline", str(base), "--spread", str(spread), "--measure-spread", "2",
                 "--update-baseline"]) == 0
    s = json.loads(spread.read_text())
    assert s["seeds"] == 2 and set(s["entries"]) == {"slam/tiny"}  # the slam job ran on its synthesized input
    ate = s["entries"]["slam/tiny"]["ate_rmse_m"]
    assert ate["n"] == 2 and len(ate["values"]) == 2
    b = json.loads(base.read_text())
    assert set(b) == {"synth/tiny", "slam/tiny"}  # the seeded reruns are not leaderboard entries
    want = max(rep.REL_FLOOR, rep.K_SPREAD * ate["spread"] / abs(b["slam/tiny"]["ate_rmse_m"]["value"]))
    assert b["slam/tiny"]["ate_rmse_m"]["rel"] == pytest.approx(want, abs=1e-4)
    assert not (work / "spread").exists() and (tmp_path / "work-spread" / "s1").is_dir()


def test_suite_files_are_checked_before_any_job_runs(tmp_path):
    from blurbench import suite as S
    from blurbench.errors import ConfigError

    p = tmp_path / "suite.yaml"
    p.write_text(yaml.safe_dump({"jobs": [{"name": "a", "kind": "eval", "est": "x", "gt": "y", "data_kind": "real"}]}))
    (job,) = S.load_suite(p)
    assert (job.name, job.kind, job.data_kind, job.options) == ("a", "eval", "real", {"est": "x", "gt": "y"})
    for jobs, msg in (([{"name": "a", "kind": "evaluate"}], "job a: unknown kind 'evaluate'"),
                      ([{"kind": "eval"}], "job 1 needs a 'name' and a 'kind'"), ({"a": 1}, "a list 'jobs'")):
        p.write_text(yaml.safe_dump({"jobs": jobs}))
        with pytest.raises(ConfigError, match=msg):
            S.run_suite(p, tmp_path / "work")
        assert not (tmp_path / "work").exists()
    with pytest.raises(ConfigError, match="suite file not found"):
        S.load_suite(tmp_path / "nope.yaml")


# ----------------------------------------------------------------------------------------------------------
# the HTML page (blurbench.evaluation.page)


def _fake_run(root, name, seed=0, n=30, kind="synthetic", classes=("sharp", "deblurred", "failed"), renders=3):
    """A run folder in the layout of ``blurbench slam`` (trajectory.txt, eval/groundtruth.txt, frames.csv, renders/,
    renders_heldout/ with their ground truth), evaluated by ``blurbench eval``'s library call."""
    import numpy as np

    from blurbench.evaluation.run import EvalConfig, evaluate, write_results
    from blurbench.geometry import se3_exp
    from blurbench.io import write_image
    from blurbench.slam.outputs import FRAMES_CSV_COLUMNS
    from blurbench.trajectory import write_tum_trajectory

    rng = np.random.default_rng(seed)
    out = root / name
    (out / "eval").mkdir(parents=True)
    ts = 100.0 + 0.1 * np.arange(n)
    gt = np.stack([se3_exp(np.r_[0.05 * k, 0.02 * np.sin(k / 3), 0.01 * k, 0.0, 0.01 * k, 0.0]) for k in range(n)])
    off = se3_exp(np.r_[0.3, -0.2, 0.1, 0.05, -0.1, 0.2])  # a rigid offset the se3 alignment removes
    est = np.stack([off @ T for T in gt])
    est[:, :3, 3] += rng.normal(0, 0.002 * (seed + 1), (n, 3))
    write_tum_trajectory(out / "eval" / "groundtruth.txt", ts, gt)
    write_tum_trajectory(out / "trajectory.txt", ts, est)
    res = evaluate(out / "trajectory.txt", out / "eval" / "groundtruth.txt", EvalConfig(alignment="se3"))
    res["contract"]["data_kind"] = kind
    res["contract"]["system"] = "blurbench slam"
    write_results(res, out, plots=False)
    rows = [",".join(FRAMES_CSV_COLUMNS)]
    for k in range(n):
        c = classes[k % len(classes)]
        vals = {"index": k, "timestamp_s": f"{ts[k]:.6f}", "name": f"{k:05d}", "detector_score": 0.9 - 0.01 * k,
                "threshold": 0.5 if k < n // 2 else 0.6, "class": c, "keyframe": int(k % 5 == 0)}
        rows.append(",".join(str(vals.get(col, "")) for col in FRAMES_CSV_COLUMNS))
    (out / "frames.csv").write_text("\n".join(rows) + "\n")
    for sub in ("renders_heldout", "renders_heldout_gt", "renders", "renders_gt"):
        for k in range(renders):
            write_image(out / sub / f"{k:06d}.png", rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))
    return out


def test_page_run_views_reuse_the_evaluation_and_show_every_figure(tmp_path):
    import base64
    import io

    import numpy as np
    from PIL import Image

    from blurbench.evaluation import page as P

    _fake_run(tmp_path, "slam/a", seed=0)
    (tmp_path / "slam" / "bare").mkdir(parents=True)  # a run with its metrics only: table row, no view
    (tmp_path / "slam" / "bare" / "metrics.json").write_text(json.dumps(
        {"ate_rmse_m": 0.5, "alignment": "se3", "num_associated": 3, "contract": {"data_kind": "real"}}))
    entries = rep.collect([tmp_path])
    a = next(e for e in entries if e.name == "slam/a")
    res = P.entry_evaluation(a)
    # the alignment the eval recorded, redone: the same ATE and the same rotation, not a second implementation
    assert res.ate["rmse"] == pytest.approx(a.metrics["ate_rmse_m"], rel=1e-12)
    assert np.allclose(res.R_align, a.metrics["contract"]["R_align"])
    frames = P.read_frames_csv(a.path / "frames.csv")
    assert P._classes_at(frames, res.timestamps_s, 0.005)[:3] == ["sharp", "deblurred", "failed"]
    v = P.run_view(a, P.PageBudget(max_renders=2, max_render_px=64, jpeg_quality=50))
    assert not v.notes and len(v.figures) == 3  # top view, detector timeline, ATE timeline
    assert [f.caption.split(",")[0] for f in v.figures] == ["top view against the ground truth",
                                                           "detector score per frame", "position error per frame"]
    assert len(v.renders) == 2 and "held-out" in v.renders_from  # held-out views preferred over keyframe renders
    im = Image.open(io.BytesIO(v.renders[0].render))
    assert im.format == "JPEG" and max(im.size) == 64  # downscaled (from 160 x 120)
    assert "10 deblurred, 10 failed" in " ".join(v.facts)
    html = rep.leaderboard_html(entries)
    assert html.count("<section class='run'") == 1 and "id='run-slam-a'" in html
    assert "href='#run-slam-a'" in html and "href='#run-slam-bare'" not in html
    assert not re.search(r"(src|href)=['\"](https?:)?//", html)  # self-contained
    for uri in re.findall(r"src='data:image/(?:png|jpeg);base64,([^']+)'", html):
        Image.open(io.BytesIO(base64.b64decode(uri))).verify()
    # the kinds stay in their own tables; numeric cells carry their sort key, missing ones an empty one
    assert "<table class='lb' data-section='trajectories' data-kind='real'>" in html
    assert "<table class='lb' data-section='trajectories' data-kind='synthetic'>" in html
    assert "data-sort='500.0'" in html and "<td class='r' data-sort=''>—</td>" in html


def test_page_notes_unreadable_files_instead_of_failing(tmp_path):
    from blurbench.evaluation import page as P

    run = _fake_run(tmp_path, "r", renders=0)
    (run / "frames.csv").write_text("index,timestamp_s\n0,1.0\n")
    (run / "trajectory.txt").write_text("not a trajectory\n")
    v = P.run_view(rep.collect([tmp_path])[0])
    assert any("frames.csv" in n and "missing column(s) detector_score, threshold, class" in n for n in v.notes)
    assert any(n.startswith("trajectory not shown") and "trajectory.txt" in n for n in v.notes)
    assert not v.figures and not v.renders


def test_page_stays_under_its_cap_with_many_runs(tmp_path):
    from blurbench.evaluation import page as P

    for i in range(40):
        _fake_run(tmp_path, f"slam/run{i:02d}", seed=i % 3, n=12, renders=4)
    entries = rep.collect([tmp_path])
    budget = P.PageBudget(max_total_bytes=300_000, max_table_rows=25, max_render_px=96)
    html = rep.leaderboard_html(entries, budget=budget)
    size = len(html.encode())
    assert size <= budget.max_total_bytes
    shown = html.count("<section class='run'")
    assert 1 <= shown < 40
    assert f"{40 - shown} run(s) summarised to their table rows" in html and "id='summarised'" in html
    assert "15 more row(s) not shown" in html  # 40 rows, 25 shown
    # the same runs with a cap that holds them all: every view, no note
    big = rep.leaderboard_html(entries[:3], budget=P.PageBudget())
    assert big.count("<section class='run'") == 3 and "summarised" not in big
    with pytest.raises(rep.ConfigError, match="the tables alone take"):
        rep.leaderboard_html(entries, budget=P.PageBudget(max_total_bytes=10_000))
    with pytest.raises(rep.ConfigError, match="jpeg_quality"):
        P.PageBudget(jpeg_quality=0)

"""``blurbench bench slam``: the statistics (mean ± spread, differences that count), the targets, and a tiny run of
the machinery (inputs shared by rows, per-run results, resume, the artefact with its environment)."""

from __future__ import annotations

import json
import queue

import pytest

from blurbench.slam import bench as B


def test_summarize_and_compare_count_only_differences_beyond_the_spread():
    a = B.summarize([1.0, 1.2, 1.1])
    assert a["mean"] == pytest.approx(1.1) and a["spread"] == pytest.approx(0.1) and a["n"] == 3
    assert B.summarize([None, float("nan")]) is None
    b = B.summarize([2.0, 2.1, 1.9])
    c = B.compare(a, b, [(1.0, 2.0), (1.2, 2.1), (1.1, 1.9)])
    assert c["beyond_spread"] and c["difference"] == pytest.approx(-0.9) and c["ratio"] == pytest.approx(1.1 / 2.0)
    assert c["paired_mean"] == pytest.approx(-0.9)
    near = B.summarize([1.15, 1.3, 1.0])
    assert not B.compare(a, near)["beyond_spread"]  # the ±1σ intervals overlap
    one = B.summarize([5.0])
    assert not B.compare(one, B.summarize([1.0]))["beyond_spread"]  # one seed has no spread: nothing counts


def test_the_paired_criterion_sees_a_consistent_per_seed_difference_the_seed_spread_hides():
    """Seeds that differ much (the input's burst placement) with a small, consistent effect per seed: unpaired the
    spreads swamp it, paired it counts; an inconsistent effect of the same mean does not."""
    base = [1.0, 3.0, 5.0, 2.0]
    a = [x - 0.2 + e for x, e in zip(base, (0.02, -0.03, 0.01, 0.0))]
    c = B.compare(B.summarize(a), B.summarize(base), list(zip(a, base)))
    assert not c["beyond_spread"] and c["paired_beyond_spread"] and c["paired_mean"] == pytest.approx(-0.2)
    noisy = [x - 0.2 + e for x, e in zip(base, (0.9, -1.0, 0.8, -0.7))]
    assert not B.compare(B.summarize(noisy), B.summarize(base), list(zip(noisy, base)))["paired_beyond_spread"]
    two = B.compare(B.summarize(a[:2]), B.summarize(base[:2]), list(zip(a[:2], base[:2])))
    assert not two["paired_beyond_spread"]  # fewer than PAIRED_MIN_SEEDS seeds: nothing counts
    results = {"sharp input": {k: _result(x, 20.0) for k, x in enumerate(a)},
               "off": {k: _result(x, 20.0) for k, x in enumerate(base)}}
    agg = B.aggregate(results)
    t = B.targets("kitchen-fast", agg, results)
    name = "the suite's blur limits tracking: sharp-input control's ATE below off's, beyond the spread"
    assert t[name]["ok"] is False and t[name]["ok_paired"] is True


def _result(ate, psnr, fps=1.0, loops=0):
    return {"ate_rmse_m": ate, "ate_sim3_rmse_m": ate, "heldout_psnr_db": psnr, "fps": fps, "loops": loops,
            "classes": {"sharp": 3}}


def test_the_kitchen_suite_ranks_by_the_sim3_ate():
    assert B.SUITES["kitchen"].ate == "ate_sim3_rmse_m" and B.SUITES["demo"].ate == "ate_rmse_m"
    cfg = B.kitchen_synth_config(4, False, 50)
    assert cfg.start == B.KITCHEN_START and cfg.stride == 3 and cfg.burst_phase is None and cfg.seed == 4
    sharp = B.kitchen_synth_config(4, True, 50)
    assert sharp.exposure == 0 and sharp.exposure_min == 0 and sharp.noise and sharp.seed == 4  # same noise


def test_the_fast_kitchen_suite_exposes_whole_output_intervals_at_stride_9():
    cfg = B.kitchen_synth_config(2, False, None, "kitchen-fast")
    assert (cfg.stride, cfg.exposure, cfg.exposure_min, cfg.subframes) == (9, 9.0, 0.25, 19)
    assert cfg.start == B.KITCHEN_START and cfg.seed == 2 and cfg.schedule == "bursts" and cfg.noise
    assert B.kitchen_synth_config(2, True, None, "kitchen-fast").exposure == 0
    suite = B.SUITES["kitchen-fast"]
    assert suite.ate == "ate_sim3_rmse_m" and suite.data_kind == "semi-synthetic"
    # 35 output frames end at input frame 130 + 34·9 = 436, before the ground truth's jump at 448
    assert B.KITCHEN_START + (suite.default_frames - 1) * cfg.stride <= 439
    names = [r.name for r in suite.rows]
    assert len(set(names)) == len(names) and all("," not in n for n in names)  # --rows splits on commas
    assert {"default", "off", "sharp input", "learned deblurrer", "opencv"} <= set(names)


def test_the_defocus_suite_defocuses_bursts_and_its_control_is_in_focus():
    cfg = B.kitchen_synth_config(3, False, None, "kitchen-defocus")
    assert (cfg.stride, cfg.exposure, cfg.exposure_min) == (3, 0.25, 0.25)  # no motion bursts: defocus bursts only
    assert cfg.defocus and cfg.defocus_schedule == "bursts" and cfg.schedule == "bursts" and cfg.burst_phase is None
    assert cfg.focus_m == B.DEFOCUS_FOCUS_M and cfg.noise and cfg.seed == 3
    sharp = B.kitchen_synth_config(3, True, None, "kitchen-defocus")
    assert not sharp.defocus and sharp.exposure == cfg.exposure and sharp.noise  # same exposure and noise
    suite = B.SUITES["kitchen-defocus"]
    assert suite.ate == "ate_sim3_rmse_m" and suite.default_frames == 103
    assert {"default", "off", "sharp input", "bpn", "no fallback", "bpn on the observation",
            "blur model for deblurred keyframes", "opencv"} == {r.name for r in suite.rows}


def test_targets_of_the_defocus_suite_ask_the_bpn_for_half_a_decibel_beyond_the_spread():
    res = {"default": {s: _result(0.02, 21.0 + 0.05 * s) for s in range(3)},
           "off": {s: _result(0.02, 20.8 + 0.05 * s) for s in range(3)},
           "sharp input": {s: _result(0.02, 23.0 + 0.05 * s) for s in range(3)},
           "bpn": {s: _result(0.02, 21.7 + 0.05 * s, fps=0.6) for s in range(3)}}
    t = B.targets("kitchen-defocus", B.aggregate(res), res)
    name = "held-out PSNR bpn >= default (without BPN) + 0.5 dB, beyond the spread"
    assert t[name]["ok"] and t[name]["ok_paired"]
    assert t["the suite's blur limits mapping: sharp-input control's held-out PSNR above off's, beyond the spread"][
        "ok"]
    assert t["throughput with BPN >= 0.5 frames/s (whole run)"]["ok"]
    res["bpn"] = {s: _result(0.02, 21.3 + 0.05 * s) for s in range(3)}  # +0.3 dB on every seed: short of 0.5
    t = B.targets("kitchen-defocus", B.aggregate(res), res)
    assert not t[name]["ok"] and not t[name]["ok_paired"]


def test_unknown_rows_are_refused_before_anything_runs(tmp_path):
    from blurbench.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown row.*'learned'.*rows: "):
        B.bench_slam(("kitchen-fast",), rows=("default", "learned"), work=tmp_path, write=False, progress=None)
    with pytest.raises(ValueError, match="unknown suite"):
        B.bench_slam(("nope",), work=tmp_path, write=False, progress=None)


def test_targets_of_the_fast_kitchen_suite_check_that_blur_limits_tracking_first():
    res = {"default": {s: _result(0.040 + 0.001 * s, 22.0) for s in range(3)},
           "off": {s: _result(0.045 + 0.001 * s, 21.5) for s in range(3)},
           "sharp input": {s: _result(0.033 + 0.001 * s, 23.0) for s in range(3)},
           "learned deblurrer": {s: _result(0.040 + 0.001 * s, 22.5 + 0.01 * s) for s in range(3)}}
    t = B.targets("kitchen-fast", B.aggregate(res), res)
    assert t["the suite's blur limits tracking: sharp-input control's ATE below off's, beyond the spread"]["ok"]
    assert not t["ATE learned deblurrer vs RL-TV (default), beyond the spread"]["ok"]  # equal means
    assert t["held-out PSNR learned deblurrer vs RL-TV (default), beyond the spread"]["ok"]
    assert t["ATE default <= 0.9 x off, beyond the spread"]["ok"]  # the kitchen checks apply too: 0.041 / 0.046
    res["sharp input"] = res["off"]
    t = B.targets("kitchen-fast", B.aggregate(res), res)
    assert not t["the suite's blur limits tracking: sharp-input control's ATE below off's, beyond the spread"]["ok"]


def test_targets_of_the_kitchen_suite():
    res = {"default": {s: _result(0.010 + 0.0005 * s, 24.0 + 0.1 * s) for s in range(3)},
           "off": {s: _result(0.015 + 0.0005 * s, 22.5 + 0.1 * s) for s in range(3)},
           "opencv": {s: {"ate_rmse_m": 0.02 + 0.001 * s, "ate_sim3_rmse_m": 0.02 + 0.001 * s} for s in range(3)},
           "rgb-weighted": {s: _result(0.011, 24.0) for s in range(3)},
           "rgb-weighted off": {s: _result(0.011 + 0.0001 * s, 24.0) for s in range(3)}}
    agg = B.aggregate(res)
    assert agg["default"]["classes"] == {"sharp": 9}
    t = B.targets("kitchen", agg, res)
    assert t["ATE default <= 0.9 x off, beyond the spread"]["ok"]
    assert t["ATE default <= 0.8 x OpenCV odometry, beyond the spread"]["ok"]
    assert t["held-out PSNR default >= off + 1 dB"]["ok"]
    assert t["throughput >= 0.5 frames/s (whole run)"]["ok"]
    assert not t["throughput >= 2 frames/s (whole run; issue 16)"]["ok"]  # 1.0 frames/s
    assert t["throughput: deblurring keyframes only vs every blurry frame, beyond the spread"] is None  # no row
    assert not t["RGB-weighted tracking: blur effect (off vs default) beyond the spread"]["ok"]  # within the spread
    res["restore every blurry frame"] = {s: _result(0.010 + 0.0005 * s, 24.0 + 0.1 * s, fps=0.8 - 0.01 * s)
                                         for s in range(3)}
    t = B.targets("kitchen", B.aggregate(res), res)
    assert t["throughput: deblurring keyframes only vs every blurry frame, beyond the spread"]["ok"]
    res["off"] = {s: _result(0.0102 + 0.0005 * s, 24.5) for s in range(3)}
    t = B.targets("kitchen", B.aggregate(res), res)
    assert not t["ATE default <= 0.9 x off, beyond the spread"]["ok"]
    assert not t["held-out PSNR default >= off + 1 dB"]["ok"]


def test_targets_of_the_demo_suite_need_a_loop_in_every_seed():
    res = {"default": {0: _result(0.001, 25, loops=2), 1: _result(0.0011, 25, loops=0)},
           "off": {0: _result(0.003, 24), 1: _result(0.0031, 24)}}
    t = B.targets("demo", B.aggregate(res), res)
    assert t["ATE gap default vs off beyond the spread"]["ok"]
    assert not t[">= 1 loop closed (every seed)"]["ok"]


@pytest.mark.slow
def _in_process(kind, seq_path, out, options):
    """``run_isolated`` without the fresh interpreter (the same child function; a spawn costs seconds here)."""
    q = queue.SimpleQueue()
    B._child(kind, (seq_path, out, options), q)
    status, res = q.get()
    return res if status == "ok" else {"error": res}


def test_a_tiny_benchmark_run_resumes_and_writes_its_artefact(tmp_path, monkeypatch):
    monkeypatch.setenv("BLURBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(B, "run_isolated", _in_process)
    kw = dict(suites=("demo",), seeds=2, rows=("default", "opencv"), frames={"demo": 5}, work=tmp_path / "w",
              width=64, height=48, out_dir=tmp_path / "bench", progress=None)
    rep = B.bench_slam(**kw)
    p = rep["demo"]
    assert [r["name"] for r in p["rows"]] == ["default", "opencv"]
    assert p["rows"][0]["ate_rmse_m"]["n"] == 2 and p["data_kind"] == "synthetic"
    art = json.loads((tmp_path / "bench" / "slam-demo.json").read_text())
    env = art["environment"]
    assert env["threads"] == 2 and env["machine"]["cores"] and env["versions"]["torch"] and "commit" in env
    assert (tmp_path / "bench" / "slam-demo.png").is_file()
    # a rerun with the same work folder reuses every finished run
    calls = []
    monkeypatch.setattr(B, "run_isolated", lambda *a: calls.append(a) or {"error": "should not run"})
    again = B.bench_slam(**kw)
    assert not calls and again["demo"]["rows"][0]["ate_rmse_m"] == p["rows"][0]["ate_rmse_m"]


def test_an_isolated_run_reports_the_childs_error_instead_of_hanging(tmp_path):
    res = B.run_isolated("opencv", str(tmp_path / "no-such-sequence"), str(tmp_path / "out"), {})
    assert set(res) == {"error"} and "no-such-sequence" in res["error"]


def test_a_new_default_detector_reruns_the_rows_that_use_it_and_only_those(monkeypatch, tmp_path):
    """The run key carries the committed detector file's SHA-256 for rows routed by it (default options, our system,
    blur_handling detector): a new study result cannot be answered by runs made with the old one."""
    from blurbench.slam import bench as B
    from blurbench.slam import frontend as FE

    det = tmp_path / "detector.json"
    det.write_text(FE._REPO_DETECTOR.read_text())
    monkeypatch.setattr(FE, "_REPO_DETECTOR", det)
    rows = {"default": B.Row("default", "ours"), "off": B.Row("off", "ours", {"blur_handling": "off"}),
            "own": B.Row("own", "ours", {"frontend.detector": "x.json"}), "cv": B.Row("opencv", "opencv")}
    before = {k: B._run_key(r, tmp_path, {"width": 320}, 0) for k, r in rows.items()}
    d = json.loads(det.read_text())
    det.write_text(json.dumps({**d, "threshold": d["threshold"] * 1.01}))
    after = {k: B._run_key(r, tmp_path, {"width": 320}, 0) for k, r in rows.items()}
    assert before["default"] != after["default"]
    assert all(before[k] == after[k] for k in ("off", "own", "cv"))


def test_a_reworded_row_description_reruns_nothing(tmp_path):
    from blurbench.slam import bench as B

    a = B.Row("off", "ours", {"blur_handling": "off"}, "blurred", "one wording")
    b = B.Row("off", "ours", {"blur_handling": "off"}, "blurred", "another wording")
    c = B.Row("off", "ours", {"blur_handling": "all"}, "blurred", "one wording")
    key = lambda r: B._run_key(r, tmp_path, {"width": 320}, 0)  # noqa: E731
    assert key(a) == key(b) != key(c)


def test_the_terminal_table_fits_long_row_names():
    res = {"default": {s: _result(0.02, 21.0) for s in range(3)},
           "rgb-weighted sharp reference": {s: _result(0.03, 20.0) for s in range(3)}}
    agg = B.aggregate(res)
    payload = {"suite": "kitchen-fast", "data_kind": "semi-synthetic", "seeds": 3, "description": "d",
               "ate": "ate_sim3_rmse_m", "targets": {},
               "rows": [{"name": n, **agg[n]} for n in res]}
    lines = B.format_table(payload).splitlines()[1:4]
    assert len({ln.find("±") for ln in lines[1:]}) == 1 and "2.000 ± 0.000" in lines[1]  # one column for both
    assert lines[2].startswith("rgb-weighted sharp reference  ")

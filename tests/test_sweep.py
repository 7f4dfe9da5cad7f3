"""``blurbench sweep``: the spec is checked and expanded into content-keyed jobs; a sweep killed mid-way resumes
without redoing finished jobs and ends with the summary of an uninterrupted run; a failed job is recorded, the others
finish, and a rerun retries it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from blurbench.errors import ConfigError
from blurbench.sweep import load_sweep, run_sweep

BLURBENCH = Path(sys.executable).with_name("blurbench")


@pytest.fixture()
def eval_spec(tmp_path, write_arc_trajectory):
    """An eval sweep of small fast jobs: 3 alignments x 2 estimates x 2 seeds on 200-pose trajectories."""
    data = tmp_path / "data"
    data.mkdir()
    write_arc_trajectory(data / "gt.txt", 200, 0.0, 0)
    write_arc_trajectory(data / "near.txt", 200, 0.002, 1)
    write_arc_trajectory(data / "far.txt", 200, 0.02, 2)
    spec = {"kind": "eval", "shared": "data", "seeds": 2,
            "sequences": {"near": {"est": "{shared}/near.txt", "gt": "{shared}/gt.txt"},
                          "far": {"est": "{shared}/far.txt", "gt": "{shared}/gt.txt"}},
            "base": {"plots": False},
            "configurations": {"se3": {"alignment": "se3"}, "sim3": {"alignment": "sim3"},
                               "none": {"alignment": "none"}}}
    p = tmp_path / "spec.yaml"
    p.write_text(yaml.safe_dump(spec, sort_keys=False))
    return p


def test_spec_expands_into_content_keyed_jobs(tmp_path, eval_spec):
    s = load_sweep(eval_spec)
    assert len(s.jobs) == 12 and s.configurations == ["se3", "sim3", "none"] and s.seeds == [0, 1]
    assert s.shared == tmp_path / "data"
    j = next(j for j in s.jobs if (j.config, j.sequence, j.seed) == ("sim3", "far", 1))
    assert j.options == {"plots": False, "est": "{shared}/far.txt", "gt": "{shared}/gt.txt", "alignment": "sim3"}
    assert j.folder == f"sim3-far-s1-{j.key[:8]}" and len(j.key) == 64
    assert len({x.key for x in s.jobs}) == 12
    assert [x.key for x in load_sweep(eval_spec).jobs] == [x.key for x in s.jobs]  # stable

    spec = yaml.safe_load(eval_spec.read_text())
    spec["base"]["plots"] = True  # any option changes the key of every job it reaches
    eval_spec.write_text(yaml.safe_dump(spec))
    assert not {x.key for x in load_sweep(eval_spec).jobs} & {x.key for x in s.jobs}

    grid = {"kind": "slam", "sequences": ["demo"], "configurations": {"a": {}, "b": {"blur_handling": "off"}},
            "grid": {"mapping.iterations": [5, 10], "threads": [1]}, "seeds": [3]}
    eval_spec.write_text(yaml.safe_dump(grid))
    g = load_sweep(eval_spec)
    assert g.configurations == ["a+mapping.iterations=5,threads=1", "a+mapping.iterations=10,threads=1",
                                "b+mapping.iterations=5,threads=1", "b+mapping.iterations=10,threads=1"]
    assert g.jobs[3].options == {"seq": "demo", "blur_handling": "off", "mapping.iterations": 10, "threads": 1}

    for bad, msg in (({"kind": "eval", "sequences": {"a": {}}, "seed": 2}, "unknown key 'seed'; did you mean 'seeds'"),
                     ({"kind": "bench", "sequences": ["x"]}, "kind must be one of slam, synthesize, eval"),
                     ({"kind": "slam"}, "'sequences' is required"),
                     ({"kind": "eval", "sequences": ["a.txt"]}, "eval sweeps name their sequences"),
                     ({"kind": "slam", "sequences": ["demo"], "grid": {"threads": 1}}, "grid.threads must be a"),
                     ({"kind": "synthesize", "sequences": {"k": {"seq": "x", "synthesize": {}}}},
                      "only slam sweeps synthesize"),
                     ({"kind": "slam", "sequences": ["demo"], "seeds": "two"}, "seeds must be a count"),
                     ({"kind": "eval", "sequences": {"a": {"est": "x", "gt": "y"}},  # checked before anything runs
                       "configurations": {"c": {"align": "se3"}}},
                      "configuration .c., sequence .a.: unknown option .align."),
                     ({"kind": "slam", "sequences": ["demo"], "base": {"mapping.iteration": 3}},
                      "unknown option 'iteration'; did you mean 'iterations'")):
        eval_spec.write_text(yaml.safe_dump(bad))
        with pytest.raises(ConfigError, match=msg):
            load_sweep(eval_spec)


def _job_files(out: Path) -> dict[str, tuple[bytes, int]]:
    return {p.parent.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted((out / "jobs").glob("*/job.json"))}


def test_sweep_resumes_after_a_kill_without_redoing_finished_jobs(tmp_path, eval_spec):
    killed = tmp_path / "killed"
    proc = subprocess.Popen([str(BLURBENCH), "-q", "sweep", str(eval_spec), "--out", str(killed)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    t0 = time.monotonic()
    while not list((killed / "jobs").glob("*/job.json")):
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() - t0 < 120, "no job finished in 2 minutes"
        time.sleep(0.005)
    os.killpg(proc.pid, signal.SIGKILL)  # the sweep and anything it started
    proc.wait(timeout=30)
    before = _job_files(killed)
    assert 1 <= len(before) < 12, f"{len(before)} jobs had finished when the sweep was killed"
    assert not (killed / "summary.csv").exists()

    res = run_sweep(eval_spec, killed, progress=False)  # the rerun
    after = _job_files(killed)
    assert res["skipped"] == len(before) and res["ran"] == 12 - len(before) and res["failed"] == 0
    assert len(after) == 12 and all(after[k] == v for k, v in before.items())  # finished jobs untouched
    assert all(json.loads(v[0])["status"] == "ok" for v in after.values())

    whole = tmp_path / "uninterrupted"
    run_sweep(eval_spec, whole, progress=False)
    for name in ("summary.csv", "summary.md"):
        assert (killed / name).read_text() == (whole / name).read_text(), name
    assert (whole / "summary.png").stat().st_size > 0

    again = run_sweep(eval_spec, whole, progress=False)  # everything finished: nothing runs
    assert (again["skipped"], again["ran"]) == (12, 0) and _job_files(whole) == _job_files(whole)


def test_summary_is_the_mean_and_std_of_the_jobs_and_failures_are_retried(tmp_path, eval_spec):
    (tmp_path / "data" / "far.txt").rename(tmp_path / "data" / "far.bak")  # the far jobs fail: no estimate
    out = tmp_path / "out"
    res = run_sweep(eval_spec, out, progress=False, executor="processes", workers=2)
    assert (res["ran"], res["failed"]) == (12, 6)
    recs = {p.parent.name: json.loads(p.read_text()) for p in (out / "jobs").glob("*/job.json")}
    failed = [r for r in recs.values() if r["status"] == "failed"]
    assert len(failed) == 6 and all(r["sequence"] == "far" and "far.txt" in r["error"] for r in failed)
    md = (out / "summary.md").read_text()
    assert "| se3 | far | 0/2 | 2 |" in md and "Failed jobs" in md

    from blurbench.evaluation.run import EvalConfig, evaluate

    want = evaluate(str(tmp_path / "data/near.txt"), str(tmp_path / "data/gt.txt"), EvalConfig(alignment="sim3"))
    rows = {(r["configuration"], r["sequence"]): r for r in
            __import__("csv").DictReader((out / "summary.csv").open())}
    near = rows[("sim3", "near")]
    assert float(near["ate_rmse_m_mean"]) == pytest.approx(want["ate_rmse_m"], rel=1e-12)
    assert float(near["ate_rmse_m_std"]) == 0.0 and near["ate_rmse_m_n"] == "2" and near["failed"] == "0"

    ok_before = {k: v for k, v in _job_files(out).items() if json.loads(v[0])["status"] == "ok"}
    (tmp_path / "data" / "far.bak").rename(tmp_path / "data" / "far.txt")
    res = run_sweep(eval_spec, out, progress=False)  # the failed jobs are retried, the finished ones skipped
    assert (res["skipped"], res["ran"], res["failed"]) == (6, 6, 0)
    assert all(_job_files(out)[k] == v for k, v in ok_before.items())
    assert "Failed jobs" not in (out / "summary.md").read_text()


def test_synthesize_sweep_seeds_the_synthesis_and_keeps_the_data_in_the_job_folder(tmp_path):
    spec = {"kind": "synthesize", "seeds": [0, 1],
            "sequences": {"demo": {"seq": "demo", "seq_options": {"width": 48, "height": 32, "num_frames": 3}}},
            "base": {"subframes": 2, "exposure": 1.0, "noise": True, "preview": False}}
    p = tmp_path / "spec.yaml"
    p.write_text(yaml.safe_dump(spec))
    out = tmp_path / "out"
    res = run_sweep(p, out, progress=False)
    assert (res["ran"], res["failed"]) == (2, 0)
    recs = [json.loads(f.read_text()) for f in sorted((out / "jobs").glob("*/job.json"))]
    assert [r["seed"] for r in recs] == [0, 1] and all("psnr_db" in r["figures"] for r in recs)
    frames = [sorted((f.parent / "synthesized-data" / "rgb").iterdir())
              for f in sorted((out / "jobs").glob("*/job.json"))]
    assert len(frames[0]) == 3 and frames[0][1].read_bytes() != frames[1][1].read_bytes()  # the noise follows the seed
    assert recs[0]["figures"]["psnr_db"] != recs[1]["figures"]["psnr_db"]
    assert "| default | demo | 2/2 | 0 |" in (out / "summary.md").read_text()


def test_kitchen_sweep_is_the_bench_kitchen_input():
    """reports/sweeps/kitchen.yaml restates the kitchen suite's synthesis for the sweep; it must stay the input of
    `bench slam --suite kitchen` (blurbench.slam.bench owns it), or the sweep measures other frames."""
    from dataclasses import asdict

    from blurbench.slam.bench import SUITES, kitchen_synth_config
    from blurbench.synth import SynthConfig

    spec = yaml.safe_load((Path(__file__).parents[1] / "reports" / "sweeps" / "kitchen.yaml").read_text())
    synth = dict(spec["sequences"]["kitchen"]["synthesize"])
    frames = SUITES["kitchen"].default_frames
    ours = asdict(SynthConfig(**{**synth, "seed": 0, "workers": 2, "preview": False}))
    bench = asdict(kitchen_synth_config(0, sharp=False, frames=frames))
    assert ours == bench

"""Executors (blurbench.executor): local, processes and a real dask LocalCluster of 2 worker processes give the same
results; failures are recorded and never stop the other tasks; the score cache takes writers from several processes.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from blurbench.errors import ConfigError, MissingDependencyError
from blurbench.executor import TaskFailure, make_executor, open_executor, run_tasks


def _square_or_fail(x: int) -> int:
    if x == 3:
        raise ValueError(f"task {x} fails on purpose")
    return x * x


def _threads_seen(load_torch: bool) -> tuple[str, int | None]:
    if load_torch:
        import torch  # noqa: F401
    torch = sys.modules.get("torch")
    return os.environ.get("OMP_NUM_THREADS", ""), torch.get_num_threads() if torch is not None else None


def _check(results: dict) -> None:
    assert set(results) == set(range(6))
    assert all(results[k] == k * k for k in (0, 1, 2, 4, 5))  # the others finished
    f = results[3]
    assert isinstance(f, TaskFailure) and f.key == 3 and f.type == "ValueError"
    assert f.message == "task 3 fails on purpose" and "_square_or_fail" in f.traceback


@pytest.fixture(scope="module")
def pool():
    """A spawn pool of 2 worker processes for the module."""
    with open_executor("processes", workers=2) as ex:
        yield ex


@pytest.fixture(scope="module")
def dask_cluster():
    """One real LocalCluster of 2 single-threaded worker processes for the module (started once: a few seconds)."""
    pytest.importorskip("distributed")
    with open_executor("dask", workers=2) as ex:
        yield ex


def test_local_and_processes_record_failures_and_finish_the_rest(pool):
    _check(dict(run_tasks(_square_or_fail, {k: (k,) for k in range(6)}, executor="local", progress=False)))
    _check(dict(run_tasks(_square_or_fail, [(k, (k,)) for k in range(6)], executor=pool, progress=False)))


def test_pool_workers_keep_one_intra_op_thread(pool):
    got = dict(run_tasks(_threads_seen, {k: (True,) for k in range(2)}, executor=pool, progress=False))
    assert all(v == ("1", 1) for v in got.values()), got


def test_executor_choice_errors(monkeypatch):
    with pytest.raises(ConfigError, match="unknown executor 'dusk'.*did you mean 'dask'"):
        make_executor("dusk")
    with pytest.raises(ConfigError, match="--scheduler applies to the dask executor only"):
        make_executor("processes", 2, scheduler="tcp://127.0.0.1:8786")
    with pytest.raises(ConfigError, match="task keys must be unique"):
        list(run_tasks(_square_or_fail, [(1, (1,)), (1, (2,))], progress=False))
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if dask[distributed] were not installed
    with pytest.raises(MissingDependencyError, match=r"pip install 'blurbench\[cluster\]'"):
        make_executor("dask", 2)


def test_dask_records_failures_and_finishes_the_rest(dask_cluster):
    _check(dict(run_tasks(_square_or_fail, {k: (k,) for k in range(6)}, executor=dask_cluster, progress=False)))
    env, torch_threads = dict(run_tasks(_threads_seen, {0: (False,)}, executor=dask_cluster, progress=False))[0]
    assert env == "1" and torch_threads in (None, 1)


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    import cv2

    d = tmp_path_factory.mktemp("images")
    rng = np.random.default_rng(0)
    for k in range(6):
        img = cv2.GaussianBlur((rng.random((96, 128, 3)) * 255).astype(np.uint8), (0, 0), 0.5 + k)
        cv2.imwrite(str(d / f"im{k}.png"), img)
    return sorted(d.glob("*.png"))


def _same(a, b) -> bool:
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


def test_scores_bit_equal_on_every_executor(images, pool, dask_cluster):
    from blurbench.metrics.registry import resolve
    from blurbench.metrics.scoring import offline_panel, score_files

    # the package's whole offline panel (metrics other test modules register in this process exist only here)
    panel = [m for m in offline_panel() if resolve(m).fn.__module__.startswith("blurbench.")]
    assert len(panel) > 30
    ref = score_files(images, panel, cache=None, progress=False, executor="local")
    for ex in (dask_cluster, pool):
        rows = score_files(images, panel, workers=2, cache=None, progress=False, executor=ex)
        assert [r["image"] for r in rows] == [r["image"] for r in ref]
        for a, b in zip(rows, ref):
            assert a.keys() == b.keys()
            diff = {k: (a[k], b[k]) for k in a if not _same(a[k], b[k])}
            assert not diff, (a["image"], ex, diff)


def test_rank_metrics_outputs_identical_through_dask(tmp_path, images, dask_cluster):
    from blurbench.metrics.rank import Pair, rank_metrics

    pairs = [Pair(f"p{k}", images[k], images[k + 3], "motion", float(k)) for k in range(3)]
    metrics = ["lapv", "teng", "blur_effect", "s3"]
    rank_metrics(pairs, tmp_path / "local", metrics=metrics, n_boot=50, cache=None, progress=False,
                 executor="local")
    rank_metrics(pairs, tmp_path / "dask", metrics=metrics, n_boot=50, cache=None, progress=False,
                 executor=dask_cluster, workers=2)
    for name in ("scores.csv", "ranking.csv", "ranking_by_group.csv", "roc.csv"):
        assert (tmp_path / "local" / name).read_bytes() == (tmp_path / "dask" / name).read_bytes(), name


def test_suite_figures_identical_through_dask_and_failures_recorded(tmp_path, dask_cluster, write_arc_trajectory):
    from blurbench import suite as S

    write_arc_trajectory(tmp_path / "gt.txt", 60, 0.0, 0)
    write_arc_trajectory(tmp_path / "est.txt", 60, 0.005, 1)
    jobs = [{"name": "traj/se3", "kind": "eval", "est": "{shared}/est.txt", "gt": "{shared}/gt.txt",
             "alignment": "se3", "plots": False},
            {"name": "traj/sim3", "kind": "eval", "est": "{shared}/est.txt", "gt": "{shared}/gt.txt",
             "alignment": "sim3", "plots": False},
            {"name": "synth/pairs", "kind": "synthesize", "seq": "demo",
             "seq_options": {"width": 48, "height": 32, "num_frames": 4}, "pairs": True, "subframes": 2,
             "exposure": 1.0, "preview": False},
            {"name": "study", "kind": "rank", "pairs": ["{work}/synth/pairs-data"], "metrics": ["lapv", "teng"],
             "bootstrap": 20}]
    sp = tmp_path / "suite.yaml"
    sp.write_text(yaml.safe_dump({"jobs": jobs}))
    sub = S.Substitution(tmp_path, tmp_path / "w")
    deps = S.job_dependencies([S.Job(j.name, j.kind, j.data_kind, sub(j.options)) for j in S.load_suite(sp)],
                              tmp_path / "w")
    assert deps["study"] == {"synth/pairs"} and not deps["traj/se3"]  # the rank job waits for its pairs
    local = S.run_suite(sp, tmp_path / "local", shared_data=tmp_path, progress=False)
    dask = S.run_suite(sp, tmp_path / "dask", shared_data=tmp_path, progress=False, executor=dask_cluster)
    assert [Path(p).name for p in local] == [Path(p).name for p in dask] == ["se3", "sim3", "pairs", "study"]
    for name in ("traj/se3", "traj/sim3", "synth/pairs"):
        a = json.loads((tmp_path / "local" / name / "metrics.json").read_text())
        b = json.loads((tmp_path / "dask" / name / "metrics.json").read_text())
        for k in ("ate_rmse_m", "rpe_trans_rmse_m", "psnr_db", "ssim"):
            assert a.get(k) == b.get(k), (name, k)
    assert (tmp_path / "local/study/ranking.csv").read_bytes() == (tmp_path / "dask/study/ranking.csv").read_bytes()

    jobs[1]["alignment"] = "similarity"  # an invalid option: that job fails, the others finish
    sp.write_text(yaml.safe_dump({"jobs": jobs[:2]}))
    with pytest.raises(S.SuiteJobsFailed, match="traj/sim3") as e:
        S.run_suite(sp, tmp_path / "failing", shared_data=tmp_path, progress=False, executor=dask_cluster)
    assert set(e.value.failures) == {"traj/sim3"}
    assert (tmp_path / "failing/traj/se3/metrics.json").is_file()


def test_suite_resume_skips_finished_jobs_and_reruns_what_changed(tmp_path, write_arc_trajectory):
    """`report --suite --resume`: a second run skips every finished job (same content key); a job whose options
    changed runs again, and so does a job that reads one that ran again."""
    from blurbench import suite as S

    write_arc_trajectory(tmp_path / "gt.txt", 40, 0.0, 0)
    write_arc_trajectory(tmp_path / "est.txt", 40, 0.005, 1)
    jobs = [{"name": "traj/se3", "kind": "eval", "est": "{shared}/est.txt", "gt": "{shared}/gt.txt",
             "alignment": "se3", "plots": False},
            {"name": "synth/pairs", "kind": "synthesize", "seq": "demo",
             "seq_options": {"width": 48, "height": 32, "num_frames": 3}, "pairs": True, "subframes": 2,
             "exposure": 1.0, "preview": False},
            {"name": "study", "kind": "rank", "pairs": ["{work}/synth/pairs-data"], "metrics": ["lapv"],
             "bootstrap": 10}]
    sp = tmp_path / "suite.yaml"
    sp.write_text(yaml.safe_dump({"jobs": jobs}))
    work = tmp_path / "w"
    results = {"traj/se3": "metrics.json", "synth/pairs": "metrics.json", "study": "ranking.csv"}

    def stamps():
        return {n: (work / n / f).stat().st_mtime_ns for n, f in results.items()}

    S.run_suite(sp, work, shared_data=tmp_path, progress=False, resume=True)
    first = stamps()
    assert all((work / n / S.DONE_MARKER).is_file() for n in results)
    S.run_suite(sp, work, shared_data=tmp_path, progress=False, resume=True)
    assert stamps() == first  # nothing ran again
    jobs[1]["subframes"] = 3  # the synthesis changes: it and the study that reads it run again, the eval does not
    sp.write_text(yaml.safe_dump({"jobs": jobs}))
    S.run_suite(sp, work, shared_data=tmp_path, progress=False, resume=True)
    again = stamps()
    assert again["traj/se3"] == first["traj/se3"]
    assert again["synth/pairs"] != first["synth/pairs"] and again["study"] != first["study"]
    S.run_suite(sp, work, shared_data=tmp_path, progress=False)  # without --resume every job runs
    assert all(v != again[k] for k, v in stamps().items())


_WRITER = """
import sys
from pathlib import Path
from blurbench.metrics.scoring import ScoreCache
c = ScoreCache(Path(sys.argv[1]))
for k in range(150):
    c.put_many([(f"{sys.argv[2]}-{k}", m, float(k), None) for m in ("lapv", "teng")])
print(c.db.execute("PRAGMA journal_mode").fetchone()[0])
"""


def test_score_cache_takes_two_writing_processes_at_once(tmp_path):
    from blurbench.metrics.scoring import ScoreCache

    db = tmp_path / "scores.sqlite"
    procs = [subprocess.Popen([sys.executable, "-c", _WRITER, str(db), tag], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for tag in ("a", "b")]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1] for o in outs]
    assert all(o[0].strip() == "wal" for o in outs)
    c = ScoreCache(db)
    assert c.db.execute("SELECT COUNT(*) FROM scores").fetchone()[0] == 2 * 150 * 2
    assert c.get("a-149", "teng") == (149.0, None) and c.get("b-0", "lapv") == (0.0, None)


def test_bench_score_writes_the_scaling_artefact(tmp_path, images, capsys):
    from blurbench.cli import main

    assert main(["-q", "bench", "score", "--images", str(images[0].parent), "--executor", "local", "--workers", "1",
                 "--metrics", "lapv,teng", "--limit", "4", "--out", str(tmp_path)]) == 0
    art = json.loads((tmp_path / "score-scaling.json").read_text())
    assert art["name"] == "score-scaling" and art["environment"]["threads"] == 1
    (row,) = art["rows"]
    assert (row["workers"], row["images"], row["identical_scores"]) == (1, 4, True) and row["images_per_s"] > 0
    assert json.loads(capsys.readouterr().out)["metrics"] == ["lapv", "teng"]

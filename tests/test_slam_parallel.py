"""``mode=parallel``: the map back end in its own worker thread (:class:`blurbench.slam.backend.BackendWorker`).

- Where the back end never moves a keyframe the front end already tracks against (no loop, no pose refinement
  through the map) and the front end does not read the map (``refine_with_map`` off), the front end sees exactly
  what the sequential loop sees, so the two modes write the same trajectory, keyframes and frame records.
- Where it does move them (pose refinement through the map, loop closure), the front end tracks against the back
  end as it was ``parallel_lag`` keyframes ago (the fixed-lag view), not the newest state the sequential loop
  sees; non-keyframes are stored relative to their keyframe, so the corrections reach them at the end either way.
  The view depends on the keyframes made, never on timing: a parallel run whose worker is slowed down writes the
  same outputs, and ``parallel_lag=0`` writes the sequential ones. The trajectories then differ by what the refinement moves a
  keyframe between its insertion and the next keyframes (sub-millimetre here); the ATE is held to 25 % of the
  sequential one plus 0.2 mm, and the keyframe count (the policy looks at motion relative to the last keyframe,
  which the lag barely changes) to within one in five.
- An exception in the worker fails the run with that exception (no hang), and the worker stops.
- A checkpoint waits for the queue to drain, so a checkpoint of a parallel run holds every keyframe its records
  refer to, and ``--resume`` continues it.

Sequential mode's outputs are covered by the existing SLAM tests (test_slam_resume: resumed = uninterrupted, to
the byte).
"""

from __future__ import annotations

import csv
import threading
import time

import pytest
import torch

from blurbench.config import build_config
from blurbench.datasets import open_sequence
from blurbench.errors import ConfigError
from blurbench.slam import SlamConfig, SlamSystem
from blurbench.slam.checkpoint import CHECKPOINT

CFG = {"width": 96, "height": 72, "threads": 2, "final_iterations": 5, "global_iterations": 3, "global_every": 3,
       "mapping.iterations": 4, "keyframe_translation_m": 0.01, "keyframe_rotation_deg": 1.0,
       "checkpoint_every": 0, "heldout_every": 4, "write_renders": False}
TIMINGS = {"time_s", "route_s", "track_s", "keyframe_s"}


def _run(seq, out, **over):
    res = SlamSystem(seq, build_config(SlamConfig, {**CFG, **over}), out, progress=False).run()
    assert not res.interrupted
    return res


def _outputs(out):
    rows = [{k: v for k, v in r.items() if k not in TIMINGS} for r in csv.DictReader(open(out / "frames.csv"))]
    return (out / "trajectory.txt").read_bytes(), (out / "keyframes.txt").read_bytes(), rows


def _no_worker_threads():
    return not any(t.name == "blurbench-map-backend" and t.is_alive() for t in threading.enumerate())


@pytest.fixture(scope="module")
def seq():
    return open_sequence("demo:96x72", num_frames=14)


def test_mode_is_validated():
    with pytest.raises(ConfigError, match="mode"):
        build_config(SlamConfig, {"mode": "threads"})
    with pytest.raises(ConfigError, match="parallel_threads"):
        build_config(SlamConfig, {"parallel_threads": 0})
    assert SlamConfig().mode == "sequential"


def test_parallel_equals_sequential_when_keyframes_do_not_move(seq, tmp_path):
    over = {"loop_closure": False}
    _run(seq, tmp_path / "seq", **over)
    res = _run(seq, tmp_path / "par", mode="parallel", **over)
    assert res.keyframes >= 4
    assert _outputs(tmp_path / "par") == _outputs(tmp_path / "seq")
    assert _no_worker_threads()


def test_parallel_close_to_sequential_with_pose_refinement(seq, tmp_path):
    over = {"mapping.optimize_poses": True}
    s = _run(seq, tmp_path / "seq", **over)
    p = _run(seq, tmp_path / "par", mode="parallel", parallel_threads=1, **over)
    assert p.frames == s.frames
    assert abs(p.keyframes - s.keyframes) <= max(1, s.keyframes // 5)
    ate_s, ate_p = s.metrics["ate_rmse_m"], p.metrics["ate_rmse_m"]
    assert abs(ate_p - ate_s) <= 0.25 * ate_s + 2e-4, (ate_s, ate_p)
    assert torch.get_num_threads() == 2  # the main thread's count is back for what follows the run


def _slow_worker(sysm, delays):
    """Slow the back end's keyframe jobs down by ``delays`` seconds (cycled): another timing, the same input."""
    real_insert = sysm.backend.insert
    calls = []

    def insert(*a, **k):
        time.sleep(delays[len(calls) % len(delays)])
        calls.append(1)
        return real_insert(*a, **k)

    sysm.backend.insert = insert
    return calls


@pytest.mark.parametrize("lag", [0, 1])
def test_the_fixed_lag_view_makes_a_parallel_run_independent_of_timing(seq, tmp_path, lag):
    """Pose refinement moves keyframes while the front end tracks: a run whose worker is slowed down (the front
    end then waits for the view it needs) writes the very outputs of one that is not; lag 0 the sequential ones."""
    over = {"mapping.optimize_poses": True, "mode": "parallel", "parallel_lag": lag}
    _run(seq, tmp_path / "fast", **over)
    sysm = SlamSystem(seq, build_config(SlamConfig, {**CFG, **over}), tmp_path / "slow", progress=False)
    calls = _slow_worker(sysm, (0.3, 0.0, 0.6))
    assert not sysm.run().interrupted and len(calls) >= 4
    assert _outputs(tmp_path / "slow") == _outputs(tmp_path / "fast")
    if lag == 0:
        _run(seq, tmp_path / "seq", **{**over, "mode": "sequential"})
        assert _outputs(tmp_path / "fast") == _outputs(tmp_path / "seq")
    assert _no_worker_threads()


def test_parallel_lag_is_validated():
    with pytest.raises(ConfigError, match="parallel_lag"):
        build_config(SlamConfig, {"parallel_lag": -1})
    assert SlamConfig().parallel_lag == 1


def test_backend_exception_reaches_the_main_thread(seq, tmp_path):
    sysm = SlamSystem(seq, build_config(SlamConfig, {**CFG, "mode": "parallel"}), tmp_path / "o", progress=False)
    real_insert = sysm.backend.insert
    calls = []

    def insert(*a, **k):
        calls.append(threading.current_thread().name)
        if len(calls) == 3:
            raise RuntimeError("boom in the back end")
        return real_insert(*a, **k)

    sysm.backend.insert = insert
    t0 = time.perf_counter()
    with pytest.raises(RuntimeError, match="boom in the back end") as ei:
        sysm.run()
    assert time.perf_counter() - t0 < 120
    assert calls and all(n == "blurbench-map-backend" for n in calls)
    assert any("map back end worker" in n for n in getattr(ei.value, "__notes__", []))
    assert _no_worker_threads()


def test_ctrl_c_checkpoint_drains_and_resumes(seq, tmp_path):
    cfg = build_config(SlamConfig, {**CFG, "mode": "parallel", "checkpoint_every": 2})
    out = tmp_path / "o"
    sysm = SlamSystem(seq, cfg, out, progress=False)
    real_step = sysm.step

    def step(k):
        if k == 9:
            raise KeyboardInterrupt
        return real_step(k)

    sysm.step = step
    res = sysm.run()
    assert res.interrupted and _no_worker_threads()
    state = torch.load(out / CHECKPOINT, map_location="cpu", weights_only=False)
    assert state["next"] == 9
    # every keyframe a record refers to was mapped before the checkpoint was written
    assert len(state["keyframes"]) == 1 + max(r["ref_kf"] for r in state["records"])
    res2 = SlamSystem(seq, cfg, out, progress=False).run(resume=True)
    assert not res2.interrupted and res2.frames == len(seq)
    assert not (out / CHECKPOINT).exists()
    traj = (out / "trajectory.txt").read_text().split("\n")
    assert len([ln for ln in traj if ln and not ln.startswith("#")]) == len(seq)
    assert _no_worker_threads()


def test_parallel_frame_to_model_renders_the_snapshot(seq, tmp_path):
    """refine_with_map: the front end renders the map the worker last published (a clone), never the live one."""
    sysm = SlamSystem(seq, build_config(SlamConfig, {**CFG, "mode": "parallel", "refine_with_map": True}),
                      tmp_path / "o", progress=False)
    live = sysm.backend.gmap
    rendered = []
    real_render = sysm.worker.render

    def render(T_wc):
        args = sysm.worker._snap.render_args
        assert args is not None and all(a.data_ptr() != b.data_ptr() for a, b in zip(args, live.render_args()))
        rendered.append(len(args[0]))
        return real_render(T_wc)

    sysm.tracker.render = render
    res = sysm.run()
    assert rendered and res.frames == len(seq) and res.metrics["ate_rmse_m"] < 0.05

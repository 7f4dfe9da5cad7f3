"""A resumed SLAM run writes what an uninterrupted one does: the same trajectory, keyframes and per-frame records
(timings aside), whether it stopped in a crash (the last periodic checkpoint) or by Ctrl-C (the checkpoint
written on the way out) — every stage's state is in the checkpoint, and keyframes are rebuilt with the live loop's
builder (the same tracking image), and the map (``map.ply``) is the same to the byte: densification draws from the
mapper's own generator, whose state the checkpoint keeps. Two uninterrupted runs give one map too (torch's global
generator, which a fresh process seeds at random, is not used)."""

from __future__ import annotations

import csv

import pytest
import torch

from blurbench.config import build_config
from blurbench.datasets import open_sequence
from blurbench.slam import SlamConfig, SlamSystem

# every frame after the first deblurred (deblurred keyframes, blur-aware tracking), keyframes often, tracked on the
# deblurred image (the rule a resumed keyframe must rebuild), held-out frames, a final refinement
CFG = {"width": 96, "height": 72, "threads": 2, "final_iterations": 5, "global_iterations": 3, "global_every": 2,
       "mapping.iterations": 4, "blur_handling": "all", "deblur_iterations": 2, "track_on": "deblurred",
       "keyframe_translation_m": 0.01, "keyframe_rotation_deg": 1.0, "checkpoint_every": 1, "heldout_every": 4}
TIMINGS = {"time_s", "route_s", "track_s", "keyframe_s"}


def _outputs(out) -> dict[str, object]:
    rows = [{k: v for k, v in r.items() if k not in TIMINGS} for r in csv.DictReader(open(out / "frames.csv"))]
    return {"trajectory": (out / "trajectory.txt").read_bytes(), "keyframes": (out / "keyframes.txt").read_bytes(),
            "frames": rows, "map": (out / "map.ply").read_bytes()}


@pytest.fixture(scope="module")
def seq():
    return open_sequence("demo:96x72", num_frames=9)


@pytest.fixture(scope="module")
def uninterrupted(seq, tmp_path_factory):
    out = tmp_path_factory.mktemp("resume") / "full"
    torch.manual_seed(0)  # not what the run depends on: the resumed runs below use other global seeds
    res = SlamSystem(seq, build_config(SlamConfig, CFG), out, progress=False).run()
    assert res.keyframes >= 4 and not res.interrupted
    return _outputs(out)


@pytest.mark.parametrize("how", ["crash", "ctrl-c"])
def test_resumed_run_equals_uninterrupted(seq, uninterrupted, tmp_path, how):
    cfg = build_config(SlamConfig, CFG)
    out = tmp_path / "o"
    torch.manual_seed(7)
    sysm = SlamSystem(seq, cfg, out, progress=False)
    real_step = sysm.step
    stop = 6 if how == "crash" else 5

    def step(k):
        if k == stop:
            raise KeyboardInterrupt if how == "ctrl-c" else RuntimeError("simulated crash")
        return real_step(k)

    sysm.step = step
    if how == "crash":
        with pytest.raises(RuntimeError, match="simulated crash"):
            sysm.run()
    else:
        assert sysm.run().interrupted
    assert (out / "checkpoint.pt").is_file()
    torch.manual_seed(123)  # the checkpoint restores the random state, whatever the process's is
    done = SlamSystem(seq, cfg, out, progress=False).run(resume=True)
    assert not done.interrupted and done.frames == len(seq)
    got = _outputs(out)
    for name in ("trajectory", "keyframes", "frames", "map"):
        assert got[name] == uninterrupted[name], name

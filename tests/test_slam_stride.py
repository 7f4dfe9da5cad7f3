"""The SLAM system gives the motion model the real time between the frames it processes: the same synthesized blurry
sequence processed at stride 1 and at stride 2 models the same exposure (blur-kernel length) for a frame processed
in both, where taking the motion since the previous *processed* frame as one frame interval made it ~2× too long."""

from __future__ import annotations

import json

import numpy as np
import pytest

from blurbench.config import build_config
from blurbench.datasets import open_sequence
from blurbench.geometry import invert_T
from blurbench.motion import exposure_poses, subframe_poses
from blurbench.slam import SlamConfig, SlamSystem
from blurbench.synth import SynthConfig, synthesize
from blurbench.synth.pipeline import blur_path_lengths

# every frame after the first goes through the deblurring path (and so gets exposure poses: restore_frames=all, not
# only keyframes); nothing slow on top
FAST = {"width": 160, "height": 120, "threads": 2, "final_iterations": 0, "mapping.iterations": 2,
        "blur_handling": "all", "restore_frames": "all",
        "deblurrer": "none", "blur_aware_tracking": False, "loop_closure": False,
        "write_renders": False, "heldout_every": 0, "exposure_fraction": 1.0}


@pytest.fixture(scope="module")
def blurred(tmp_path_factory):
    """5 demo frames (30 Hz, fr1_desk motion) exposed for the whole frame interval (re-projection sub-frames)."""
    out = tmp_path_factory.mktemp("stride") / "blurred"
    seq = open_sequence("demo", width=160, height=120, num_frames=5)
    synthesize(seq, SynthConfig(subframes=7, exposure=1.0, source="reprojection", preview=False), out,
               progress=False)
    return open_sequence(out), json.loads((out / "manifest.json").read_text())


def _exposures(seq, stride: int, out) -> tuple[SlamSystem, dict]:
    """Run at ``stride``; the exposure poses the system gave the deblurring step, by sequence index."""
    sysm = SlamSystem(seq, build_config(SlamConfig, FAST, {"stride": stride}), out, progress=False)
    got, real = {}, sysm.router.restore

    def restore(rgb, dec, *a, exposure=None, **k):
        got[sysm.indices[len(sysm.records)]] = exposure
        return real(rgb, dec, *a, exposure=exposure, **k)

    sysm.router.restore = restore
    sysm.run()
    return sysm, got


def test_stride_does_not_change_the_exposure(blurred, tmp_path):
    seq, manifest = blurred
    i = 4  # processed at stride 1 (after frame 3) and at stride 2 (after frame 2)
    s1, ex1 = _exposures(seq, 1, tmp_path / "s1")
    s2, ex2 = _exposures(seq, 2, tmp_path / "s2")
    assert s2.indices == [0, 2, 4] and s1.frame_period_s == pytest.approx(1 / 30, rel=1e-3)
    K, depth, frame = seq.intrinsics.K, seq[i].depth_m(), seq[i]

    def length(ex) -> float:  # mean image path length (px) of the scene points over the modelled exposure
        poses = [ex.T_wc_mid @ invert_T(T) for T in subframe_poses(ex.T_c_start_c_mid, ex.T_c_end_c_mid, 17,
                                                                    "endpoints")]
        return float(blur_path_lengths(depth, K, ex.T_wc_mid, np.stack(poses)).mean())

    E = manifest["frames"][i]["exposure_s"]  # the synthesized exposure: one frame period
    ts = seq.timestamps_s

    def truth(j: int) -> float:  # the same backward-difference model on the true poses, from frame j
        return length(exposure_poses(frame.T_wc, seq[j].T_wc, E, ts[i] - ts[j]))

    L1, L2 = length(ex1[i]), length(ex2[i])
    T1, T2 = truth(i - 1), truth(i - 2)
    # each stride's kernel is what its velocity estimate gives on the true trajectory, to the tracking error
    # (measured: 1.4 % and 0.6 %; the poses are ~2 mm off over ~1 cm of motion per frame)
    assert L1 == pytest.approx(T1, rel=0.05) and L2 == pytest.approx(T2, rel=0.05)
    # the two strides agree up to the model's own difference: a backward difference over two frame periods
    # averages the velocity over a longer span (the camera decelerates here: 5.3 % on the true poses) + tracking
    assert abs(L2 / L1 - 1) <= abs(T2 / T1 - 1) + 0.05
    # ... and both are near the synthesized blur (manifest: the true path over the true exposure)
    assert L1 == pytest.approx(manifest["frames"][i]["blur_path_mean_px"], rel=0.05 + abs(T1 / T2 - 1))
    # before: the stride-2 motion was taken as one frame interval, a kernel ~2x too long
    old = length(exposure_poses(ex2[i].T_wc_mid, s2.pose_of(s2.records[1]), 1.0, 1.0))
    assert old / L1 > 1.7

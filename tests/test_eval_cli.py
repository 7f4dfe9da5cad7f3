"""``blurbench eval`` as a user runs it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from blurbench.cli import main


@pytest.fixture()
def fr1(tum_groundtruth_dir):
    return tum_groundtruth_dir / "freiburg1_xyz-groundtruth.txt", tum_groundtruth_dir / "freiburg1_xyz-rgbdslam.txt"


def test_eval_writes_metrics_plots_and_contract(fr1, tmp_path, capsys):
    gt, est = fr1
    out = tmp_path / "ev"
    assert main(["-q", "eval", "--est", str(est), "--gt", str(gt), "--align", "se3", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "ATE RMSE" in text and "RPE rot RMSE" in text
    m = json.loads((out / "metrics.json").read_text())
    for k in ("ate_rmse_m", "ate_mean_m", "ate_max_m", "rpe_trans_rmse_m", "rpe_rot_rmse_deg", "num_associated",
              "alignment", "scale", "psnr_db", "ssim", "lpips"):
        assert k in m
    assert m["alignment"] == "se3" and m["scale"] == 1.0 and m["psnr_db"] is None
    assert m["contract"]["association"]["max_diff_s"] == 0.01 and m["contract"]["versions"]["blurbench"]
    for png in ("trajectory_top.png", "ate_over_time.png", "ate_histogram.png"):
        assert (out / png).stat().st_size > 5000
    assert (out / "config.yaml").is_file()
    # sim3 on an RGB-D estimate changes the scale only slightly and cannot do worse
    assert main(["-q", "eval", "--est", str(est), "--gt", str(gt), "--align", "sim3", "--out", str(tmp_path / "s")]) == 0
    s = json.loads((tmp_path / "s" / "metrics.json").read_text())
    assert s["ate_rmse_m"] <= m["ate_rmse_m"] + 1e-12 and abs(s["scale"] - 1) < 0.1


def test_eval_bad_inputs_are_clear(fr1, tmp_path, capsys):
    gt, est = fr1
    bad = tmp_path / "est.txt"
    lines = est.read_text().splitlines()
    data = [i for i, ln in enumerate(lines) if ln and not ln.startswith("#")]
    lines[data[5]] = "1305031102.175304 1.0 2.0 nan 0 0 0 1"
    bad.write_text("\n".join(lines) + "\n")
    assert main(["eval", "--est", str(bad), "--gt", str(gt)]) == 2
    err = capsys.readouterr().err
    assert "est.txt" in err and f"line {data[5] + 1}" in err and "NaN" in err
    far = tmp_path / "far.txt"
    far.write_text("\n".join(f"{100.0 + k:.6f} 0 0 0 0 0 0 1" for k in range(5)) + "\n")
    assert main(["eval", "--est", str(far), "--gt", str(gt)]) == 2
    assert "no associated poses" in capsys.readouterr().err
    two = tmp_path / "two.txt"
    two.write_text("\n".join(lines[:data[1] + 1]) + "\n")
    assert main(["eval", "--est", str(two), "--gt", str(gt), "--align", "sim3"]) == 2
    assert "at least 3" in capsys.readouterr().err
    assert main(["eval", "--est", str(est)]) == 2
    assert "both --est and --gt" in capsys.readouterr().err


def test_eval_renders_only(tmp_path, capsys):
    from blurbench.io import write_image

    rng = np.random.default_rng(0)
    (tmp_path / "r").mkdir()
    (tmp_path / "g").mkdir()
    for k in range(3):
        g = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
        r = np.clip(g.astype(int) + rng.integers(-8, 9, g.shape), 0, 255).astype(np.uint8)
        write_image(tmp_path / "g" / f"{k:03d}.png", g)
        write_image(tmp_path / "r" / f"{k:03d}.png", r)
    out = tmp_path / "ev"
    assert main(["-q", "eval", "--renders", str(tmp_path / "r"), "--gt-images", str(tmp_path / "g"), "--out",
                 str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert 25 < m["psnr_db"] < 40 and 0 < m["ssim"] < 1 and m["ate_rmse_m"] is None
    assert m["lpips"] is None and "unavailable" in m["contract"]["images"]["lpips"]
    assert len((out / "per_image.csv").read_text().splitlines()) == 4
    write_image(tmp_path / "r" / "001.png", np.zeros((20, 20, 3), np.uint8))
    assert main(["eval", "--renders", str(tmp_path / "r"), "--gt-images", str(tmp_path / "g")]) == 2
    assert "001.png" in capsys.readouterr().err


FIGURES = ("ate_rmse_m", "ate_mean_m", "ate_max_m", "rpe_trans_rmse_m", "rpe_rot_rmse_deg", "num_associated",
           "alignment", "scale")


@pytest.mark.parametrize("evo_flags,align", [(["-a"], "se3"), (["-a", "-s"], "sim3"), ([], "none"),
                                             (["--align", "--correct_scale"], "sim3")])
def test_evo_positional_form_equals_flag_form(fr1, tmp_path, evo_flags, align):
    gt, est = fr1
    a, b = tmp_path / "evo", tmp_path / "flags"
    assert main(["-q", "eval", "tum", str(gt), str(est), *evo_flags, "--no-plots", "--out", str(a)]) == 0
    assert main(["-q", "eval", "--est", str(est), "--gt", str(gt), "--align", align, "--no-plots",
                 "--out", str(b)]) == 0
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (a, b))
    assert ma["alignment"] == align
    assert {k: ma[k] for k in FIGURES} == {k: mb[k] for k in FIGURES}


def test_evo_positional_form_maps_formats_and_refuses_what_it_cannot_do(fr1, capsys):
    from blurbench.cli import _evo_positional_form, build_parser

    p = build_parser()
    for fmt, est_fmt in (("tum", "tum"), ("kitti", "kitti"), ("euroc", None)):
        args = p.parse_args(["eval", fmt, "ref.txt", "est.txt", "-a"])
        _evo_positional_form(args)
        assert (args.gt, args.est, args.cfg_gt_format, args.cfg_est_format, args.cfg_alignment) == (
            "ref.txt", "est.txt", fmt, est_fmt, "se3")
    args = p.parse_args(["eval", "--est", "e", "--gt", "g", "-s"])  # flag form: -s turns the default se3 into sim3
    _evo_positional_form(args)
    assert args.cfg_alignment == "sim3"
    gt, est = fr1
    assert main(["eval", "tum", str(gt), str(est), "-s"]) == 2  # evo's scale-only correction
    assert "-s/--correct_scale without -a" in capsys.readouterr().err
    assert main(["eval", "bag", str(gt), str(est)]) == 2
    assert "FORMAT REF EST" in capsys.readouterr().err
    assert main(["eval", "tum", str(gt), str(est), "--est", str(est)]) == 2
    assert "not both" in capsys.readouterr().err

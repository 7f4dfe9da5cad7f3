"""``blurbench report``: leaderboard files, paper reference labelling, baseline regression check, suites."""

from __future__ import annotations

import json
import re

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


def test_committed_baseline_matches_committed_suite():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    suite = yaml.safe_load((root / "reports" / "suite.yaml").read_text())
    base = json.loads((root / "reports" / "baseline.json").read_text())
    scored = {j["name"] for j in suite["jobs"] if j["kind"] in ("eval", "synthesize", "slam")}
    assert scored == set(base)  # every scored job is tracked; rank jobs add tables, not tracked figures

"""The library, not the CLI, writes config.yaml (issue 16): a notebook calling the library gets the same file."""

from __future__ import annotations

import yaml


def test_run_eval_writes_config_yaml(tmp_path):
    from blurbench.evaluation.run import EvalConfig, run_eval

    lines = [f"{i * 0.1:.6f} {0.01 * i:.6f} 0 0 0 0 0 1" for i in range(30)]
    for name in ("est.txt", "gt.txt"):
        (tmp_path / name).write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    result, written = run_eval(tmp_path / "est.txt", tmp_path / "gt.txt", out, EvalConfig(plots=False))
    assert out / "config.yaml" in written and (out / "metrics.json").is_file()
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["est"] == str(tmp_path / "est.txt") and cfg["plots"] is False

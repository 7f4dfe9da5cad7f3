"""The command line as a user meets it: help texts, the demo job, errors, configuration layering."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml

from blurbench import artifacts
from blurbench.cli import build_parser, main


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "blurbench", *args], capture_output=True, text=True, timeout=300)


def test_every_command_has_help_with_defaults(capsys):
    top = run_cli("--help")
    assert top.returncode == 0
    for cmd in ("synthesize", "datasets", "bench"):
        assert cmd in top.stdout
    for cmd in (["synthesize"], ["datasets", "list"], ["datasets", "download"], ["datasets", "verify"],
                ["datasets", "info"], ["bench", "synth"]):
        with pytest.raises(SystemExit) as e:
            main([*cmd, "--help"])
        assert e.value.code == 0
        out = capsys.readouterr().out
        assert "usage: blurbench " + " ".join(cmd) in out
    with pytest.raises(SystemExit):
        main(["synthesize", "--help"])
    text = capsys.readouterr().out
    # every synthesis option states its default; units are named where the option has one
    for opt in ("--subframes", "--exposure ", "--exposure-s", "--focal-length-mm", "--focus-m", "--seed", "--resume"):
        assert opt in text
    assert text.count("(default:") >= 25
    assert "seconds" in text and "metres" in text and "millimetres" in text


def _all_commands(parser, prefix=()):
    """Every command path of the parser (sub-commands of sub-commands included)."""
    import argparse

    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield (*prefix, name)
                yield from _all_commands(sub, (*prefix, name))


def test_every_command_and_subcommand_prints_help(capsys):
    cmds = list(_all_commands(build_parser()))
    assert ("slam",) in cmds and ("bench", "slam") in cmds and ("report",) in cmds and len(cmds) >= 20
    for cmd in cmds:
        with pytest.raises(SystemExit) as e:
            main([*cmd, "--help"])
        assert e.value.code == 0, cmd
        out = capsys.readouterr().out
        assert out.startswith("usage: blurbench " + " ".join(cmd)), cmd


def _leaf_fields(cls, prefix=""):
    """``{"section.option": (owning dataclass, field)}`` of every leaf field of a nested config dataclass."""
    import dataclasses
    import typing

    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            out.update(_leaf_fields(hints[f.name], f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = (cls, f)
    return out


def test_slam_list_options_covers_every_nested_option():
    """``slam --list-options`` prints every leaf of SlamConfig (tracking.*, mapping.*, growth.*, loop.* and the
    top-level ones) with its type, allowed values, default and the field's help text; the printed default, given
    back through ``--set``, is SlamConfig()'s; exit 0."""
    import re

    from blurbench.config import build_config, parse_set_pairs
    from blurbench.slam.config import SlamConfig

    r = run_cli("slam", "--list-options")
    assert r.returncode == 0, r.stderr
    entries, key = {}, None
    body, _, shortcuts = r.stdout.partition("\n\nShortcuts")
    for line in body.splitlines()[2:]:
        m = re.fullmatch(r"(\S+)  \((.*), default: (.*)\)", line)
        if m:
            key = m.group(1)
            entries[key] = {"type": m.group(2), "default": m.group(3), "help": []}
        else:
            assert line.startswith("    ") and key, line
            entries[key]["help"].append(line.strip())
    leaves = _leaf_fields(SlamConfig)
    assert set(entries) == set(leaves)
    assert len(leaves) > 100 and {"tracking.levels", "mapping.iterations", "growth.stride", "loop.backend",
                                  "width", "frontend.blur_handling", "frontend.richardson_lucy.iterations"} <= set(leaves)
    from blurbench.slam.config import SLAM_ALIASES

    assert all(f"\n{a}  ->  {t}" in shortcuts for a, t in SLAM_ALIASES.items())  # the shortcuts, listed after
    defaults = SlamConfig()
    for k, (cls, f) in leaves.items():
        e = entries[k]
        shown = re.sub(r" \[frontend\.deblurrer=\w+ only\]$", "", " ".join(e["help"]))  # a deblurrer's own option
        assert e["help"] and shown == " ".join(f.metadata["help"].split()), k  # help: one source
        # the default as printed, set back through --set, is the dataclass default
        rebuilt = build_config(SlamConfig, parse_set_pairs([f"{k}={e['default']}"]))
        obj_new, obj_old = rebuilt, defaults
        for part in k.split("."):
            obj_new, obj_old = getattr(obj_new, part), getattr(obj_old, part)
        assert obj_new == obj_old and type(obj_new) is type(obj_old), (k, e["default"], obj_old)
        if "choices" in f.metadata:
            assert f"one of: {'|'.join(f.metadata['choices'])}" in e["type"], k
            # the default is one of them (or unset: taken from elsewhere, which its help says)
            assert getattr(cls(), f.name) in f.metadata["choices"] + (None,), k
    assert entries["tracking.kernel"]["type"] == "str, one of: huber|student_t"
    assert entries["tracking.iterations"] == {**entries["tracking.iterations"], "type": "tuple[int, ...]",
                                              "default": "10,15,20"}
    assert entries["max_frames"]["type"] == "int | None" and entries["max_frames"]["default"] == "none"


def test_slam_help_points_at_list_options(capsys):
    with pytest.raises(SystemExit) as e:
        main(["slam", "--help"])
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--list-options prints every KEY" in text and "--list-options print every option" in text


def test_synthesize_help_lists_the_sensor_model(capsys):
    with pytest.raises(SystemExit):
        main(["synthesize", "--help"])
    text = capsys.readouterr().out
    for opt in ("--sensor-preset", "--sensor-depth-noise", "--sensor-depth-quantisation", "--sensor-vignetting",
                "--sensor-auto-exposure", "--sensor-depth-integration", "--burst-phase"):
        assert opt in text, opt


def test_synthesize_demo_end_to_end(tmp_path):
    out = tmp_path / "demo"
    r = run_cli("-q", "synthesize", "--seq", "demo", "--width", "80", "--height", "60", "--num-frames", "3",
                "--subframes", "3", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert f"wrote 3 frames to {out}" in r.stdout
    assert "groundtruth.txt" in r.stdout
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt", "exposure.txt", "manifest.json", "config.yaml",
                 "intrinsics.json", "preview.png"):
        assert (out / name).is_file(), name
    from blurbench.io import read_rgb

    sheet = read_rgb(out / "preview.png")
    assert sheet.shape[1] == 960 and sheet.shape[0] > 200  # image pairs above the blur-amount chart
    assert len(list((out / "rgb").iterdir())) == 3 == len(list((out / "sharp").iterdir()))
    assert not list(out.rglob("*.tmp*")), "temporary files left behind"
    # re-running without --resume refuses to overwrite; with --resume it completes instantly
    again = run_cli("-q", "synthesize", "--seq", "demo", "--width", "80", "--height", "60", "--num-frames", "3",
                    "--subframes", "3", "--out", str(out))
    assert again.returncode == 2 and "--resume" in again.stderr
    resumed = run_cli("-q", "synthesize", "--seq", "demo", "--width", "80", "--height", "60", "--num-frames", "3",
                      "--subframes", "3", "--out", str(out), "--resume")
    assert resumed.returncode == 0, resumed.stderr


def test_missing_named_sequence_prints_fetch_command(tmp_path):
    r = run_cli("synthesize", "--seq", "fr3_office", "--data-root", str(tmp_path), "--out", str(tmp_path / "o"))
    assert r.returncode == 2
    assert f"blurbench datasets download fr3_office --data-root {tmp_path}" in r.stderr
    assert "Traceback" not in r.stderr
    r = run_cli("synthesize", "--seq", "fr1_dsk", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "fr1_desk" in r.stderr  # did you mean


def test_config_file_flags_and_set_layering(tmp_path):
    cfg = tmp_path / "synth.yaml"
    cfg.write_text(yaml.safe_dump({"subframes": 5, "exposure": 0.25, "seed": 11}))
    out = tmp_path / "o"
    assert main(["-q", "synthesize", "--seq", "demo", "--width", "64", "--height", "48", "--num-frames", "2",
                 "--config", str(cfg), "--exposure", "0.5", "--set", "seed=3", "--out", str(out)]) == 0
    eff = yaml.safe_load((out / "config.yaml").read_text())
    assert eff["subframes"] == 5 and eff["exposure"] == 0.5 and eff["seed"] == 3 and eff["seq"] == "demo"
    man = json.loads((out / "manifest.json").read_text())
    assert man["config"]["subframes"] == 5 and man["versions"]["blurbench"]
    assert main(["-q", "synthesize", "--seq", "demo", "--set", "subframez=3", "--out", str(tmp_path / "x")]) == 2


def test_bad_option_values_are_clear_errors(tmp_path, capsys):
    assert main(["synthesize", "--subframes", "0", "--out", str(tmp_path / "a")]) == 2
    assert "subframes must be" in capsys.readouterr().err
    assert main(["synthesize", "--exposure", "fast", "--out", str(tmp_path / "b")]) == 2
    assert "exposure" in capsys.readouterr().err
    assert main(["synthesize", "--seq", str(tmp_path / "nowhere"), "--out", str(tmp_path / "c")]) == 2


def test_datasets_list_and_info(tmp_path, capsys):
    assert main(["datasets", "list", "--data-root", str(tmp_path), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    names = {r["name"] for r in rows}
    assert {"demo", "fr1_desk", "fr1_xyz", "fr1_room", "fr2_xyz", "fr2_desk", "fr3_office"} <= names
    assert all(r["present"] == "no" for r in rows if r["name"] != "demo")
    assert main(["datasets", "info", "demo"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["format"] == "demo" and info["depth"] and info["poses"]
    assert main(["datasets", "verify", "fr2_xyz", "--data-root", str(tmp_path)]) == 1
    assert "blurbench datasets download fr2_xyz" in capsys.readouterr().out


def test_parser_lists_only_working_commands():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert set(sub.choices) == {"synthesize", "eval", "report", "metrics", "weights", "score", "rank-metrics", "datasets",
                                "export", "bench", "slam", "sweep", "train", "deblur"}


def test_datasets_export_real_7scenes_to_tum(tmp_path, shared_data, capsys):
    src = shared_data / "7scenes_redkitchen"
    out = tmp_path / "kitchen_tum"
    assert main(["-q", "datasets", "export", str(src), "--out", str(out), "--max-frames", "3"]) == 0
    assert "exported 3 frames" in capsys.readouterr().out
    from blurbench.datasets import open_sequence

    back, orig = open_sequence(out), open_sequence(src)
    assert back.format == "tum" and len(back) == 3 and back.intrinsics == orig.intrinsics
    for a, b in zip(back, orig):
        assert a.timestamp_s == b.timestamp_s
        assert np.array_equal(a.rgb(), b.rgb())
        assert np.abs(a.depth_m() - b.depth_m()).max() <= 0.5 / 5000 + 1e-6
        assert np.allclose(a.T_wc, b.T_wc, atol=1e-9)
    assert main(["-q", "datasets", "export", str(src), "--out", str(out)]) == 2  # never overwrites


def test_bench_raster_writes_its_artefact_with_the_environment(tmp_path, capsys):
    assert main(["-q", "bench", "raster", "--sizes", "32x24", "--n", "64", "--repeats", "1", "--no-mapping",
                 "--backends", "reference", "--out", str(tmp_path)]) == 0
    printed = json.loads(capsys.readouterr().out)
    art = json.loads((tmp_path / "raster.json").read_text())
    assert art["rows"] == printed["rows"] and art["name"] == "raster"
    env = art["environment"]
    assert env["threads"] >= 1 and env["machine"]["cores"] and env["versions"]["torch"] and "commit" in env
    assert env["machine"]["matmul_gflops_1thread"] > 0
    assert env["machine"]["simd"] is None or set(env["machine"]["simd"]) <= set(artifacts.SIMD_FLAGS)


def test_the_machine_yardstick_is_a_product_rate_and_leaves_the_threads_alone():
    import torch

    before = torch.get_num_threads()
    g = artifacts.matmul_gflops(n=64, repeats=2)
    assert torch.get_num_threads() == before and 0 < g < 1e5

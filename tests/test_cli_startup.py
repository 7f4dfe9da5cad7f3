"""The commands a user meets first start without the heavy packages (torch, colour-science, OpenCV).

Each case runs the command in a fresh interpreter and reads ``sys.modules`` afterwards: a correctness test of what
gets imported, not a timing test (``blurbench --help`` took ~3 s when building the parser imported torch through
``blurbench.slam`` and ``blurbench.synth``; without them it starts in well under a second).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

GT = str(Path(__file__).resolve().parents[1] / "blurbench" / "data" / "fr1_desk_groundtruth.txt")

# Run ``argv`` lists through the CLI's main() in this fresh interpreter, then write which top-level packages were
# imported. ``ALL_HELP`` stands for ``--help`` of every command and sub-command, discovered from the parser itself.
_SCRIPT = r"""
import argparse, json, sys
from blurbench.cli import build_parser, main

def paths(parser, prefix=()):
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield (*prefix, name)
                yield from paths(sub, (*prefix, name))

runs = json.loads(sys.argv[2])
if runs == "ALL_HELP":
    runs = [["--help"]] + [[*p, "--help"] for p in paths(build_parser())]
codes = []
for argv in runs:
    try:
        codes.append(main(argv))
    except SystemExit as e:
        codes.append(e.code)
with open(sys.argv[1], "w") as fh:
    json.dump({"codes": codes, "runs": len(runs), "modules": sorted({m.split(".")[0] for m in sys.modules})}, fh)
"""

HEAVY = ("torch", "colour", "cv2")


def _imported(tmp_path, runs) -> dict:
    out = tmp_path / "modules.json"
    r = subprocess.run([sys.executable, "-c", _SCRIPT, str(out), json.dumps(runs)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert all(c == 0 for c in res["codes"]), (res["codes"], r.stderr[-2000:])
    return res


# command -> the heavy packages it must not import. metrics list registers every metric (their scipy / OpenCV
# imports are lazy, blurbench.lazy) and decides the deep metrics' availability with importlib.util.find_spec.
CASES = {
    "every --help": ("ALL_HELP", HEAVY),
    "slam --list-options": ([["slam", "--list-options"]], HEAVY),
    "datasets list": ([["datasets", "list", "--json"]], HEAVY),
    "metrics list": ([["metrics", "list", "--json"]], HEAVY + ("scipy",)),
    "eval": ([["eval", "--est", GT, "--gt", GT, "--no-plots"]], HEAVY),
}


@pytest.mark.parametrize("case", list(CASES))
def test_first_contact_commands_skip_heavy_imports(case, tmp_path, monkeypatch):
    runs, forbidden = CASES[case]
    if case == "datasets list":
        monkeypatch.setenv("BLURBENCH_DATA", str(tmp_path))
    res = _imported(tmp_path, runs)
    if runs == "ALL_HELP":
        assert res["runs"] >= 20  # every command and sub-command was asked for its help
    loaded = sorted(set(forbidden) & set(res["modules"]))
    assert not loaded, f"`blurbench {case}` imported {loaded}"


def test_lazy_packages_keep_their_public_names():
    """The package __init__s import on first access (PEP 562) but export the same names as before."""
    code = r"""
import sys
import blurbench.slam, blurbench.synth, blurbench.datasets
assert "torch" not in sys.modules and "cv2" not in sys.modules, sorted(m for m in ("torch", "cv2") if m in sys.modules)
from blurbench.slam import SlamConfig
from blurbench.synth import SynthConfig
from blurbench.datasets import CATALOG, find_named
SlamConfig(); SynthConfig(); assert find_named("fr1_desk") is not None and CATALOG
assert "torch" not in sys.modules and "cv2" not in sys.modules
from blurbench.slam import DemoInput, SlamResult, SlamSystem, open_slam_input, run_slam
from blurbench.synth import SynthResult, synthesize
from blurbench.datasets import READERS, Frame, Intrinsics, ReaderSpec, Sequence, detect_format, open_sequence
assert {"tum", "demo", "7scenes"} <= set(READERS), sorted(READERS)
for mod in (blurbench.slam, blurbench.synth, blurbench.datasets):
    assert set(mod.__all__) <= set(dir(mod))
    for name in mod.__all__:
        getattr(mod, name)
try:
    blurbench.slam.no_such_name
except AttributeError:
    pass
else:
    raise AssertionError("missing attribute did not raise")
# the moved config dataclasses are the same objects where they used to live
from blurbench.slam import config, gaussians, loop, mapping, tracking
assert tracking.TrackingConfig is config.TrackingConfig and mapping.MappingConfig is config.MappingConfig
assert gaussians.GrowthConfig is config.GrowthConfig and loop.LoopConfig is config.LoopConfig
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr

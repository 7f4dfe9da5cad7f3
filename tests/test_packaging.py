"""The declared dependency floors are the tested ones: every floor in pyproject.toml is pinned, at exactly that
version, in .ci/floors.txt (the lowest set the suite passed with; re-test with .ci/floors)."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _floors() -> dict[str, str]:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = list(meta["dependencies"])
    for extra in ("raw", "onnx"):
        reqs += meta["optional-dependencies"][extra]
    out = {}
    for r in reqs:
        m = re.fullmatch(r"([A-Za-z0-9_.\-]+)>=([0-9][0-9A-Za-z.]*)", r.strip())
        assert m, f"pyproject.toml: {r!r} is not of the form NAME>=VERSION (a floor that .ci/floors.txt can pin)"
        out[m.group(1).lower()] = m.group(2)
    return out


def _pins() -> dict[str, str]:
    pins = {}
    for line in (ROOT / ".ci" / "floors.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, _, version = line.partition("==")
            assert version, f".ci/floors.txt: {line!r} is not pinned with =="
            pins[name.strip().lower()] = version.strip()
    return pins


def _release(v: str) -> tuple[int, ...]:
    return tuple(int(p) for p in re.findall(r"\d+", v.split("+")[0]))


def test_every_floor_is_the_tested_pin():
    floors, pins = _floors(), _pins()
    missing = sorted(set(floors) - set(pins))
    assert not missing, f"floors without a tested pin in .ci/floors.txt: {missing}"
    for name, floor in floors.items():
        pin = _release(pins[name])
        # the pin is the floor (a floor "2.0" is met by the pin 2.0.0, "5.0" by 5.0.0.93: the first 5.0 wheel)
        assert pin[:len(_release(floor))] == _release(floor), f"{name}: floor {floor}, tested {pins[name]}"


def test_the_installed_versions_meet_the_floors():
    from importlib.metadata import version

    for name, floor in _floors().items():
        assert _release(version(name)) >= _release(floor), f"{name} {version(name)} is below the floor {floor}"


def test_the_shipped_models_are_package_data():
    """The shipped ONNX models and their sidecars go into the wheel: setuptools globs the package-data patterns
    (recursively) in the package folder, and git does not ignore the files (so a clean clone has them)."""
    import glob
    import subprocess

    patterns = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["blurbench"]
    matched = {p for pat in patterns for p in glob.glob(pat, root_dir=ROOT / "blurbench", recursive=True)}
    for rel in ("data/models/deblur_mid.onnx", "data/models/deblur_mid.json", "data/models/detector_cnn.onnx",
                "data/models/detector_cnn.json"):
        assert (ROOT / "blurbench" / rel).is_file(), rel
        assert rel in matched, f"{rel} is not matched by the package-data patterns {patterns}"
        ignored = subprocess.run(["git", "-C", str(ROOT), "check-ignore", "-q", f"blurbench/{rel}"])
        assert ignored.returncode == 1, f"blurbench/{rel} is git-ignored"

"""Benchmark artefacts: the JSON files under ``reports/bench/`` that every figure the README states comes from.

Each artefact records what was measured *and where*: the machine (CPU model, cores, architecture), the threads
torch used, the versions of the packages that matter, the commit of the code (and whether the tree had uncommitted
changes), the command line, and when. :func:`write_artifact` adds that block (``"environment"``) to a benchmark's
payload and writes it atomically.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from . import __version__
from .io import write_json_atomic

REPO_ROOT = Path(__file__).resolve().parents[1]
BENCH_DIR = REPO_ROOT / "reports" / "bench"
SCHEMA = "blurbench.bench.v1"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def git_commit(root: Path = REPO_ROOT) -> dict[str, Any]:
    """``{"commit": sha or None, "dirty": bool or None}`` of the checkout the code runs from."""
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        status = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=10, check=True).stdout
        return {"commit": sha, "dirty": bool(status.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def environment(threads: int | None = None) -> dict[str, Any]:
    """Machine, threads, versions and commit (see the module docstring)."""
    import numpy as np

    versions = {"blurbench": __version__, "python": platform.python_version(), "numpy": np.__version__}
    for mod, name in (("torch", "torch"), ("cv2", "opencv"), ("skimage", "scikit-image"), ("scipy", "scipy"),
                      ("onnxruntime", "onnxruntime")):
        try:
            versions[name] = __import__(mod).__version__
        except Exception:  # an optional package: recorded as absent
            versions[name] = None
    try:
        import torch

        torch_threads = torch.get_num_threads()
    except Exception:
        torch_threads = None
    return {"machine": {"cpu": _cpu_model(), "cores": os.cpu_count(), "arch": platform.machine(),
                        "system": f"{platform.system()} {platform.release()}"},
            "threads": threads if threads is not None else torch_threads, "versions": versions, **git_commit(),
            "command": " ".join(["blurbench", *sys.argv[1:]]) if sys.argv and sys.argv[0].endswith("blurbench")
            else " ".join(sys.argv), "written": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def write_artifact(name: str, payload: dict[str, Any], out_dir: str | Path | None = None,
                   threads: int | None = None) -> Path:
    """Write ``payload`` with its environment to ``<out_dir>/<name>.json`` (default ``reports/bench/``)."""
    path = Path(out_dir or BENCH_DIR) / f"{name}.json"
    write_json_atomic(path, {"schema": SCHEMA, "name": name, "environment": environment(threads), **payload})
    return path

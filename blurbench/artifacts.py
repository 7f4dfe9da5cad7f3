"""Benchmark artefacts: the JSON files under ``reports/bench/`` that every figure the README states comes from.

Each artefact records what was measured *and where*: the machine (CPU model, cores, architecture, the vector
instruction sets the CPU offers, and a one-thread matrix-product speed, so that frames/s of artefacts made on
different machines can be put side by side with the machines' speeds), the threads torch used, the versions of
the packages that matter, the commit of the code (and whether the tree had uncommitted changes), the command line,
and when. :func:`write_artifact` adds that block (``"environment"``) to a benchmark's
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


SIMD_FLAGS = ("avx512f", "avx2", "fma", "avx", "sse4_2", "neon", "asimd", "sve")
"""The vector instruction sets recorded in ``machine.simd`` (those of ``/proc/cpuinfo``'s flags present)."""


def _cpu_simd() -> list[str] | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("flags", "features")):
                flags = set(line.split(":", 1)[1].split())
                return [f for f in SIMD_FLAGS if f in flags]
    except OSError:
        pass
    return None


def matmul_gflops(n: int = 512, repeats: int = 5) -> float | None:
    """A one-thread speed figure of the machine: GFLOP/s of an ``n``×``n`` float32 matrix product in torch (the
    best of ``repeats``; ~0.1 s). Not a benchmark of blurbench: a yardstick recorded beside every artefact's
    frames/s, since the same code runs several times faster on one machine than on another."""
    try:
        import torch
    except ImportError:
        return None
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        gen = torch.Generator().manual_seed(0)
        a, b = torch.rand(n, n, generator=gen), torch.rand(n, n, generator=gen)
        best = float("inf")
        for _ in range(repeats + 1):  # the first product warms up
            t0 = time.perf_counter()
            torch.mm(a, b)
            best = min(best, time.perf_counter() - t0)
        return round(2.0 * n ** 3 / best / 1e9, 1)
    finally:
        torch.set_num_threads(threads)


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
                        "simd": _cpu_simd(), "matmul_gflops_1thread": matmul_gflops(),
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

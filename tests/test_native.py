"""The native z-buffer kernel against the torch path, and the fallback when it cannot be built."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from blurbench import native
from blurbench.datasets.tum import TUM_CAMERAS
from blurbench.geometry import make_T, rotation_exp
from blurbench.synth.warp import backproject, point_colors, warp_points

needs_native = pytest.mark.skipif(native.load() is None, reason="native kernels not built (no compiler?)")


def _points(seed=0, h=60, w=80):
    rng = np.random.default_rng(seed)
    depth = torch.from_numpy(rng.uniform(0.5, 4.0, (h, w)).astype(np.float32))
    depth[rng.random((h, w)) < 0.1] = 0  # invalid pixels are not lifted
    rgb = torch.from_numpy(rng.random((h * w, 3)).astype(np.float32))
    return depth, rgb


@needs_native
@pytest.mark.parametrize("lens", ["pinhole", "fr1"])
def test_native_matches_torch(lens):
    cam = TUM_CAMERAS["freiburg1"].scaled(80, 60)
    dist = cam.distortion if lens == "fr1" else ()
    K = torch.from_numpy(cam.K)
    depth, rgb = _points()
    X, idx = backproject(depth, K, dist)
    cols = point_colors(rgb, idx)
    for s in range(5):
        rng = np.random.default_rng(10 + s)
        T = torch.from_numpy(make_T(rotation_exp(rng.normal(0, 0.05, 3)), rng.normal(0, 0.05, 3)))
        a = warp_points(X, cols, K, T, (60, 80), distortion=dist, backend="torch")
        b = warp_points(X, cols, K, T, (60, 80), distortion=dist, backend="native")
        # float32 projections in a different order may round a rare pixel centre the other way
        assert (a[2] == b[2]).float().mean() > 0.999
        same = a[2] & b[2]
        assert (a[0] == b[0]).all(-1)[same].float().mean() > 0.999
        assert (a[1] - b[1]).abs()[same].median() < 1e-4
        assert torch.all(b[0][~b[2]] == 0) and torch.all(b[1][~b[2]] == 0)


@needs_native
def test_native_resolves_occlusion_like_torch():
    """Two points on one pixel: the nearer wins, whichever order they come in."""
    K = torch.tensor([[100.0, 0, 4.5], [0, 100.0, 4.5], [0, 0, 1]], dtype=torch.float64)
    X = torch.tensor([[0.0, 0.0], [0.0, 0.0], [2.0, 1.0]], dtype=torch.float32)  # same ray, depths 2 m and 1 m
    cols = torch.tensor([[1.0], [2.0], [0.0]])
    for backend in ("torch", "native"):
        out, dz, valid = warp_points(X, cols, K, torch.eye(4, dtype=torch.float64), (10, 10), backend=backend)
        assert out[4, 4, 0] == 2.0 and abs(dz[4, 4].item() - 1.0) < 1e-5 and int(valid.sum()) == 1


def test_failed_build_falls_back_with_a_warning(monkeypatch, caplog):
    import torch.utils.cpp_extension as ce

    def broken(*a, **k):
        raise RuntimeError("simulated compiler failure")

    native.load.cache_clear()
    monkeypatch.setattr(ce, "load", broken)
    monkeypatch.setenv("BLURBENCH_NATIVE", "jit")  # past the library built at install, to the compiler
    try:
        with caplog.at_level(logging.WARNING, logger="blurbench.native"):
            assert native.load() is None
        assert "could not be built" in caplog.text and "simulated compiler failure" in caplog.text
        assert native.capabilities() == {"zbuffer_splat": False}
        depth, rgb = _points()
        K = torch.from_numpy(TUM_CAMERAS["freiburg3"].scaled(80, 60).K)
        X, idx = backproject(depth, K)
        out = warp_points(X, point_colors(rgb, idx), K, torch.eye(4, dtype=torch.float64), (60, 80))
        assert bool(out[2].any())  # the torch path served the call
        with pytest.raises(RuntimeError, match="not available"):
            warp_points(X, point_colors(rgb, idx), K, torch.eye(4, dtype=torch.float64), (60, 80), backend="native")
    finally:
        native.load.cache_clear()


def test_disabled_by_environment(monkeypatch):
    native.load.cache_clear()
    monkeypatch.setenv("BLURBENCH_NATIVE", "0")
    try:
        assert native.load() is None
    finally:
        native.load.cache_clear()


def test_the_install_built_every_kernel_and_it_is_what_runs():
    """``pip install`` (setup.py) compiles the kernels; nothing is compiled at first use. An install made with
    BLURBENCH_BUILD_NATIVE=0 is the one case without them."""
    if os.environ.get("BLURBENCH_BUILD_NATIVE") == "0":
        pytest.skip("installed with BLURBENCH_BUILD_NATIVE=0")
    for k in native.KERNELS.values():
        assert native.prebuilt_path(k).is_file(), f"{native.prebuilt_path(k)} was not built at install"
    status = native.kernel_status()
    assert set(status) == set(native.KERNELS)
    assert all(v.startswith("prebuilt at install") for v in status.values()), status
    assert native.load_raster().tile_isa() in status["raster"]
    assert "native kernels: splat prebuilt" in native.describe()


def test_without_a_matching_prebuilt_library_the_kernel_is_compiled_at_first_use(monkeypatch, tmp_path):
    """The order: prebuilt, else the JIT compiler (into the cache), else the torch path."""
    import torch.utils.cpp_extension as ce

    calls = []

    def fake_compile(name, sources, build_directory, **kw):
        calls.append((name, build_directory))
        return "compiled module"

    monkeypatch.setattr(native, "prebuilt_path", lambda k: tmp_path / "absent.so")
    monkeypatch.setattr(ce, "load", fake_compile)
    monkeypatch.setenv("BLURBENCH_CACHE", str(tmp_path / "cache"))
    saved = dict(native._STATUS)
    native.load.cache_clear()
    try:
        assert native.load() == "compiled module"
        assert calls == [(native.module_name(native.KERNELS["splat"]), str(tmp_path / "cache" / "torch_extensions"))]
        assert native._STATUS["splat"].startswith("compiled at first use")
    finally:
        native.load.cache_clear()
        native._STATUS.clear()
        native._STATUS.update(saved)


def test_setup_fails_loudly_when_torch_cannot_be_imported():
    """An isolated build (no torch in the build environment) stops with the way to install, not silently
    without kernels."""
    root = Path(native.__file__).resolve().parents[2]
    code = ("import sys, runpy; sys.modules['torch'] = None; sys.argv = ['setup.py', 'build_ext'];"
            f"runpy.run_path({str(root / 'setup.py')!r}, run_name='__main__')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root, timeout=120)
    assert r.returncode != 0
    assert "--no-build-isolation" in r.stderr and "BLURBENCH_BUILD_NATIVE=0" in r.stderr

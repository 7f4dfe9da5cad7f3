"""The native (C++) raster back-end against the float32 reference: forward values and every gradient.

Timing is not tested here (see ``blurbench.raster.bench.bench_raster``).
"""

from __future__ import annotations

import logging
import math

import pytest
import torch

from blurbench import native
from blurbench.raster import BACKENDS, capabilities, quat_to_rotmat_wxyz, rasterize, resolve_backend
from blurbench.raster.native import rasterize_native
from blurbench.raster.reference import rasterize_reference

pytestmark = pytest.mark.skipif(native.load_raster() is None, reason="native raster kernel not built (no compiler?)")

F32 = torch.float32
FWD_ATOL = 1e-5
GRAD_RTOL = 1e-4  # relative to the gradient's largest magnitude


def _K(fx, fy, cx, cy, dtype=F32):
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype)


def _pose(seed):
    g = torch.Generator().manual_seed(1000 + seed)
    T = torch.eye(4, dtype=F32)
    T[:3, :3] = quat_to_rotmat_wxyz(torch.tensor([1.0, 0.0, 0.0, 0.0]) + 0.08 * torch.randn(4, generator=g))
    T[:3, 3] = 0.1 * torch.randn(3, generator=g)
    return T


def _scene(n, seed, W, H, T_cw, K):
    """``n`` Gaussians given in the camera frame (then moved to the world): some behind the camera, some past
    the image border, scales from sub-pixel to huge, opacities from transparent to opaque; for n >= 10 a set of
    hand-placed edge cases too."""
    g = torch.Generator().manual_seed(seed)
    fx, fy, cx, cy = K[0, 0].item(), K[1, 1].item(), K[0, 2].item(), K[1, 2].item()
    z = torch.rand(n, generator=g) * 6.0 - 0.5  # about 8 % behind the camera or before the near plane
    u = torch.rand(n, generator=g) * (W * 1.4) - 0.2 * W  # some centres off screen
    v = torch.rand(n, generator=g) * (H * 1.4) - 0.2 * H
    zc = z.abs().clamp_min(0.05)
    p = torch.stack([(u - cx) * zc / fx, (v - cy) * zc / fy, z], 1)
    ls = torch.rand(n, 3, generator=g) * 4.5 - 5.5  # 4 mm .. 0.37 m
    op = torch.rand(n, generator=g) * 12.0 - 6.0
    if n >= 10:
        p[0] = torch.tensor([0.0, 0.0, -2.0])  # behind the camera
        p[1] = torch.tensor([((W - 1) - cx) * 2.0 / fx, ((H - 1) - cy) * 2.0 / fy, 2.0])  # on the corner pixel
        ls[2] = -12.0  # tiny: the dilation alone
        ls[3] = 1.0  # huge: covers the whole image
        op[3] = -3.0
        op[4] = 20.0  # opaque: α clamped to 0.99 near the centre
        op[5] = -20.0  # transparent: never reaches 1/255
        p[6] = torch.tensor([(-12.0 - cx) * 3.0 / fx, (H / 2 - cy) * 3.0 / fy, 3.0])  # off screen, tail inside
        ls[6] = math.log(0.12)
        op[6] = 3.0
        ls[7] = 30.0  # overflows float32: culled
        ls[8] = torch.tensor([-50.0, -50.0, -1.0])  # degenerate (a needle)
        p[9] = torch.tensor([0.0, 0.0, 0.005])  # before the near plane
    R, t = T_cw[:3, :3], T_cw[:3, 3]
    means = (p - t) @ R  # world = Rᵀ (p - t)
    quats = torch.randn(n, 4, generator=g)
    col = torch.rand(n, 3, generator=g)
    return means, quats, ls, op, col


def _loss_weights(shape, seed):
    g = torch.Generator().manual_seed(77 + seed)
    return (torch.rand(*shape, 3, generator=g), torch.rand(*shape, generator=g), torch.rand(*shape, generator=g))


def _run(fn, params, T_cw, K, W, H, pose_delta, bg, weights):
    leaves = [v.detach().clone().requires_grad_() for v in params]
    pd = pose_delta.detach().clone().requires_grad_()
    out = fn(*leaves, T_cw, K, W, H, background=bg, pose_delta=pd)
    wr, wd, wa = weights
    loss = (out.rgb * wr).sum() + (out.depth * wd).sum() + (out.alpha * wa).sum()
    if loss.requires_grad:
        loss.backward()
    grads = [v.grad for v in leaves] + [pd.grad, out.means2d.grad if out.means2d.requires_grad else None]
    return out, grads


GRAD_NAMES = ("means", "quats", "log_scales", "opacity_logits", "colors", "pose_delta", "means2d")


def _compare(ref, nat):
    (a, ga), (b, gb) = ref, nat
    for name in ("rgb", "depth", "alpha"):
        err = (getattr(a, name) - getattr(b, name)).abs().max().item() if getattr(a, name).numel() else 0.0
        assert err <= FWD_ATOL, (name, err)
    for name in ("radii", "visible", "depths", "means2d"):
        assert torch.equal(getattr(a, name).detach(), getattr(b, name).detach()), name
    for name, x, y in zip(GRAD_NAMES, ga, gb):
        if x is None:  # nothing visible: the reference's image does not depend on the inputs
            assert y is None or not bool(y.abs().gt(0).any()), name
            continue
        assert y is not None, name
        scale = x.abs().max().item()
        err = (x - y).abs().max().item()
        assert err <= GRAD_RTOL * scale + 1e-12, (name, err, scale)


@pytest.mark.parametrize("size", [(64, 48), (97, 61)])
@pytest.mark.parametrize("n", [0, 1, 50, 500])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_native_equals_reference_forward_and_gradients(size, n, seed):
    W, H = size
    K = _K(0.9 * W, 0.9 * W, (W - 1) / 2 + 0.3, (H - 1) / 2 - 0.2)
    T = _pose(seed)
    params = _scene(n, seed, W, H, T, K)
    pd = torch.tensor([0.01, -0.02, 0.015, 0.02, -0.01, 0.005]) * (seed % 2)
    bg = torch.tensor([0.2, 0.5, 0.8])
    w = _loss_weights((H, W), seed)
    ref = _run(rasterize_reference, params, T, K, W, H, pd, bg, w)
    nat = _run(rasterize_native, params, T, K, W, H, pd, bg, w)
    _compare(ref, nat)
    if n == 500:
        a = ref[0]
        assert a.visible.sum() > 300 and a.alpha.max() > 0.999


def test_termination_and_clamp_scene():
    """Stacks of nearly opaque Gaussians: T falls below 1e-4 (termination) and α hits the 0.99 clamp."""
    W, H = 40, 33
    K = _K(35.0, 35.0, 19.5, 16.0)
    T = torch.eye(4, dtype=F32)
    g = torch.Generator().manual_seed(5)
    n = 120
    z = torch.rand(n, generator=g) * 3 + 1.5
    means = torch.cat([(torch.rand(n, 2, generator=g) - 0.5) * z[:, None] * 0.8, z[:, None]], 1)
    params = (means, torch.randn(n, 4, generator=g), torch.log(torch.rand(n, 3, generator=g) * 0.3 + 0.1),
              torch.rand(n, generator=g) * 10 - 1, torch.rand(n, 3, generator=g))
    w = _loss_weights((H, W), 5)
    pd = torch.zeros(6)
    ref = _run(rasterize_reference, params, T, K, W, H, pd, None, w)
    nat = _run(rasterize_native, params, T, K, W, H, pd, None, w)
    assert ref[0].alpha.max() > 1 - 1e-4
    _compare(ref, nat)


def test_multi_view_batch():
    W, H = 50, 37
    n = 200
    T = torch.stack([_pose(k) for k in range(3)])
    K = torch.stack([_K(45.0, 45.0, 24.5, 18.0), _K(40.0, 42.0, 25.0, 17.0), _K(50.0, 50.0, 24.0, 18.5)])
    params = _scene(n, 9, W, H, T[0], K[0])
    pd = torch.tensor([[0.01, 0, 0, 0, 0.02, 0], [0, -0.02, 0.01, 0.01, 0, 0], [0.0] * 6])
    bg = torch.tensor([0.1, 0.2, 0.3])
    w = _loss_weights((3, H, W), 9)
    ref = _run(rasterize_reference, params, T, K, W, H, pd, bg, w)
    nat = _run(rasterize_native, params, T, K, W, H, pd, bg, w)
    assert nat[0].rgb.shape == (3, H, W, 3) and nat[0].means2d.shape == (3, n, 2) and nat[1][5].shape == (3, 6)
    _compare(ref, nat)


def test_dispatch_prefers_native_on_cpu_float32_and_reference_otherwise():
    ok, reason = capabilities()["native"]
    assert ok and reason and "native" in BACKENDS
    assert resolve_backend("auto", "cpu", F32) == "native"
    assert resolve_backend("auto", "cpu", torch.float64) == "reference"
    means, quats, ls, op, col = _scene(30, 3, 20, 16, torch.eye(4), _K(18.0, 18.0, 9.5, 7.5))
    args = (torch.eye(4), _K(18.0, 18.0, 9.5, 7.5), 20, 16)
    a = rasterize(means, quats, ls, op, col, *args)  # auto -> native
    b = rasterize(means, quats, ls, op, col, *args, backend="native")
    assert torch.equal(a.rgb, b.rgb)
    # float64 given to the native back-end is served by the reference, exactly
    d = [v.double() for v in (means, quats, ls, op, col)]
    c = rasterize(*d, *args, backend="native")
    r = rasterize_reference(*d, *args)
    assert c.rgb.dtype == torch.float64 and torch.equal(c.rgb, r.rgb) and torch.equal(c.depth, r.depth)


def test_kernel_rejects_non_contiguous_or_wrong_dtype():
    k = native.load_raster()
    n = 4
    z = torch.zeros(n)
    args = [torch.zeros(n, 2), torch.zeros(n, 3), z, torch.zeros(n, 3), z, torch.arange(n), z]
    k.raster_forward(*args, 8, 8)
    bad = list(args)
    bad[0] = torch.zeros(2, n).t()
    with pytest.raises(RuntimeError, match="contiguous"):
        k.raster_forward(*bad, 8, 8)
    bad = list(args)
    bad[2] = z.double()
    with pytest.raises(RuntimeError, match="float32"):
        k.raster_forward(*bad, 8, 8)


def test_unavailable_kernel_falls_back_to_reference(monkeypatch):
    monkeypatch.setattr(native, "load_raster", lambda: None)
    ok, reason = capabilities()["native"]
    assert not ok and "could not be built" in reason and "native" not in BACKENDS
    assert resolve_backend("auto", "cpu", F32) == "reference"
    with pytest.raises(RuntimeError, match="unavailable"):
        resolve_backend("native")
    monkeypatch.undo()
    assert capabilities()["native"][0] and "native" in BACKENDS


def test_failed_build_warns_and_env_disables(monkeypatch, caplog):
    import torch.utils.cpp_extension as ce

    def broken(*a, **k):
        raise RuntimeError("simulated compiler failure")

    native.load_raster.cache_clear()
    try:
        with monkeypatch.context() as m:
            m.setattr(ce, "load", broken)
            m.setenv("BLURBENCH_NATIVE", "jit")  # past the library built at install, to the compiler
            with caplog.at_level(logging.WARNING, logger="blurbench.native"):
                assert native.load_raster() is None
            assert "raster kernel could not be built" in caplog.text and "simulated compiler failure" in caplog.text
        native.load_raster.cache_clear()
        with monkeypatch.context() as m:
            m.setenv("BLURBENCH_NATIVE", "0")
            assert native.load_raster() is None
            assert capabilities()["native"] == (False, "native kernels disabled by BLURBENCH_NATIVE=0")
    finally:
        native.load_raster.cache_clear()
    assert native.load_raster() is not None and capabilities()["native"][0]


def test_native_matches_independent_brute_force_loop():
    """No tile culling at all (every pixel against every Gaussian, float64 numpy, from the model's statement):
    the native binning by the α = 1/255 reach drops no contribution."""
    import numpy as np
    from test_raster import _brute_force_numpy

    W, H = 37, 29
    K = _K(30.0, 30.0, 18.2, 13.7)
    T = _pose(4)
    means, quats, ls, op, col = _scene(70, 4, W, H, T, K)
    bg = [0.3, 0.6, 0.9]
    out = rasterize_native(means, quats, ls, op, col, T, K, W, H, background=torch.tensor(bg))
    rgb, dep, alp = _brute_force_numpy(means, quats, ls, op, col, T.double(), K.double(), W, H, 0.01, 100.0, bg)
    np.testing.assert_allclose(out.rgb.numpy(), rgb, rtol=0, atol=2e-5)
    np.testing.assert_allclose(out.depth.numpy(), dep, rtol=0, atol=1e-4)
    np.testing.assert_allclose(out.alpha.numpy(), alp, rtol=0, atol=2e-5)
    assert (alp > 0).mean() > 0.5


ISAS = tuple(native.load_raster().supported_tile_isas()) if native.load_raster() is not None else ()


@pytest.fixture
def tile_isa(request):
    """Runs a test with the compositing tile loops compiled for one instruction set, then restores auto."""
    k = native.load_raster()
    k.set_tile_isa(request.param)
    try:
        yield request.param
    finally:
        k.set_tile_isa("auto")


@pytest.mark.parametrize("tile_isa", ISAS, indirect=True)
@pytest.mark.parametrize("seed", [0, 1])
def test_every_tile_instruction_set_equals_reference(tile_isa, seed):
    """The tile loops exist three times (baseline, AVX2 + FMA, AVX-512 + FMA; raster_tiles.inc): each one this
    CPU runs matches the reference, forward and every gradient, on the edge-case scene and on a saturating one."""
    assert native.load_raster().tile_isa() == tile_isa
    W, H = 97, 61
    K = _K(0.9 * W, 0.9 * W, (W - 1) / 2 + 0.3, (H - 1) / 2 - 0.2)
    T = _pose(seed)
    params = _scene(500, seed, W, H, T, K)
    pd = torch.tensor([0.01, -0.02, 0.015, 0.02, -0.01, 0.005]) * seed
    w = _loss_weights((H, W), seed)
    bg = torch.tensor([0.2, 0.5, 0.8])
    ref = _run(rasterize_reference, params, T, K, W, H, pd, bg, w)
    _compare(ref, _run(rasterize_native, params, T, K, W, H, pd, bg, w))


def test_tile_instruction_sets_agree_to_the_last_bits():
    """FMA changes roundings only: the instruction sets agree with the baseline far inside the reference
    tolerances (images to 1e-6, gradients to 1e-5 of their scale), and the baseline is deterministic."""
    k = native.load_raster()
    W, H = 97, 61
    K = _K(0.9 * W, 0.9 * W, (W - 1) / 2, (H - 1) / 2)
    T = _pose(3)
    params = _scene(500, 3, W, H, T, K)
    w = _loss_weights((H, W), 3)
    pd = torch.zeros(6)
    runs = {}
    try:
        for isa in ISAS + ("baseline",):
            k.set_tile_isa(isa)
            runs.setdefault(isa, []).append(_run(rasterize_native, params, T, K, W, H, pd, None, w))
    finally:
        k.set_tile_isa("auto")
    (b0, gb0), (b1, gb1) = runs["baseline"]
    assert torch.equal(b0.rgb, b1.rgb) and all(torch.equal(x, y) for x, y in zip(gb0, gb1))
    for isa in ISAS:
        out, grads = runs[isa][0]
        assert (out.rgb - b0.rgb).abs().max().item() <= 1e-6, isa
        assert (out.depth - b0.depth).abs().max().item() <= 1e-5, isa
        for name, x, y in zip(GRAD_NAMES, grads, gb0):
            assert (x - y).abs().max().item() <= 1e-5 * y.abs().max().item() + 1e-12, (isa, name)


def test_tile_instruction_set_choice_and_errors(monkeypatch):
    k = native.load_raster()
    assert ISAS[0] == "baseline" and k.tile_isa() == ISAS[-1]  # auto: the best this CPU runs
    with pytest.raises(RuntimeError, match="unknown tile instruction set 'sse9'"):
        k.set_tile_isa("sse9")
    assert k.tile_isa() == ISAS[-1]  # a refused name changes nothing
    if "avx512" not in ISAS:
        with pytest.raises(RuntimeError, match="'avx512' is not available here"):
            k.set_tile_isa("avx512")
    native.load_raster.cache_clear()
    try:
        monkeypatch.setenv("BLURBENCH_RASTER_ISA", "baseline")
        assert native.load_raster().tile_isa() == "baseline"
        native.load_raster.cache_clear()
        monkeypatch.setenv("BLURBENCH_RASTER_ISA", "sse9")
        with pytest.raises(ValueError, match=r"BLURBENCH_RASTER_ISA='sse9'.*supported here: auto, baseline"):
            native.load_raster()
    finally:
        monkeypatch.delenv("BLURBENCH_RASTER_ISA")
        native.load_raster.cache_clear()
        native.load_raster().set_tile_isa("auto")
    assert native.load_raster().tile_isa() == ISAS[-1]


@pytest.mark.parametrize("n", [0, 1, 7, 5000])
def test_depth_order_radix_sort_equals_stable_sorts(n):
    """project_forward's radix sort of the visible depths against std::stable_sort and torch's stable argsort:
    ties (by index), negative depths, ±0 (equal, as in a float comparison) and infinities."""
    k = native.load_raster()
    g = torch.Generator().manual_seed(n)
    z = torch.randn(n, generator=g) * 3
    z[: n // 3] = torch.round(z[: n // 3] * 4) / 4  # many exact ties
    if n >= 7:
        z[:5] = torch.tensor([-0.0, 0.0, float("inf"), -float("inf"), -0.0])
    vis = torch.rand(n, generator=g) < 0.8
    got = k.depth_order(z, vis)
    assert torch.equal(got, k.sort_depth_order_reference(z, vis))
    assert torch.equal(got, torch.nonzero(vis).flatten()[torch.argsort(z[vis], stable=True)])


def test_bench_rows_name_backend_size_and_instruction_set():
    """The benchmark's row format (not its timings): one row per back-end x size x n, with the native rows'
    tile instruction set, and a mapping measurement whose loss goes down."""
    from blurbench.raster.bench import bench_mapping, bench_raster

    rows = bench_raster(sizes=((48, 32),), ns=(300,), backends=["native", "reference"], repeats=1, isolate=False)
    assert [(r["backend"], r["width"], r["height"], r["n"]) for r in rows] == [("native", 48, 32, 300),
                                                                               ("reference", 48, 32, 300)]
    assert all(r["fwd_bwd_ms"] > 0 and r["peak_rss_mb"] > 0 for r in rows)
    assert rows[0]["tile_isa"] == native.load_raster().tile_isa() and "tile_isa" not in rows[1]
    m = bench_mapping(width=48, height=32, n=300, iterations=5)
    assert m["backend"] == "native" and m["tile_isa"] == rows[0]["tile_isa"] and m["iterations_per_s"] > 0
    assert m["loss_last"] < m["loss_first"]


def test_the_kernels_release_the_gil_while_they_compute():
    """A Python thread keeps running while a native kernel computes (``--mode parallel`` relies on it). Measured:
    during one ~1 s projection + compositing call a counting thread got 4.8 % of its solo count with the GIL held
    (the kernels before the release), 100 % without it."""
    import threading
    import time

    mod = native.load_raster()
    W, H = 1280, 960
    K = _K(1040.0, 1040.0, 640.0, 480.0)
    T = _pose(0)
    means, quats, log_scales, logits, colors = _scene(100000, 3, W, H, T, K)
    quats = quats / quats.norm(dim=1, keepdim=True)
    opac = torch.sigmoid(logits).contiguous()
    args = (means.contiguous(), quats.contiguous(), log_scales.exp().contiguous(), opac, T.contiguous(), K, W, H,
            0.01, 1000.0, 0)

    def kernels():
        m2, z, conic, radii, visible, reach, order = mod.project_forward(*args)
        mod.raster_forward(m2, conic, opac, colors.contiguous(), z, order, reach, W, H, 0)

    kernels()  # warm-up
    ticks, stop = [0], threading.Event()

    def count():
        while not stop.is_set():
            ticks[0] += 1

    th = threading.Thread(target=count)
    th.start()
    time.sleep(0.01)
    before = ticks[0]
    t0 = time.perf_counter()
    kernels()
    busy = time.perf_counter() - t0
    during = ticks[0] - before
    stop.set()
    th.join()
    ticks[0], stop = 0, threading.Event()  # the counting thread alone, for as long
    th = threading.Thread(target=count)
    th.start()
    time.sleep(busy)
    stop.set()
    th.join()
    assert during > 0.3 * ticks[0], (during, ticks[0])

"""Rasteriser benchmark (not a test): forward + backward time per back-end, image size and Gaussian count.

:func:`bench_raster` runs every configuration in a fresh child process (``multiprocessing`` spawn), so each
row's ``peak_rss_mb`` is that configuration's own peak resident memory (including the interpreter and torch,
about 300-400 MB on its own), not the peak of everything measured before it.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import resource
import statistics
import time
from typing import Any

import torch


def bench_scene(n: int, width: int, height: int, seed: int = 0):
    """``n`` float32 Gaussians filling a pinhole camera's view (f = 0.9 W) at 1.5-6 m, footprints of a few
    pixels to tens of pixels, opacities σ(-2..4); returns ``(params, T_cw, K)``."""
    g = torch.Generator().manual_seed(seed)
    f = 0.9 * width
    K = torch.tensor([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    z = torch.rand(n, generator=g) * 4.5 + 1.5
    u = torch.rand(n, generator=g) * width
    v = torch.rand(n, generator=g) * height
    means = torch.stack([(u - K[0, 2]) * z / f, (v - K[1, 2]) * z / f, z], 1)
    quats = torch.randn(n, 4, generator=g)
    ls = torch.log(torch.rand(n, 3, generator=g) * 0.03 + 0.004) + math.log(320.0 / width)
    op = torch.rand(n, generator=g) * 6.0 - 2.0
    col = torch.rand(n, 3, generator=g)
    return (means, quats, ls, op, col), torch.eye(4), K


def _device_of(backend: str) -> torch.device:
    """Where a benchmark row runs: CUDA for ``gsplat`` and ``reference:cuda``, else the CPU."""
    return torch.device("cuda") if backend in ("gsplat", "reference:cuda") else torch.device("cpu")


def _backend_fn(backend: str):
    """The render function for a back-end name; ``"native:torch"`` is the native back-end with the older
    PyTorch per-Gaussian stage (``rasterize_native(..., projection="torch")``), for comparison;
    ``"reference:cuda"`` is the reference on the GPU."""
    import functools

    from .dispatch import BACKENDS, capabilities

    capabilities()  # registers "native" when it builds
    if backend == "native:torch":
        from .native import rasterize_native

        return functools.partial(rasterize_native, projection="torch")
    if backend == "reference:cuda":
        backend = "reference"
    if backend not in BACKENDS:
        raise ValueError(f"unknown or unavailable back-end {backend!r}; available: "
                         f"{', '.join(sorted(BACKENDS) + ['native:torch', 'reference:cuda'])}")
    return BACKENDS[backend]


def _time_config(backend: str, width: int, height: int, n: int, repeats: int) -> dict[str, Any]:
    fn = _backend_fn(backend)
    dev = _device_of(backend)
    params, T, K = bench_scene(n, width, height)
    T, K = T.to(dev), K.to(dev)
    leaves = [p.to(dev).requires_grad_() for p in params]
    pd = torch.zeros(6, device=dev, requires_grad=True)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)

    def step():
        for v in leaves + [pd]:
            v.grad = None
        out = fn(*leaves, T, K, width, height, pose_delta=pd)
        loss = (out.rgb ** 2).mean() + 0.1 * out.depth.mean() + out.alpha.mean()
        loss.backward()
        sync()

    step()  # warm-up (allocator, first build/import)
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        step()
        times.append((time.perf_counter() - t0) * 1e3)
    row = dict(backend=backend, device=str(dev), width=width, height=height, n=n, fwd_bwd_ms=min(times),
               fwd_bwd_ms_median=statistics.median(times), repeats=len(times), threads=torch.get_num_threads(),
               peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
    if dev.type == "cuda":
        row["peak_gpu_mb"] = torch.cuda.max_memory_allocated(dev) / 2 ** 20
    if backend.startswith("native"):
        row["tile_isa"] = _native_isa()  # baseline / avx2 / avx512 (BLURBENCH_RASTER_ISA overrides)
    return row


def _native_isa() -> str:
    from ..native import load_raster

    return load_raster().tile_isa()


def _child(args, q):
    try:
        q.put(("ok", _time_config(*args)))
    except BaseException as e:  # report, never hang the parent
        q.put(("error", f"{type(e).__name__}: {e}"))


def bench_raster(sizes=((160, 120), (320, 240)), ns=(5000, 20000, 50000), backends=None, repeats: int = 3,
                 isolate: bool = True) -> list[dict[str, Any]]:
    """Rows ``{backend, width, height, n, fwd_bwd_ms (best of repeats), fwd_bwd_ms_median, repeats, threads,
    peak_rss_mb}`` for every back-end × size × ``n`` (float32, CPU, one camera, with a pose gradient).

    ``backends`` defaults to every available one: ``native`` (when it builds) and ``reference`` on the CPU and,
    with CUDA, ``gsplat`` (when installed) and ``reference:cuda`` (the reference on the GPU; rows on CUDA add
    ``peak_gpu_mb``); ``"native:torch"`` times the native back-end with the older PyTorch per-Gaussian stage.
    ``isolate=False`` runs in this process (then ``peak_rss_mb`` is the process's running peak).
    """
    from .dispatch import capabilities

    if backends is None:
        caps = capabilities()
        backends = [b for b in ("native", "reference") if caps[b][0]]
        if torch.cuda.is_available():
            backends += (["gsplat"] if caps["gsplat"][0] else []) + ["reference:cuda"]
    rows = []
    ctx = mp.get_context("spawn")
    for width, height in sizes:
        for n in ns:
            for b in backends:
                args = (b, int(width), int(height), int(n), int(repeats))
                if not isolate:
                    rows.append(_time_config(*args))
                    continue
                q = ctx.Queue()
                p = ctx.Process(target=_child, args=(args, q))
                p.start()
                status, res = q.get()
                p.join()
                if status != "ok":
                    raise RuntimeError(f"bench_raster {args}: {res}")
                rows.append(res)
    return rows


def bench_mapping(width: int = 320, height: int = 240, n: int = 20000, iterations: int = 20,
                  backend: str = "auto") -> dict[str, Any]:
    """Mapping iterations per second: render, colour loss 0.8·L1 + 0.2·(1 − SSIM), L1 depth loss, backward,
    one Adam step (``fused=True``) over every Gaussian parameter — against a fixed target rendered from a
    perturbed copy of the scene. Target on the 2-core reference machine: ≥ 15 iterations/s at 320x240 with
    N = 20k. ``backend``: a name for :func:`~blurbench.raster.rasterize` or ``"native:torch"``.

    Besides ``iterations_per_s`` the result holds ``tile_isa`` (for the native back-end) and ``phase_ms``: the
    median wall time per iteration of each phase (``render`` forward, ``loss`` forward incl. SSIM, ``backward``,
    ``adam``), measured in the same run.
    """
    from ..ssim import ssim_torch
    from .dispatch import resolve_backend

    name = backend if backend == "native:torch" else resolve_backend(backend, torch.device("cpu"), torch.float32)
    fn = _backend_fn(name)
    params, T, K = bench_scene(n, width, height)
    with torch.no_grad():
        target_params = [p + 0.01 * torch.randn_like(p) for p in params]
        tgt = fn(*target_params, T, K, width, height)
        tgt_rgb, tgt_depth = tgt.rgb.detach(), tgt.depth.detach()
    leaves = [p.clone().requires_grad_() for p in params]
    try:
        opt = torch.optim.Adam(leaves, lr=1e-3, fused=True)
    except (RuntimeError, TypeError):  # a torch without the fused CPU Adam
        opt = torch.optim.Adam(leaves, lr=1e-3)
    phases: dict[str, list[float]] = {"render": [], "loss": [], "backward": [], "adam": []}

    def iteration():
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        out = fn(*leaves, T, K, width, height)
        t1 = time.perf_counter()
        colour = 0.8 * (out.rgb - tgt_rgb).abs().mean() + 0.2 * (1.0 - ssim_torch(out.rgb, tgt_rgb))
        loss = colour + (out.depth - tgt_depth).abs().mean()
        t2 = time.perf_counter()
        loss.backward()
        t3 = time.perf_counter()
        opt.step()
        t4 = time.perf_counter()
        for key, dt in zip(phases, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
            phases[key].append(dt * 1e3)
        return float(loss.detach())

    first = iteration()  # warm-up
    for v in phases.values():
        v.clear()
    t0 = time.perf_counter()
    last = first
    for _ in range(iterations):
        last = iteration()
    dt = time.perf_counter() - t0
    return {"bench": "mapping", "backend": name, "width": width, "height": height, "n": n,
            "iterations": iterations, "iterations_per_s": round(iterations / dt, 2), "loss_first": round(first, 5),
            "loss_last": round(last, 5), "target_iterations_per_s": 15.0, "threads": torch.get_num_threads(),
            "phase_ms": {k: round(statistics.median(v), 2) for k, v in phases.items()},
            **({"tile_isa": _native_isa()} if name.startswith("native") else {})}

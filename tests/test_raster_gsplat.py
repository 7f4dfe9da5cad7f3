"""The gsplat back-end (blurbench.raster.gsplat_backend).

Without a GPU the adapter is tested against a stand-in for ``gsplat.rasterization`` that follows gsplat's
documented conventions (pixel centres at +0.5, scales and opacities activated, colour channels then the
accumulated depth, per-axis radii, means2d the tensor the image is rasterised from) and is built from the
reference's own stages: every conversion the adapter makes (principal point, activations, pose perturbation,
background, means2d values and gradient, batches) must then give back the reference exactly. On a machine with
CUDA and gsplat the real library is compared with the reference (skipped elsewhere).
"""

from __future__ import annotations

import importlib
import sys
import types

import pytest
import torch

from blurbench.raster import capabilities, rasterize, resolve_backend
from blurbench.raster import reference as ref
from blurbench.raster.gsplat_backend import rasterize_gsplat, rasterize_with

F64 = torch.float64


def _fake_rasterization(means, quats, scales, opacities, colors, viewmats, Ks, width, height, near_plane=0.01,
                        far_plane=1e10, eps2d=0.3, packed=True, render_mode="RGB", rasterize_mode="classic",
                        **unused):
    assert eps2d == 0.3 and packed is False and render_mode == "RGB+D" and rasterize_mode == "classic"
    preps = [ref._prepare(means, quats, torch.log(scales), torch.logit(opacities), viewmats[k], Ks[k], width, height,
                          near_plane, far_plane, None) for k in range(viewmats.shape[0])]
    m_gs = torch.stack([p["means2d"] for p in preps])  # gsplat's convention: its principal point has the +0.5
    renders, alphas = [], []
    for k, prep in enumerate(preps):
        # rasterised from m_gs itself, as gsplat does; pixel centre (j + 0.5, i + 0.5) = ours at (j, i)
        out = ref._render_one(prep, m_gs[k] - 0.5, colors, width, height, torch.zeros(3, dtype=means.dtype),
                              2 ** 22, False)
        renders.append(torch.cat([out.rgb, out.depth[..., None]], -1))
        alphas.append(out.alpha[..., None])
    radii = torch.stack([torch.stack([p["radii"], p["radii"]], -1) for p in preps])  # gsplat >= 1.5: per axis
    return (torch.stack(renders), torch.stack(alphas),
            {"means2d": m_gs, "radii": radii, "depths": torch.stack([p["depths"] for p in preps])})


FAKE = types.SimpleNamespace(rasterization=_fake_rasterization)


def _scene(n=25, seed=3):
    g = torch.Generator().manual_seed(seed)
    z = torch.rand(n, generator=g, dtype=F64) * 2 + 2
    xy = (torch.rand(n, 2, generator=g, dtype=F64) * 2 - 1) * 0.4 * z[:, None]
    means = torch.cat([xy, z[:, None]], 1)
    quats = torch.randn(n, 4, generator=g, dtype=F64)
    ls = torch.log(torch.rand(n, 3, generator=g, dtype=F64) * 0.2 + 0.03)
    op = torch.rand(n, generator=g, dtype=F64) * 4 - 2
    col = torch.rand(n, 3, generator=g, dtype=F64)
    K = torch.tensor([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]], dtype=F64)
    return means, quats, ls, op, col, K


def _leaves(*ts):
    return [t.detach().clone().requires_grad_() for t in ts]


def test_adapter_reproduces_the_reference_values_and_gradients():
    means, quats, ls, op, col, K = _scene()
    T = torch.eye(4, dtype=F64)
    T[:3, 3] = torch.tensor([0.05, -0.02, 0.1], dtype=F64)
    bg = torch.tensor([0.2, 0.1, 0.4], dtype=F64)
    outs, grads = [], []
    for fn in (lambda *a, **k: rasterize_with(FAKE, *a, **k), ref.rasterize_reference):
        m, q, s, o, c = _leaves(means, quats, ls, op, col)
        pd = torch.tensor([0.01, -0.02, 0.005, 0.02, -0.01, 0.03], dtype=F64, requires_grad=True)
        out = fn(m, q, s, o, c, T, K, 32, 24, near=0.1, far=50.0, background=bg, pose_delta=pd)
        (out.rgb.square().sum() + 0.3 * out.depth.sum() + out.alpha.sum()).backward()
        outs.append(out)
        grads.append([m.grad, q.grad, s.grad, o.grad, c.grad, pd.grad, out.means2d.grad])
    a, b = outs
    for name in ("rgb", "depth", "depth_normalised", "alpha", "depths", "means2d"):
        torch.testing.assert_close(getattr(a, name).detach(), getattr(b, name).detach(), rtol=1e-9, atol=1e-9,
                                   msg=name)
    assert torch.equal(a.radii, b.radii) and torch.equal(a.visible, b.visible)
    assert a.radii.dtype == torch.int32 and int(a.visible.sum()) > 10
    for ga, gb, name in zip(*grads, ("means", "quats", "log_scales", "opacity", "colors", "pose", "means2d")):
        assert ga is not None, name
        torch.testing.assert_close(ga, gb, rtol=1e-7, atol=1e-9, msg=name)


def test_adapter_batches_cameras():
    means, quats, ls, op, col, K = _scene(15, 4)
    T = torch.eye(4, dtype=F64).repeat(2, 1, 1)
    T[1, :3, 3] = torch.tensor([0.1, 0.0, -0.2], dtype=F64)
    m = means.clone().requires_grad_()
    out = rasterize_with(FAKE, m, quats, ls, op, col, T, K, 32, 24)
    assert out.rgb.shape == (2, 24, 32, 3) and out.radii.shape == (2, 15) and out.means2d.shape == (2, 15, 2)
    out.rgb.sum().backward()
    for k in range(2):
        mk = means.clone().requires_grad_()
        one = ref.rasterize_reference(mk, quats, ls, op, col, T[k], K, 32, 24)
        torch.testing.assert_close(out.rgb[k].detach(), one.rgb.detach(), rtol=1e-9, atol=1e-9)
        one.rgb.sum().backward()
        torch.testing.assert_close(out.means2d.grad[k], one.means2d.grad, rtol=1e-7, atol=1e-9)


def test_unsupported_gsplat_output_is_a_clear_error():
    means, quats, ls, op, col, K = _scene(5, 5)

    def wrong(*a, **k):
        r, al, meta = _fake_rasterization(*a, **k)
        return r[..., :3], al, meta  # as if the depth channel were missing

    with pytest.raises(RuntimeError, match="unsupported gsplat version"):
        rasterize_with(types.SimpleNamespace(rasterization=wrong), means, quats, ls, op, col, torch.eye(4, dtype=F64),
                       K, 32, 24)


def test_gsplat_needs_cuda_and_cpu_inputs_use_the_reference(monkeypatch):
    means, quats, ls, op, col, K = _scene(10, 6)
    a = rasterize_gsplat(means, quats, ls, op, col, torch.eye(4, dtype=F64), K, 32, 24)
    b = ref.rasterize_reference(means, quats, ls, op, col, torch.eye(4, dtype=F64), K, 32, 24)
    assert torch.equal(a.rgb, b.rgb)
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: the capability report differs")
    monkeypatch.setitem(sys.modules, "gsplat", types.ModuleType("gsplat"))
    ok, reason = capabilities()["gsplat"]
    assert not ok and "CUDA" in reason
    with pytest.raises(RuntimeError, match="unavailable.*CUDA"):
        resolve_backend("gsplat")
    assert resolve_backend("auto", "cuda") == "reference"


def _gsplat_on_cuda() -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        importlib.import_module("gsplat")
    except Exception:
        return False
    return True


@pytest.mark.skipif(not _gsplat_on_cuda(), reason="needs CUDA and gsplat")
def test_real_gsplat_against_the_reference_on_cuda():
    means, quats, ls, op, col, K = _scene(200, 7)
    dev = torch.device("cuda")
    args32 = [t.to(dev, torch.float32) for t in (means, quats, ls, op, col)]
    T = torch.eye(4, device=dev)
    leaves = _leaves(*args32)
    out = rasterize(*leaves, T, K.to(dev, torch.float32), 64, 48, backend="gsplat")
    out.rgb.sum().backward()
    ref_leaves = _leaves(*args32)
    r = ref.rasterize_reference(*ref_leaves, T, K.to(dev, torch.float32), 64, 48)
    r.rgb.sum().backward()
    # gsplat truncates footprints at 3σ and rounds differently: image to 1e-2, gradients loosely
    assert float((out.rgb - r.rgb).abs().max()) < 1e-2
    assert float((out.alpha - r.alpha).abs().max()) < 1e-2
    for ga, gb in zip([t.grad for t in leaves], [t.grad for t in ref_leaves]):
        rel = float((ga - gb).norm() / gb.norm().clamp_min(1e-12))
        assert rel < 0.05, rel

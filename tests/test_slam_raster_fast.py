"""The fast native rasteriser (issue 5): the C++ per-Gaussian stage and its analytic backward, the span-limited
SIMD compositing, the source-digest rebuild rule, and the banded-matrix form of the differentiable SSIM.

Ground truths: the PyTorch reference (its float32 autograd for tight comparisons, float64 for the model), the
reference's plain all-pairs compositing (no tiles, no spans) and the convolution form of the SSIM.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from blurbench import native
from blurbench.raster import reference as ref
from blurbench.raster.native import _Project, rasterize_native

pytestmark = pytest.mark.skipif(native.load_raster() is None, reason="native raster kernel not built (no compiler?)")

F32 = torch.float32


def _K(fx, fy, cx, cy, dtype=F32):
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype)


def _pose(seed, dtype=F32):
    g = torch.Generator().manual_seed(500 + seed)
    T = torch.eye(4, dtype=dtype)
    T[:3, :3] = ref.quat_to_rotmat_wxyz((torch.tensor([1.0, 0.0, 0.0, 0.0]) + 0.1 * torch.randn(4, generator=g))
                                        .to(dtype))
    T[:3, 3] = (0.2 * torch.randn(3, generator=g)).to(dtype)
    return T


def _scene(n, seed, W, H, T, K):
    """Gaussians in front of the camera (plus a few behind / before near), world frame."""
    g = torch.Generator().manual_seed(seed)
    fx, fy, cx, cy = (K[0, 0].item(), K[1, 1].item(), K[0, 2].item(), K[1, 2].item())
    z = torch.rand(n, generator=g) * 5.0 + 0.3
    z[: max(1, n // 12)] *= -1.0  # behind the camera
    u = torch.rand(n, generator=g) * W * 1.3 - 0.15 * W
    v = torch.rand(n, generator=g) * H * 1.3 - 0.15 * H
    p = torch.stack([(u - cx) * z.abs() / fx, (v - cy) * z.abs() / fy, z], 1)
    R, t = T[:3, :3], T[:3, 3]
    means = (p - t) @ R
    quats = torch.randn(n, 4, generator=g) * (torch.rand(n, 1, generator=g) * 3 + 0.2)  # unnormalised
    ls = torch.rand(n, 3, generator=g) * 4.0 - 5.5
    ls[: n // 5, 0] -= 4.0  # needles
    op = torch.rand(n, generator=g) * 10.0 - 5.0
    col = torch.rand(n, 3, generator=g)
    return means, quats, ls, op, col


# ------------------------------------------------------------------------------------------------------------
# projection
# ------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_projection_forward_matches_the_reference_bit_for_bit_where_defined(seed):
    W, H = 71, 53
    K = _K(60.0, 62.0, 35.2, 26.1)
    T = _pose(seed)
    means, quats, ls, op, col = _scene(400, seed, W, H, T, K)
    opac = torch.sigmoid(op)
    m2, z, conic, radii, vis, reach, order = native.load_raster().project_forward(
        means, quats, torch.exp(ls), opac, T, K, W, H, 0.01, 100.0)
    prep = ref._prepare(means, quats, ls, op, T, K, W, H, 0.01, 100.0, None)
    assert torch.equal(m2, prep["means2d"]) and torch.equal(z, prep["depths"])
    assert torch.equal(vis, prep["visible"]) and torch.equal(radii, prep["radii"])
    assert 0 < int(vis.sum()) < 400
    # torch's float32 sqrt (|q|) is not always correctly rounded (1 ulp off now and then), std::sqrt is
    # (b, the off-diagonal, can cancel: compare against the conic's own scale)
    scale = conic[vis][:, [0, 2]].abs().amax(1, keepdim=True)
    assert bool(((conic[vis] - prep["conic"][vis]).abs() <= 1e-5 * scale).all())
    assert torch.equal(order, ref.depth_order(prep["depths"], prep["visible"]))
    r_ref = ref.alpha_reach(opac[order], prep["lam"][order])
    np.testing.assert_allclose(reach[order].numpy(), r_ref.numpy(), rtol=1e-6)
    assert bool((reach[~vis] == -1).all())


def _project_grads(fn_kind, params, T, K, W, H, pd, w):
    """Gradients of a weighted sum of (means2d, depths, conic) w.r.t. means, quats, log_scales, pose_delta."""
    means, quats, ls = (v.detach().clone().requires_grad_() for v in params)
    pd = pd.detach().clone().requires_grad_()
    if fn_kind == "native":
        Tp = ref.se3_exp_torch(pd) @ T
        m2, z, conic, *_ , vis, _reach, _order = _Project.apply(
            means, quats, torch.exp(ls), Tp, K, torch.full((means.shape[0],), 0.5, dtype=means.dtype), W, H, 0.01,
            100.0)
    else:
        prep = ref._prepare(means, quats, ls, torch.zeros(means.shape[0], dtype=means.dtype), T, K, W, H, 0.01,
                            100.0, pd)
        m2, z, conic, vis = prep["means2d"], prep["depths"], prep["conic"], prep["visible"]
    wm, wz, wc = (x.to(means.dtype) for x in w)
    visf = vis.to(means.dtype)
    loss = (m2 * wm * visf[:, None]).sum() + (z * wz * visf).sum() + (conic * wc * visf[:, None]).sum()
    loss.backward()
    return [means.grad, quats.grad, ls.grad, pd.grad], vis


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_projection_backward_equals_reference_autograd_pose_included(seed):
    W, H = 64, 48
    K = _K(55.0, 57.0, 31.5, 23.7)
    T = _pose(seed)
    params = _scene(300, 10 + seed, W, H, T, K)[:3]
    g = torch.Generator().manual_seed(seed)
    n = params[0].shape[0]
    w = (torch.randn(n, 2, generator=g), torch.randn(n, generator=g), torch.randn(n, 3, generator=g))
    pd = torch.tensor([0.02, -0.01, 0.015, -0.02, 0.01, 0.03]) * (seed % 2)  # 0 and non-0 perturbations
    gn, vis = _project_grads("native", params, T, K, W, H, pd, w)
    gr, vis_r = _project_grads("reference", params, T, K, W, H, pd, w)
    assert torch.equal(vis, vis_r) and int(vis.sum()) > 100
    for name, a, b in zip(("means", "quats", "log_scales", "pose_delta"), gr, gn):
        scale = a.abs().max().item()
        assert scale > 0, name
        assert (a - b).abs().max().item() <= 2e-4 * scale, name
    # and against the float64 reference (the model, not its float32 rounding)
    p64 = [v.double() for v in params]
    g64, _ = _project_grads("reference", p64, T.double(), K.double(), W, H, pd.double(), w)
    for name, a, b in zip(("means", "quats", "log_scales", "pose_delta"), g64, gn):
        assert (a - b.double()).abs().max().item() <= 2e-3 * a.abs().max().item(), name


def test_pose_gradient_is_the_left_perturbation_one_by_finite_differences():
    """At pose_delta = 0 the native pose gradient equals central differences of the float64 reference image
    under T_cw' = exp(δ^) T_cw."""
    W, H = 40, 30
    K = _K(36.0, 36.0, 19.5, 14.5)
    T = _pose(7)
    g = torch.Generator().manual_seed(7)
    n = 60
    z = torch.rand(n, generator=g) * 2 + 2
    p = torch.stack([(torch.rand(n, generator=g) - 0.5) * z * 0.9, (torch.rand(n, generator=g) - 0.5) * z * 0.7,
                     z], 1)
    means = (p - T[:3, 3]) @ T[:3, :3]
    params = (means, torch.randn(n, 4, generator=g), torch.log(torch.rand(n, 3, generator=g) * 0.2 + 0.1),
              torch.rand(n, generator=g) * 3 - 1, torch.rand(n, 3, generator=g))
    wr = torch.rand(H, W, 3, generator=g)
    pd = torch.zeros(6, requires_grad=True)
    out = rasterize_native(*params, T, K, W, H, pose_delta=pd)
    (out.rgb * wr).sum().backward()
    p64 = [v.double() for v in params]
    # tiny steps: the image is only piecewise smooth (α snaps to 0 below 1/255, T below 1e-4), and a larger
    # step straddles such a jump somewhere in the image (at 1e-6 rad one does here); float64 keeps 1e-7 exact
    eps = 1e-7
    fd = []
    for k in range(6):
        e = torch.zeros(6, dtype=torch.float64)
        e[k] = eps
        lp = (ref.rasterize_reference(*p64, T.double(), K.double(), W, H, pose_delta=e).rgb * wr.double()).sum()
        lm = (ref.rasterize_reference(*p64, T.double(), K.double(), W, H, pose_delta=-e).rgb * wr.double()).sum()
        fd.append(((lp - lm) / (2 * eps)).item())
    fd = torch.tensor(fd)
    assert (pd.grad.double() - fd).abs().max().item() <= 2e-3 * fd.abs().max().item()


def test_projection_torch_and_native_paths_agree():
    W, H = 50, 40
    K = _K(45.0, 45.0, 24.5, 19.5)
    T = _pose(3)
    params = _scene(250, 3, W, H, T, K)
    outs = []
    for proj in ("native", "torch"):
        leaves = [v.clone().requires_grad_() for v in params]
        pd = torch.zeros(6, requires_grad=True)
        o = rasterize_native(*leaves, T, K, W, H, pose_delta=pd, projection=proj)
        (o.rgb.sum() + o.depth.sum()).backward()
        outs.append((o, [v.grad for v in leaves] + [pd.grad, o.means2d.grad]))
    (a, ga), (b, gb) = outs
    assert torch.equal(a.means2d, b.means2d) and torch.equal(a.radii, b.radii) and torch.equal(a.depths, b.depths)
    assert (a.rgb - b.rgb).abs().max().item() < 1e-5  # conics differ by ulps (torch's sqrt)
    for x, y in zip(ga, gb):
        assert (x - y).abs().max().item() <= 1e-4 * x.abs().max().item() + 1e-12
    with pytest.raises(ValueError, match="projection"):
        rasterize_native(*params, T, K, W, H, projection="cuda")


# ------------------------------------------------------------------------------------------------------------
# compositing: the spans never drop a contribution
# ------------------------------------------------------------------------------------------------------------

def _random_conics(n, seed, W, H):
    """Screen-space Gaussians straight from random 2D covariances (round ones, needles with anisotropy up to
    1e4, sub-pixel ones), centres partly off screen, opacities up to 1."""
    g = torch.Generator().manual_seed(seed)
    uv = torch.stack([torch.rand(n, generator=g) * (W + 20) - 10, torch.rand(n, generator=g) * (H + 20) - 10], 1)
    th = torch.rand(n, generator=g) * math.pi
    s1 = torch.exp(torch.rand(n, generator=g) * 4 - 1.5)
    s2 = s1 * torch.exp(-torch.rand(n, generator=g) * 4.6)  # ratio up to 100 in σ, 1e4 in variance
    c, s = th.cos(), th.sin()
    a = c * c * s1 ** 2 + s * s * s2 ** 2 + 0.3
    b = c * s * (s1 ** 2 - s2 ** 2)
    cc = s * s * s1 ** 2 + c * c * s2 ** 2 + 0.3
    det = a * cc - b * b
    conic = torch.stack([cc / det, -b / det, a / det], 1)
    opac = torch.sigmoid(torch.rand(n, generator=g) * 12 - 4)
    col = torch.rand(n, 3, generator=g)
    z = torch.rand(n, generator=g) * 4 + 1
    return uv.contiguous(), conic.contiguous(), opac, col, z


@pytest.mark.parametrize("seed", [0, 1])
def test_composite_spans_equal_all_pairs_compositing(seed):
    W, H = 45, 38
    uv, conic, opac, col, z = _random_conics(150, seed, W, H)
    order = torch.argsort(z, stable=True)
    reach = torch.full_like(opac, 1e6)  # no reach culling: the spans alone decide what is evaluated
    k = native.load_raster()
    rgb, depth, tfin, ncon, offsets, ids, thr, span, full, rows = k.raster_forward(uv, conic, opac, col, z, order,
                                                                                   reach, W, H)
    ys, xs = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    pix = torch.stack([xs.flatten(), ys.flatten()], -1).to(F32)
    leaves = [v.clone().requires_grad_() for v in (uv, conic, opac, col, z)]
    r_rgb, r_depth, r_t = ref._composite(pix, *(v[order] for v in leaves))
    assert (rgb - r_rgb).abs().max().item() < 1e-5
    assert (depth - r_depth).abs().max().item() < 5e-5
    assert (tfin - r_t).abs().max().item() < 1e-5
    assert float(full.sum()) == 0 and (r_t < 0.5).float().mean() > 0.3
    g = torch.Generator().manual_seed(seed)
    wr, wd, wt = torch.rand(H * W, 3, generator=g), torch.rand(H * W, generator=g), torch.rand(H * W, generator=g)
    ((r_rgb * wr).sum() + (r_depth * wd).sum() + (r_t * wt).sum()).backward()
    grads = k.raster_backward(uv, conic, opac, col, z, offsets, ids, tfin, ncon, thr, span, full, rows, wr, wd, wt,
                              W, H)
    for name, a, b in zip(("means2d", "conic", "opac", "colors", "depths"), [v.grad for v in leaves], grads):
        assert (a - b).abs().max().item() <= 1e-4 * a.abs().max().item(), name


def test_composite_is_the_same_on_one_and_two_threads():
    W, H = 64, 40
    uv, conic, opac, col, z = _random_conics(300, 5, W, H)
    order = torch.argsort(z, stable=True)
    reach = torch.full_like(opac, 1e6)
    k = native.load_raster()
    a = k.raster_forward(uv, conic, opac, col, z, order, reach, W, H, nthreads=1)
    b = k.raster_forward(uv, conic, opac, col, z, order, reach, W, H, nthreads=2)
    for x, y in zip(a[:6], b[:6]):  # images, counts, and the tile lists (binned in parallel, in depth order)
        assert torch.equal(x, y)
    g = [torch.ones(H * W, 3), torch.ones(H * W), torch.ones(H * W)]
    ga = k.raster_backward(uv, conic, opac, col, z, *a[4:6], a[2], a[3], *a[6:10], *g, W, H, nthreads=1)
    gb = k.raster_backward(uv, conic, opac, col, z, *a[4:6], a[2], a[3], *a[6:10], *g, W, H, nthreads=2)
    for x, y in zip(ga, gb):
        assert (x - y).abs().max().item() <= 1e-6 * x.abs().max().item()


def test_composite_rejects_opacities_above_one():
    uv, conic, opac, col, z = _random_conics(10, 1, 20, 20)
    opac = opac.clone()
    opac[3] = 1.5
    with pytest.raises(RuntimeError, match=r"opacities"):
        native.load_raster().raster_forward(uv, conic, opac, col, z, torch.arange(10), torch.ones(10), 20, 20)


# ------------------------------------------------------------------------------------------------------------
# build cache and SSIM
# ------------------------------------------------------------------------------------------------------------

def test_extension_name_carries_the_source_digest():
    k = native.KERNELS["raster"]
    d = native.source_digest(k.digest_sources, k.cflags)
    assert len(d) == 12 and d in native.module_name(k)
    assert native.source_digest(k.digest_sources, ("-O2",)) != d
    assert native.source_digest(("splat.cpp",), k.cflags) != d
    # an edited #included file changes the name too (it is part of the digest, not only the compiled .cpp)
    assert native.source_digest(("raster.cpp",), k.cflags) != d
    assert d in str(native.load_raster().__file__)


@pytest.mark.parametrize("path", ["native", "banded"])
@pytest.mark.parametrize("shape", [(37, 52, 3), (64, 48, 1), (11, 11, 3), (97, 130, 3), (240, 320, 1)])
def test_ssim_torch_fast_forms_equal_the_convolution_form_and_its_gradient(shape, path):
    """Both fast forms of ``ssim_torch`` — the native kernel (CPU, a target without gradient) and the banded
    matrices (every other case) — against the separable convolutions: several blocks of the band (and a last,
    shorter one) on either axis in the larger shapes."""
    from blurbench.evaluation.images import _ssim_chw, ssim_map, ssim_torch

    if path == "native" and native.load_ssim() is None:
        pytest.skip(f"native SSIM kernel unavailable: {native.kernel_status().get('ssim')}")
    impl = "auto" if path == "native" else "torch"

    g = torch.Generator().manual_seed(sum(shape))
    a = torch.rand(*shape, generator=g, dtype=torch.float64)
    b = (a + 0.1 * torch.randn(*shape, generator=g, dtype=torch.float64)).clamp(0, 1)
    x1 = a.clone().requires_grad_()
    v1 = ssim_torch(x1, b, implementation=impl)
    v1.backward()
    x2 = a.clone().requires_grad_()
    v2 = _ssim_chw(x2.permute(2, 0, 1).unsqueeze(1), b.permute(2, 0, 1).unsqueeze(1), 1.0).mean()
    v2.backward()
    assert abs(v1.item() - v2.item()) < 1e-13
    assert abs(v1.item() - ssim_map(a.numpy(), b.numpy()).mean()) < 1e-12
    # the evaluation map (banded too, without autograd) pixel by pixel against the convolutions
    ref_map = _ssim_chw(a.permute(2, 0, 1).unsqueeze(1), b.permute(2, 0, 1).unsqueeze(1), 1.0)[:, 0].permute(1, 2, 0)
    assert np.abs(ssim_map(a.numpy(), b.numpy()) - ref_map.detach().numpy()).max() < 1e-13
    assert (x1.grad - x2.grad).abs().max().item() < 1e-12
    # a target that requires grad too gets its gradient (the banded form: the kernel differentiates pred only)
    y = b.clone().requires_grad_()
    ssim_torch(a, y, implementation=impl).backward()
    y2 = b.clone().requires_grad_()
    _ssim_chw(a.permute(2, 0, 1).unsqueeze(1), y2.permute(2, 0, 1).unsqueeze(1), 1.0).mean().backward()
    assert (y.grad - y2.grad).abs().max().item() < 1e-12
    with pytest.raises(ValueError, match="implementation"):
        ssim_torch(a, b, implementation="cuda")


def test_native_ssim_does_not_depend_on_the_thread_count():
    from blurbench.ssim import ssim_torch

    if native.load_ssim() is None:
        pytest.skip(f"native SSIM kernel unavailable: {native.kernel_status().get('ssim')}")
    g = torch.Generator().manual_seed(3)
    a = torch.rand(240, 320, 3, generator=g)
    b = (a + 0.1 * torch.randn(240, 320, 3, generator=g)).clamp(0, 1)
    threads = torch.get_num_threads()
    out = []
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            x = a.clone().requires_grad_()
            v = ssim_torch(x, b)
            v.backward()
            out.append((v.item(), x.grad.clone()))
    finally:
        torch.set_num_threads(threads)
    assert out[0][0] == out[1][0] and torch.equal(out[0][1], out[1][1])


def test_ssim_torch_on_images_smaller_than_the_window_uses_the_banded_form():
    """The native kernel needs images larger than the window radius (5 px): a coarse scale of a small image falls
    back to the banded form (the same value as the convolutions)."""
    from blurbench.evaluation.images import _ssim_chw, ssim_torch

    g = torch.Generator().manual_seed(5)
    a = torch.rand(4, 6, 3, generator=g, dtype=torch.float64)
    b = torch.rand(4, 6, 3, generator=g, dtype=torch.float64)
    ref = _ssim_chw(a.permute(2, 0, 1).unsqueeze(1), b.permute(2, 0, 1).unsqueeze(1), 1.0).mean()
    assert abs(ssim_torch(a, b).item() - ref.item()) < 1e-13

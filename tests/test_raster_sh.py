"""Spherical-harmonic colours (blurbench.raster.sh) and their path through blurbench.raster.rasterize."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from blurbench.raster import rasterize, rasterize_reference
from blurbench.raster.sh import (C0, camera_centre, degree_of, num_coeffs, pad_degree, rgb_to_sh0, sh_basis,
                                 sh_to_rgb)

F64 = torch.float64


def _sphere_quadrature(n_theta=64, n_phi=128):
    """Gauss-Legendre in cos θ × uniform in φ: exact for polynomials of degree < 2 n_theta on the sphere."""
    x, w = np.polynomial.legendre.leggauss(n_theta)
    phi = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
    ct, ph = np.meshgrid(x, phi, indexing="ij")
    st = np.sqrt(1 - ct ** 2)
    d = np.stack([st * np.cos(ph), st * np.sin(ph), ct], -1).reshape(-1, 3)
    wt = (w[:, None] * np.full(n_phi, 2 * np.pi / n_phi)[None]).reshape(-1)
    return torch.tensor(d, dtype=F64), torch.tensor(wt, dtype=F64)


def test_basis_is_orthonormal_on_the_sphere_up_to_degree_3():
    """16 functions, orthonormal under ∫_S² Y_i Y_j dΩ, polynomials of degree ≤ 3: the real SH basis."""
    d, w = _sphere_quadrature()
    Y = sh_basis(d, 3)
    G = (Y * w[:, None]).T @ Y
    torch.testing.assert_close(G, torch.eye(16, dtype=F64), rtol=0, atol=1e-10)
    # and each degree-l block has the parity of a homogeneous degree-l polynomial: Y(-d) = (-1)^l Y(d)
    Yn = sh_basis(-d, 3)
    sign = torch.tensor([1] + [-1] * 3 + [1] * 5 + [-1] * 7, dtype=F64)
    torch.testing.assert_close(Yn, Y * sign, rtol=0, atol=1e-12)


def test_degree_zero_is_the_plain_colour_from_every_view():
    g = torch.Generator().manual_seed(0)
    rgb = torch.rand(20, 3, generator=g, dtype=F64)
    means = torch.randn(20, 3, generator=g, dtype=F64)
    for centre in (torch.zeros(3, dtype=F64), torch.tensor([3.0, -1.0, 2.0], dtype=F64)):
        torch.testing.assert_close(sh_to_rgb(rgb_to_sh0(rgb), means, centre), rgb, rtol=0, atol=1e-12)
        torch.testing.assert_close(sh_to_rgb(pad_degree(rgb_to_sh0(rgb), 3), means, centre), rgb, rtol=0, atol=1e-12)
    assert abs(C0 - 0.5 / np.sqrt(np.pi)) < 1e-15


def test_degree_one_follows_the_viewing_direction():
    """k_1m = 0 except the z-term: colour = 0.5 + C0 k00 + C1 k z_dir, brightest seen along +z."""
    coeffs = torch.zeros(1, 4, 3, dtype=F64)
    coeffs[0, 2, :] = 0.4  # the (l=1, m=0) term, C1 z
    mean = torch.zeros(1, 3, dtype=F64)
    from_below = sh_to_rgb(coeffs, mean, torch.tensor([0.0, 0.0, -2.0], dtype=F64))  # looking along +z
    from_above = sh_to_rgb(coeffs, mean, torch.tensor([0.0, 0.0, 2.0], dtype=F64))
    side = sh_to_rgb(coeffs, mean, torch.tensor([2.0, 0.0, 0.0], dtype=F64))
    c1 = 0.4886025119029199
    torch.testing.assert_close(from_below, torch.full((1, 3), 0.5 + 0.4 * c1, dtype=F64))
    torch.testing.assert_close(from_above, torch.full((1, 3), 0.5 - 0.4 * c1, dtype=F64))
    torch.testing.assert_close(side, torch.full((1, 3), 0.5, dtype=F64))


def test_coefficient_count_checks():
    assert [num_coeffs(d) for d in range(4)] == [1, 4, 9, 16]
    assert degree_of(9) == 2
    with pytest.raises(ValueError, match="1, 4, 9 or 16"):
        degree_of(5)
    with pytest.raises(ValueError, match="degree"):
        sh_basis(torch.zeros(1, 3), 4)
    with pytest.raises(ValueError, match="N, K, 3"):
        sh_to_rgb(torch.zeros(2, 4), torch.zeros(2, 3), torch.zeros(3))


def _scene(n=20, seed=1):
    g = torch.Generator().manual_seed(seed)
    z = torch.rand(n, generator=g, dtype=F64) * 2 + 2
    means = torch.cat([(torch.rand(n, 2, generator=g, dtype=F64) - 0.5) * z[:, None] * 0.6, z[:, None]], 1)
    quats = torch.randn(n, 4, generator=g, dtype=F64)
    ls = torch.log(torch.rand(n, 3, generator=g, dtype=F64) * 0.2 + 0.05)
    op = torch.rand(n, generator=g, dtype=F64) * 3 - 1
    sh = torch.randn(n, 16, 3, generator=g, dtype=F64) * 0.3
    K = torch.tensor([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]], dtype=F64)
    return means, quats, ls, op, sh, K


def test_rasterize_with_sh_equals_rendering_the_evaluated_colours_and_differentiates_the_pose():
    means, quats, ls, op, sh, K = _scene()
    T = torch.eye(4, dtype=F64)
    T[:3, 3] = torch.tensor([0.1, 0.0, 0.2], dtype=F64)
    pd0 = torch.tensor([0.02, -0.01, 0.0, 0.01, 0.03, -0.02], dtype=F64)
    from blurbench.raster import se3_exp_torch

    rgb = sh_to_rgb(sh, means, camera_centre(se3_exp_torch(pd0) @ T))
    a = rasterize(means, quats, ls, op, sh, T, K, 32, 24, pose_delta=pd0, backend="reference")
    b = rasterize_reference(means, quats, ls, op, rgb, T, K, 32, 24, pose_delta=pd0)
    torch.testing.assert_close(a.rgb, b.rgb, rtol=0, atol=1e-12)
    assert float((sh_to_rgb(sh, means, torch.zeros(3, dtype=F64)) - rgb).abs().max()) > 1e-3  # view-dependent

    def loss(pd, coeffs):
        return rasterize(means, quats, ls, op, coeffs, T, K, 32, 24, pose_delta=pd, backend="reference").rgb.square().sum()

    pd = pd0.clone().requires_grad_()
    co = sh.clone().requires_grad_()
    loss(pd, co).backward()
    assert float(co.grad[:, 1:].abs().sum()) > 0  # higher orders receive gradient
    eps = 1e-6
    for i in range(6):
        e = torch.zeros(6, dtype=F64)
        e[i] = eps
        num = (loss(pd0 + e, sh) - loss(pd0 - e, sh)) / (2 * eps)
        assert abs(float(num) - float(pd.grad[i])) < 1e-5 * max(1.0, abs(float(num))), i


def test_sh_batches_and_the_native_backend():
    means, quats, ls, op, sh, K = _scene(30, 2)
    T = torch.eye(4, dtype=F64).repeat(2, 1, 1)
    T[1, :3, 3] = torch.tensor([0.3, 0.0, 0.0], dtype=F64)
    m = means.clone().requires_grad_()
    out = rasterize(m, quats, ls, op, sh, T, K, 32, 24, backend="reference")
    assert out.rgb.shape == (2, 24, 32, 3) and out.means2d.shape == (2, 30, 2)
    out.rgb.sum().backward()
    assert out.means2d.grad is not None and out.means2d.grad.shape == (2, 30, 2)
    for k in range(2):
        one = rasterize(means, quats, ls, op, sh, T[k], K, 32, 24, backend="reference")
        torch.testing.assert_close(out.rgb[k].detach(), one.rgb, rtol=0, atol=1e-12)
    from blurbench.raster import capabilities

    if capabilities()["native"][0]:
        f32 = [t.float() for t in (means, quats, ls, op, sh)]
        nat = rasterize(*f32, T[1].float(), K.float(), 32, 24, backend="native")
        torch.testing.assert_close(nat.rgb.double(), out.rgb[1].detach(), rtol=0, atol=1e-4)

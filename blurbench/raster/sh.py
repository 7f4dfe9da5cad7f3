"""View-dependent colour from real spherical harmonics (degree 0-3), the colour model of 3D Gaussian splatting.

A Gaussian's colour seen from camera centre ``o`` is ``c = max(0, Σ_{l ≤ L} Σ_m k_lm Y_lm(d) + 0.5)`` with
``d = (μ - o) / |μ - o|`` the unit viewing direction in world coordinates and ``k [(L+1)², 3]`` its coefficients
(``(L+1)²`` = 1, 4, 9, 16 for L = 0-3). ``Y_lm`` is the orthonormal real basis on the unit sphere, ordered
``m = -l .. l`` within each degree, with the sign convention of the 3DGS reference code (degree 1:
``(-C1 y, C1 z, -C1 x)``); with only the ``l = 0`` coefficient, ``c = C0 k_00 + 0.5``, so ``k_00 = (rgb - 0.5) / C0``
turns a plain colour into its coefficients (:func:`rgb_to_sh0`).

Everything is plain torch (any device, autograd through the coefficients, the means and the camera pose).
:func:`blurbench.raster.rasterize` accepts ``colors [N, K, 3]`` and evaluates them here for every camera.
"""

from __future__ import annotations

import torch

C0 = 0.28209479177387814  # 1 / (2 sqrt(π))
C1 = 0.4886025119029199  # sqrt(3 / (4π))
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
      1.445305721320277, -0.5900435899266435)
MAX_DEGREE = 3


def num_coeffs(degree: int) -> int:
    """``(degree + 1)²`` coefficients per colour channel."""
    return (int(degree) + 1) ** 2


def degree_of(num: int) -> int:
    """The SH degree with ``num`` coefficients (1, 4, 9 or 16); ``ValueError`` otherwise."""
    for d in range(MAX_DEGREE + 1):
        if num_coeffs(d) == num:
            return d
    raise ValueError(f"{num} spherical-harmonic coefficients per channel: expected 1, 4, 9 or 16 (degree 0-3)")


def sh_basis(dirs: torch.Tensor, degree: int) -> torch.Tensor:
    """``dirs [..., 3]`` unit vectors -> ``[..., (degree+1)²]`` real SH values ``Y_lm`` (order above)."""
    if not 0 <= degree <= MAX_DEGREE:
        raise ValueError(f"spherical-harmonic degree must be 0-{MAX_DEGREE}, got {degree}")
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, C0)]
    if degree >= 1:
        out += [-C1 * y, C1 * z, -C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [C2[0] * xy, C2[1] * yz, C2[2] * (2 * zz - xx - yy), C2[3] * xz, C2[4] * (xx - yy)]
    if degree >= 3:
        out += [C3[0] * y * (3 * xx - yy), C3[1] * xy * z, C3[2] * y * (4 * zz - xx - yy),
                C3[3] * z * (2 * zz - 3 * xx - 3 * yy), C3[4] * x * (4 * zz - xx - yy), C3[5] * z * (xx - yy),
                C3[6] * x * (xx - 3 * yy)]
    return torch.stack(out, -1)


def sh_to_rgb(coeffs: torch.Tensor, means: torch.Tensor, cam_centre: torch.Tensor) -> torch.Tensor:
    """``coeffs [N, K, 3]``, ``means [N, 3]`` (world, m), ``cam_centre [3]`` (world, m) -> ``colors [N, 3]``
    (``max(0, Σ k Y(d) + 0.5)``, ``d`` the unit direction from the camera to each mean)."""
    if coeffs.ndim != 3 or coeffs.shape[-1] != 3 or coeffs.shape[0] != means.shape[0]:
        raise ValueError(f"SH colours must be [N, K, 3] for {means.shape[0]} Gaussians, got {tuple(coeffs.shape)}")
    degree = degree_of(coeffs.shape[1])
    v = means - cam_centre
    d = v / v.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(v.dtype).tiny ** 0.5)
    Y = sh_basis(d, degree)  # [N, K]
    return ((Y[..., None] * coeffs).sum(1) + 0.5).clamp_min(0.0)


def camera_centre(T_cw: torch.Tensor) -> torch.Tensor:
    """World position ``-Rᵀ t`` of a world-to-camera ``T_cw [4, 4]`` (differentiable)."""
    return -(T_cw[:3, :3].transpose(0, 1) @ T_cw[:3, 3])


def rgb_to_sh0(rgb: torch.Tensor) -> torch.Tensor:
    """Plain colours ``[N, 3]`` -> degree-0 coefficients ``[N, 1, 3]`` that reproduce them from every view."""
    return ((rgb - 0.5) / C0)[:, None, :]


def pad_degree(coeffs: torch.Tensor, degree: int) -> torch.Tensor:
    """``[N, K, 3]`` -> ``[N, (degree+1)², 3]`` with zero higher-order coefficients (the same colours)."""
    k = num_coeffs(degree)
    if coeffs.shape[1] > k:
        raise ValueError(f"cannot pad {coeffs.shape[1]} coefficients down to degree {degree}")
    pad = coeffs.new_zeros(coeffs.shape[0], k - coeffs.shape[1], 3)
    return torch.cat([coeffs, pad], 1)


__all__ = ["C0", "C1", "C2", "C3", "MAX_DEGREE", "camera_centre", "degree_of", "num_coeffs", "pad_degree",
           "rgb_to_sh0", "sh_basis", "sh_to_rgb"]

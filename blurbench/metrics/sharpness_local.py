"""Local-structure sharpness metrics: LPC-SI, FISH, MLV, the Sharpness Index, the Q-metric, LBP sharpness and
the Haar-wavelet blur extent.

Every metric takes the prepared grey image ``x`` (``[H, W]`` float64 in [0, 1], MATLAB ``rgb2gray`` luma of
the sRGB code values, see :mod:`blurbench.metrics.registry`) and scales to 0–255 inside where the published
method works on 8-bit values. Everything is vectorised numpy / scipy; no wavelet package is used (the CDF 9/7
and Haar transforms are written out below).

1. ``lpc_si`` — Hassen, Wang & Salama, "Image sharpness assessment based on local phase coherence", IEEE TIP
   22(7), 2013. Complex log-Gabor filters in the frequency domain, 3 scales ``s = (1, 3/2, 2)`` (centre
   frequencies ``1 / (4 s)`` cycles/pixel, radial bandwidth ``sigma_onf = 0.75``), 8 orientations (angular
   Gaussian, ``sigma_theta = (pi/8) / 1.5``, one-sided so each response is analytic), Butterworth low-pass
   (cut-off 0.45, order 15) on every filter. With ``c_{ij}`` the response at scale i, orientation j, the phase
   coherence of orientation j is ``S_j = cos(sum_i w_i * phase(c_{ij}))`` with ``w = (1, -3, 2)`` (the weights
   that cancel a phase linear in ``1/s``: ``sum w_i = 0`` and ``sum w_i / s_i = 0``), computed as the argument
   of ``c_1 * conj(c_2)^3 * c_3^2``; negative values are set to 0. Orientations are pooled with the
   finest-scale magnitude as weight, ``S(x) = sum_j e_j S_j / (sum_j e_j + C)``, ``C = 2`` (on 0–255 values),
   where ``e_j = max(0, |c_1j| - T_j)`` and ``T_j = mean + 2 std`` of ``|c_1j|`` over the image centre (the
   noise-floor removal of the authors' release). A border of ``B = round(min(H, W) / 16)`` px is dropped; the
   map values are sorted in descending order and pooled with ``u_k = exp(-((k-1)/(K-1)) / beta_k)``,
   ``beta_k = 1e-4``: ``LPC-SI = sum u_k S_(k) / sum u_k`` (1 = very sharp, 0 = very blurred). Parameters are
   those of the paper / the authors' MATLAB release. Simplification: the frequency grid is the usual
   ``k / n`` (``k / (n - 1)`` for odd ``n``, as in Kovesi's filter-bank code the release uses); the filter
   responses are computed in complex64 (the phase is insensitive to that precision).

2. ``fish`` — Vu & Chandler, "A fast wavelet-based algorithm for global and local image sharpness estimation",
   IEEE SPL 19(7), 2012. Three-level 2-D DWT with the CDF 9/7 wavelet, written here as the lifting scheme
   (Daubechies & Sweldens: ``alpha = -1.586134342``, ``beta = -0.05298011854``, ``gamma = 0.8829110762``,
   ``delta = 0.4435068522``, scaling ``zeta = 1.149604398``: low band times zeta, high band divided by zeta,
   which reproduces the published bior4.4 analysis filters, low-pass DC gain sqrt(2); whole-sample symmetric
   boundary extension). On 0–255 values, for each level n and subband XY: ``E_XYn = log10(1 + mean(S_XYn^2))``;
   ``E_n = (1 - a) (E_LHn + E_HLn) / 2 + a E_HHn`` with ``a = 0.8``; ``FISH = sum_n 2^(3-n) E_n`` (higher =
   sharper). ``fish_bb`` is the block-based index of the same paper: FISH of 16x16-px blocks with 50 % overlap
   (taken in the coefficient domain: 8/4/2-coefficient blocks at levels 1/2/3), and ``FISH_bb`` = root mean
   square of the largest 1 % of the block values.

3. ``mlv`` — Bahrami & Kot, "A fast approach for no-reference image sharpness assessment based on maximum local
   variation", IEEE SPL 21(6), 2014. On [0, 1] values, the MLV map ``psi(x) = max_{y in N8(x)} |I(x) - I(y)|``
   (interior pixels, so no padding enters the map); the MLV values are sorted in descending order and weighted
   by ``exp(-0.01 k)`` (k = 1, 2, ... the rank), the 1000 largest weighted values are kept (the authors'
   parameters ``T = 1000``, ``alpha = -0.01``) and a zero-mean generalised Gaussian is fitted by moment
   matching (``rho = E[x^2] / E[|x|]^2 = Gamma(1/g) Gamma(3/g) / Gamma(2/g)^2``, shape g by search on
   0.2..10 in steps of 0.001); the sharpness is the GGD standard deviation ``sigma = sqrt(E[x^2])`` (higher =
   sharper).

4. ``sharpness_index`` (alias ``si``) — Blanchet & Moisan, "An explicit sharpness index related to global phase
   coherence", ICASSP 2012. ``u`` is first replaced by its periodic component (Moisan, "Periodic plus smooth
   image decomposition", JMIV 2011: ``p = u - s``, ``s_hat = v_hat / (2 cos(2 pi q / M) + 2 cos(2 pi r / N)
   - 4)``, ``v`` the boundary jumps). With periodic differences ``d_x p``, ``d_y p``,
   ``TV(p) = sum |d_x p| + |d_y p|``; for the random-phase (Gaussian) model ``p * W``, W white noise of
   variance 1/(MN), the expectation and variance of TV are, exactly,
   ``mu = sqrt(2 M N / pi) (||d_x p||_2 + ||d_y p||_2)`` and
   ``sigma^2 = (2/pi) sum_z [ ||d_x p||^2 w(G_xx(z) / ||d_x p||^2) + 2 ||d_x p|| ||d_y p|| w(G_xy(z) /
   (||d_x p|| ||d_y p||)) + ||d_y p||^2 w(G_yy(z) / ||d_y p||^2) ]``, with the gradient autocorrelations
   ``G_ab(z) = sum_x d_a p(x) d_b p(x + z)`` (by FFT) and ``w(t) = t arcsin(t) + sqrt(1 - t^2) - 1``.
   ``SI = -log10 Phi((mu - TV(p)) / sigma)`` where Phi is the Gaussian tail ``Phi(t) = P(Z > t)``, i.e.
   ``SI = -log10 ndtr((TV - mu) / sigma)``, computed with ``scipy.special.log_ndtr`` (stable far in the tail:
   TV of a sharp photograph lies tens of sigma below the random-phase mean, and SI reaches thousands at
   0.25–1 Mpx). Higher = sharper; SI is invariant to an affine change of the grey levels and grows with the
   image size (it is a log-probability, not a per-pixel average).

5. ``q_metric`` (alias ``zhu_milanfar``) — Zhu & Milanfar, "Automatic parameter selection for denoising
   algorithms using a no-reference measure of image content", IEEE TIP 19(12), 2010. On 0–255 values,
   non-overlapping N x N patches (N = 8); per patch the gradient matrix ``G = [g_x, g_y]`` (``N^2 x 2``,
   central differences inside the patch, one-sided at its edges, like MATLAB ``gradient``), singular values
   ``s1 >= s2`` (closed form from ``G^T G``), coherence ``R = (s1 - s2) / (s1 + s2)`` and local
   ``Q = s1 R``. Patches with ``R > tau`` are anisotropic, ``tau = sqrt((1 - a^(1/(N^2-1))) /
   (1 + a^(1/(N^2-1))))`` for significance level ``a = 0.001`` (tau = 0.2340 for N = 8: the R that i.i.d.
   Gaussian gradients exceed with probability a). ``Q`` = mean of the local Q over the anisotropic patches
   (``average="all"`` divides the same sum by the number of all patches instead, as the authors' MATLAB
   ``MetricQ.m`` does). Higher = sharper. Undefined when no patch is anisotropic.

6. ``lbp_sharpness`` — Yi & Eramian, "LBP-based segmentation of defocus blur", IEEE TIP 25(4), 2016. Rotation
   invariant uniform LBP with P = 8, R = 1 (diagonal neighbours by bilinear interpolation) on intensities in
   [0, 1] with the threshold T_LBP = 0.016 in the comparison: bit p is ``n_p - n_c > T_LBP``, as in the
   authors' released code (MATLAB and Python); ``LBP^riu2`` = number of ones for uniform codes (at most 2
   circular 0/1 transitions), 9 otherwise. ``m_LBP = (1/N) sum_{i=6}^{9} n(LBP^riu2 = i)`` over a local
   window (N pixels, default 11x11, replicated border); the score is the mean of the m_LBP map over the image
   (higher = sharper, in [0, 1]; it reaches 0 once no pixel has 6 or more neighbours brighter by T_LBP or a
   non-uniform code, as in smooth, strongly blurred images). ``threshold_mode="abs"`` thresholds ``|n_p - n_c| >=
   T_LBP`` instead; with it a smooth ramp steeper than T_LBP per pixel gives the non-uniform code 9 and counts
   as sharp, and the score rises with blur on fine textures (skimage ``brick``), so it is not the default.
   Simplification: the released code floors the interpolated 8-bit neighbour values; here all values stay
   real.

7. ``wavelet_blur_extent`` (alias ``tong``) — Tong, Li, Zhang & Zhang, "Blur detection for digital images using
   wavelet transform", ICME 2004. Three-level orthonormal Haar DWT on 0–255 values (image cropped to a
   multiple of 16 px); ``Emap_i = sqrt(LH_i^2 + HL_i^2 + HH_i^2)``; ``Emax_i`` = maximum of Emap_i over
   non-overlapping windows of 8x8 / 4x4 / 2x2 coefficients (levels 1 / 2 / 3, i.e. one 16x16-px grid).
   Rule 1: edge point if ``Emax_i > 35`` for some i. Rule 2: ``Emax_1 > Emax_2 > Emax_3`` -> Dirac or A-step.
   Rule 3: ``Emax_1 < Emax_2 < Emax_3`` -> G-step or Roof. Rule 4: ``Emax_2 > Emax_1`` and ``Emax_2 > Emax_3``
   -> Roof. Rule 5: a G-step/Roof edge with ``Emax_1 < 35`` has lost its sharpness.
   ``BlurExtent = N_brg / N_rg`` (edge points of rules 3/4 that also satisfy rule 5, over all edge points of
   rules 3/4): 0 = sharp, 1 = blurred (lower is better); it is 1 once every G-step/Roof edge has
   ``Emax_1 < 35``. ``tong_counts`` also returns ``N_edge`` and ``N_da`` (the paper's ``Per = N_da /
   N_edge``). Choice of normalisation: the paper does not state it; the orthonormal Haar (MATLAB ``dwt2`` /
   PyWavelets convention) is used, under which the paper's threshold 35 lets a blurred edge register at level
   2 or 3 while ``Emax_1`` falls below 35 (rule 5 works as intended). In it a step edge grows across levels
   (x2 per level), so sharp steps fall under rule 3 with ``Emax_1 > 35`` (counted as sharp) and rule 2 fires
   almost only for sub-pixel structures; Per is then 0–0.06 (median 0.03, 11 of 12 below the paper's
   MinZero = 0.05) on the twelve sample images of ``skimage.data`` (camera, astronaut, coffee, chelsea,
   rocket, coins, page, text, brick, grass, gravel, immunohistochemistry; grey = MATLAB weights), which is
   why Per is not registered as a metric. ``normalisation="l1"`` (each level
   averages, ``LL = (a+b+c+d)/4``, details ``(+-a+-b+-c+-d)/4``: step constant, Dirac decreasing across
   levels, as the paper's rule 2 assumes) makes Per informative (0.24–0.76 on those twelve images) but then a
   blurred edge must exceed 70 grey levels within 8 px to be an edge at all, and BlurExtent saturates by
   Gaussian sigma = 2.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from ..lazy import lazy_module
from .registry import MetricUndefined, register_metric

sfft = lazy_module("scipy.fft")
ndimage = lazy_module("scipy.ndimage")
_special = lazy_module("scipy.special")

_WORKERS = -1  # scipy.fft: use every core

# --------------------------------------------------------------------------------------------------
# 1. LPC-SI
# --------------------------------------------------------------------------------------------------


def _kovesi_freq(n: int) -> np.ndarray:
    """Normalised frequencies in FFT order: k / n (even n) or k / (n - 1) (odd n)."""
    k = np.fft.fftfreq(n) * n
    return k / (n if n % 2 == 0 else n - 1)


@lru_cache(maxsize=2)  # a 1280x720 bank is 88 MB
def _log_gabor_bank(rows: int, cols: int, scales: tuple[float, ...], norient: int) -> np.ndarray:
    """``[nscale, norient, rows, cols]`` float32 transfer functions (zero frequency at [0, 0])."""
    fy = _kovesi_freq(rows)[:, None]
    fx = _kovesi_freq(cols)[None, :]
    radius = np.sqrt(fx ** 2 + fy ** 2)
    radius[0, 0] = 1.0
    theta = np.arctan2(-fy, fx)
    lowpass = 1.0 / (1.0 + (radius / 0.45) ** (2 * 15))
    sigma_onf = 0.75
    theta_sigma = np.pi / norient / 1.5
    spreads = []
    for o in range(norient):
        ang = o * np.pi / norient
        dtheta = np.abs(np.remainder(theta - ang + np.pi, 2.0 * np.pi) - np.pi)  # wrapped distance in [0, pi]
        spreads.append(np.exp(-(dtheta ** 2) / (2.0 * theta_sigma ** 2)).astype(np.float32))
    bank = np.empty((len(scales), norient, rows, cols), dtype=np.float32)
    for si, s in enumerate(scales):
        f0 = 1.0 / (4.0 * s)  # minimum wavelength 4 px, times the scale factor
        g = np.exp(-(np.log(radius / f0) ** 2) / (2.0 * np.log(sigma_onf) ** 2)) * lowpass
        g[0, 0] = 0.0
        g = g.astype(np.float32)
        for o in range(norient):
            np.multiply(g, spreads[o], out=bank[si, o])
    bank.setflags(write=False)
    return bank


def _matlab_round(v: float) -> int:
    return int(np.floor(v + 0.5))


def _cpow(c: np.ndarray, w: int) -> np.ndarray:
    """c**w for an integer w (conj(c)**|w| for w < 0: same argument as c**w, a different modulus)."""
    base = np.conj(c) if w < 0 else c
    out = base.copy()
    for _ in range(abs(w) - 1):
        out *= base
    return out


def lpc_map(x: np.ndarray, scales: tuple[float, ...] = (1.0, 1.5, 2.0), weights: tuple[int, ...] = (1, -3, 2),
            C: float = 2.0, norient: int = 8, border: int | None = None) -> tuple[np.ndarray, int]:
    """The LPC sharpness map of a grey [0, 1] image (on 0–255 values) and the border B used for pooling."""
    if len(weights) != len(scales) or any(int(w) != w or w == 0 for w in weights):
        raise ValueError("LPC weights must be non-zero integers, one per scale")
    img = np.asarray(x, dtype=np.float64) * 255.0
    rows, cols = img.shape
    B = _matlab_round(min(rows, cols) / 16.0) if border is None else int(border)
    bank = _log_gabor_bank(rows, cols, tuple(float(s) for s in scales), int(norient))
    spec = sfft.fft2(img, workers=_WORKERS).astype(np.complex64)
    num = np.zeros((rows, cols))
    den = np.full((rows, cols), float(C))
    for o in range(norient):  # one orientation at a time keeps the working set small
        resp = sfft.ifft2(spec * bank[:, o], axes=(-2, -1), workers=_WORKERS, overwrite_x=True)  # [S, H, W]
        # phase coherence: the argument of prod_s c_s^{w_s}
        prod = _cpow(resp[0], int(weights[0]))
        for si in range(1, len(scales)):
            prod *= _cpow(resp[si], int(weights[si]))
        mag = np.abs(prod)
        coh = np.divide(prod.real, mag, out=np.ones_like(mag), where=mag > 0)  # cos(arg); arg(0) = 0
        np.maximum(coh, 0.0, out=coh)
        energy = np.abs(resp[0])  # finest-scale magnitude, float32
        centre = (energy[B:rows - B, B:cols - B] if B > 0 else energy).astype(np.float64)
        energy -= np.float32(centre.mean() + 2.0 * centre.std(ddof=1))
        np.maximum(energy, 0.0, out=energy)
        num += coh * energy
        den += energy
    smap = num / den
    return smap, B


def _lpc_pool(values: np.ndarray, beta_k: float) -> float:
    v = values.ravel()
    K = v.size
    if K == 1:
        return float(v[0])
    # u_k = exp(-((k-1)/(K-1))/beta_k) is below exp(-60) after m values; only those need sorting
    m = int(min(K, np.ceil(60.0 * beta_k * (K - 1)) + 1))
    top = np.partition(v, K - m)[K - m:] if m < K else v
    top = np.sort(top)[::-1]
    u = np.exp(-(np.arange(m) / (K - 1)) / beta_k)
    return float(np.sum(top * u) / np.sum(u))


@register_metric("lpc_si", lower_better=False, score_range=(0.0, 1.0), input="grey", colour="srgb",
                 family="sharpness", aliases=("lpc-si", "lpcsi"), min_size=32,
                 citation="R. Hassen, Z. Wang, M. M. A. Salama, Image sharpness assessment based on local phase "
                          "coherence, IEEE TIP 22(7):2798-2810, 2013",
                 reference="paper's parameters (scales 1, 3/2, 2; w = 1, -3, 2; 8 orientations; C = 2; "
                           "beta_k = 1e-4); tests: blur monotonicity on real photographs, GoPro pair")
def lpc_si(x: np.ndarray, beta_k: float = 1e-4, **kw) -> float:
    smap, B = lpc_map(x, **kw)
    rows, cols = smap.shape
    centre = smap[B:rows - B, B:cols - B] if B > 0 else smap
    if centre.size == 0:
        raise MetricUndefined("lpc_si: image too small for its border crop")
    return _lpc_pool(centre, beta_k)


# --------------------------------------------------------------------------------------------------
# 2. FISH (CDF 9/7 lifting)
# --------------------------------------------------------------------------------------------------

_CDF97_LIFT = (-1.586134342059924, -0.052980118572961, 0.882911075530934, 0.443506852043971)
_CDF97_ZETA = 1.149604398860242


def _cdf97_axis0(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One CDF 9/7 analysis step along axis 0 (lifting, whole-sample symmetric extension).

    Returns (low, high) with ceil(n/2) and floor(n/2) rows."""
    n = x.shape[0]
    if n < 2:
        raise MetricUndefined("CDF 9/7 step needs at least 2 samples")
    s = x[0::2].copy()
    d = x[1::2].copy()
    ns, nd = s.shape[0], d.shape[0]
    a, b, c, e = _CDF97_LIFT

    def predict(s, d, k):
        s_ext = np.concatenate([s, s[-1:]], axis=0)  # x[n] = x[n-2] when n is even
        d += k * (s[:nd] + s_ext[1:nd + 1])

    def update(s, d, k):
        d_ext = np.concatenate([d[:1], d, d[-1:]], axis=0)  # x[-1] = x[1]; x[n] = x[n-2] when n is odd
        s += k * (d_ext[0:ns] + d_ext[1:ns + 1])

    predict(s, d, a)
    update(s, d, b)
    predict(s, d, c)
    update(s, d, e)
    return s * _CDF97_ZETA, d / _CDF97_ZETA


def cdf97_dwt2(img: np.ndarray, levels: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Multi-level 2-D CDF 9/7 DWT: ``[(LH_1, HL_1, HH_1), ..., (LH_L, HL_L, HH_L)]``, level 1 finest.

    LH: low-pass along rows (vertical), high-pass along columns (horizontal detail responds to vertical
    edges); HL the transpose; HH diagonal."""
    out = []
    ll = np.asarray(img, dtype=np.float64)
    for _ in range(levels):
        if min(ll.shape) < 2:
            raise MetricUndefined(f"image too small for a {levels}-level DWT")
        lo_r, hi_r = _cdf97_axis0(ll.T)  # along columns (x)
        lo_r, hi_r = lo_r.T, hi_r.T
        ll_, hl = _cdf97_axis0(lo_r)  # low along x, then along y
        lh, hh = _cdf97_axis0(hi_r)
        out.append((lh, hl, hh))
        ll = ll_
    return out


def _fish_combine(e_lh, e_hl, e_hh, alpha: float = 0.8):
    return (1.0 - alpha) * (e_lh + e_hl) / 2.0 + alpha * e_hh


@register_metric("fish", lower_better=False, score_range=(0.0, None), input="grey", colour="srgb",
                 family="sharpness", min_size=16,
                 citation="P. V. Vu, D. M. Chandler, A fast wavelet-based algorithm for global and local image "
                          "sharpness estimation, IEEE SPL 19(7):423-426, 2012",
                 reference="own CDF 9/7 lifting checked against the published bior4.4 analysis filters; tests: "
                           "blur monotonicity on real photographs")
def fish(x: np.ndarray, alpha: float = 0.8) -> float:
    bands = cdf97_dwt2(np.asarray(x) * 255.0, 3)
    total = 0.0
    for n, (lh, hl, hh) in enumerate(bands, start=1):
        e = [np.log10(1.0 + np.mean(b ** 2)) for b in (lh, hl, hh)]
        total += 2.0 ** (3 - n) * _fish_combine(*e, alpha=alpha)
    return float(total)


def _tile_sums(a: np.ndarray, t: int, nr: int, nc: int) -> np.ndarray:
    a = a[:nr * t, :nc * t]
    return a.reshape(nr, t, nc, t).sum(axis=(1, 3))


def fish_map(x: np.ndarray, alpha: float = 0.8) -> np.ndarray:
    """FISH of 16x16-px blocks with 8-px stride (block FISH map, in the coefficient domain)."""
    img = np.asarray(x) * 255.0
    r, c = img.shape
    r0, c0 = r // 8 - 1, c // 8 - 1
    if r0 < 1 or c0 < 1:
        raise MetricUndefined("fish_bb needs at least 16x16 px")
    bands = cdf97_dwt2(img, 3)
    out = np.zeros((r0, c0))
    for n, (lh, hl, hh) in enumerate(bands, start=1):
        t = 4 // 2 ** (n - 1)  # half-block (= stride) in coefficients: 4, 2, 1
        es = []
        for b in (lh, hl, hh):
            tiles = _tile_sums(b ** 2, t, r0 + 1, c0 + 1)
            blk = tiles[:-1, :-1] + tiles[1:, :-1] + tiles[:-1, 1:] + tiles[1:, 1:]
            es.append(np.log10(1.0 + blk / (2 * t) ** 2))
        out += 2.0 ** (3 - n) * _fish_combine(*es, alpha=alpha)
    return out


@register_metric("fish_bb", lower_better=False, score_range=(0.0, None), input="grey", colour="srgb",
                 family="sharpness", aliases=("fishbb",), min_size=32,
                 citation="P. V. Vu, D. M. Chandler, A fast wavelet-based algorithm for global and local image "
                          "sharpness estimation, IEEE SPL 19(7):423-426, 2012 (block-based FISH_bb)",
                 reference="block FISH (16x16, 50 % overlap), RMS of the top 1 %; tests: blur monotonicity")
def fish_bb(x: np.ndarray, alpha: float = 0.8, top: float = 0.01) -> float:
    m = np.sort(fish_map(x, alpha=alpha).ravel())[::-1]
    k = max(1, int(np.floor(m.size * top)))
    return float(np.sqrt(np.mean(m[:k] ** 2)))


# --------------------------------------------------------------------------------------------------
# 3. MLV
# --------------------------------------------------------------------------------------------------


def mlv_map(x: np.ndarray) -> np.ndarray:
    """Maximum absolute difference to the 8 neighbours, for the interior pixels ``[H-2, W-2]``."""
    x = np.asarray(x, dtype=np.float64)
    h, w = x.shape
    c = x[1:h - 1, 1:w - 1]
    out = np.zeros_like(c)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == 0 and dx == 0:
                continue
            nb = x[1 + dy:h - 1 + dy, 1 + dx:w - 1 + dx]
            np.maximum(out, np.abs(c - nb), out=out)
    return out


_GGD_SHAPES = np.arange(0.2, 10.0 + 1e-9, 0.001)


@lru_cache(maxsize=1)
def _ggd_ratio() -> np.ndarray:
    """Gamma(1/a) Gamma(3/a) / Gamma(2/a)^2 over ``_GGD_SHAPES`` (from log-gammas: no overflow)."""
    gl = _special.gammaln
    return np.exp(gl(1.0 / _GGD_SHAPES) + gl(3.0 / _GGD_SHAPES) - 2.0 * gl(2.0 / _GGD_SHAPES))


def ggd_fit(v: np.ndarray) -> tuple[float, float]:
    """Zero-mean generalised Gaussian fit by moment matching: (shape, standard deviation).

    ``rho = E[x^2] / E[|x|]^2`` is matched to ``Gamma(1/g) Gamma(3/g) / Gamma(2/g)^2`` on g = 0.2..10 (step
    0.001); sigma = sqrt(E[x^2]). The shape is NaN when all values are 0."""
    v = np.asarray(v, dtype=np.float64).ravel()
    s2 = float(np.mean(v ** 2))
    e = float(np.mean(np.abs(v)))
    if e == 0.0:
        return float("nan"), 0.0
    rho = s2 / e ** 2
    g = float(_GGD_SHAPES[np.argmin(np.abs(rho - _ggd_ratio()))])
    return g, float(np.sqrt(s2))


@register_metric("mlv", lower_better=False, score_range=(0.0, 1.0), input="grey", colour="srgb",
                 family="sharpness", aliases=("max_local_variation",), min_size=16,
                 citation="K. Bahrami, A. C. Kot, A fast approach for no-reference image sharpness assessment "
                          "based on maximum local variation, IEEE SPL 21(6):751-755, 2014",
                 reference="authors' parameters (T = 1000 values, rank weights exp(-0.01 k)); GGD moment fit "
                           "checked on synthetic GGD samples; tests: blur monotonicity")
def mlv(x: np.ndarray, T: int = 1000, rate: float = 0.01) -> float:
    v = np.sort(mlv_map(x).ravel())[::-1]
    k = min(int(T), v.size)
    wv = v[:k] * np.exp(-rate * np.arange(1, k + 1))
    _, sigma = ggd_fit(wv)
    return sigma


# --------------------------------------------------------------------------------------------------
# 4. Sharpness Index (Blanchet & Moisan)
# --------------------------------------------------------------------------------------------------


def periodic_component(u: np.ndarray) -> np.ndarray:
    """Moisan's periodic component p = u - s of the periodic + smooth decomposition."""
    u = np.asarray(u, dtype=np.float64)
    M, N = u.shape
    v = np.zeros_like(u)
    jr = u[-1, :] - u[0, :]
    v[0, :] += jr
    v[-1, :] -= jr
    jc = u[:, -1] - u[:, 0]
    v[:, 0] += jc
    v[:, -1] -= jc
    q = np.arange(M)[:, None]
    r = np.arange(N)[None, :]
    den = 2.0 * np.cos(2.0 * np.pi * q / M) + 2.0 * np.cos(2.0 * np.pi * r / N) - 4.0
    den[0, 0] = 1.0
    sh = sfft.fft2(v, workers=_WORKERS) / den
    sh[0, 0] = 0.0
    return u - sfft.ifft2(sh, workers=_WORKERS).real


def _omega(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, -1.0, 1.0)
    return t * np.arcsin(t) + np.sqrt(1.0 - t * t) - 1.0


def tv_random_phase_moments(p: np.ndarray) -> tuple[float, float, float]:
    """(TV(p), mu, sigma) for a (periodic) image p: TV with periodic forward differences and the exact mean
    and standard deviation of TV(p * W), W Gaussian white noise of variance 1/(MN)."""
    p = np.asarray(p, dtype=np.float64)
    M, N = p.shape
    gx = np.roll(p, -1, axis=1) - p
    gy = np.roll(p, -1, axis=0) - p
    tv = float(np.abs(gx).sum() + np.abs(gy).sum())
    nx = float(np.sqrt(np.sum(gx ** 2)))
    ny = float(np.sqrt(np.sum(gy ** 2)))
    mu = np.sqrt(2.0 * M * N / np.pi) * (nx + ny)
    var = 0.0
    fx = sfft.fft2(gx, workers=_WORKERS) if nx > 0 else None
    fy = sfft.fft2(gy, workers=_WORKERS) if ny > 0 else None
    if fx is not None:
        gxx = sfft.ifft2(np.abs(fx) ** 2, workers=_WORKERS).real
        var += nx ** 2 * np.sum(_omega(gxx / nx ** 2))
    if fy is not None:
        gyy = sfft.ifft2(np.abs(fy) ** 2, workers=_WORKERS).real
        var += ny ** 2 * np.sum(_omega(gyy / ny ** 2))
    if fx is not None and fy is not None:
        gxy = sfft.ifft2(np.conj(fx) * fy, workers=_WORKERS).real
        var += 2.0 * nx * ny * np.sum(_omega(gxy / (nx * ny)))
    var *= 2.0 / np.pi
    return tv, float(mu), float(np.sqrt(max(var, 0.0)))


@register_metric("sharpness_index", lower_better=False, score_range=(0.0, None), input="grey", colour="srgb",
                 family="sharpness", aliases=("si",), min_size=16,
                 citation="G. Blanchet, L. Moisan, An explicit sharpness index related to global phase coherence, "
                          "ICASSP 2012, pp. 1065-1068",
                 reference="closed-form mean/variance of TV under the Gaussian random-phase model, checked by "
                           "Monte Carlo; periodic component checked by its Laplacian identity; blur monotonicity")
def sharpness_index(x: np.ndarray, periodic: bool = True) -> float:
    u = np.asarray(x, dtype=np.float64)
    p = periodic_component(u) if periodic else u
    tv, mu, sigma = tv_random_phase_moments(p)
    if not sigma > 0.0:
        raise MetricUndefined("sharpness_index is undefined for a constant image (TV variance 0)")
    # Phi in the paper is the Gaussian tail, Phi(t) = P(Z > t) = ndtr(-t)
    return float(-_special.log_ndtr((tv - mu) / sigma) / np.log(10.0))


# --------------------------------------------------------------------------------------------------
# 5. Q-metric (Zhu & Milanfar)
# --------------------------------------------------------------------------------------------------


def q_threshold(N: int = 8, alpha: float = 0.001) -> float:
    """Coherence threshold tau: P(R > tau) = alpha for i.i.d. Gaussian gradients on an N x N patch."""
    a = alpha ** (1.0 / (N * N - 1))
    return float(np.sqrt((1.0 - a) / (1.0 + a)))


def patch_coherence(x255: np.ndarray, N: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(s1, R) for every non-overlapping N x N patch (top-left aligned, remainder dropped)."""
    h, w = x255.shape[0] // N, x255.shape[1] // N
    if h < 1 or w < 1:
        raise MetricUndefined(f"q_metric needs at least {N}x{N} px")
    p = np.asarray(x255, dtype=np.float64)[:h * N, :w * N].reshape(h, N, w, N)
    gy = np.gradient(p, axis=1)
    gx = np.gradient(p, axis=3)
    a = np.sum(gx * gx, axis=(1, 3))
    b = np.sum(gy * gy, axis=(1, 3))
    c = np.sum(gx * gy, axis=(1, 3))
    half = (a + b) / 2.0
    rad = np.sqrt(((a - b) / 2.0) ** 2 + c * c)
    s1 = np.sqrt(half + rad)
    s2 = np.sqrt(np.maximum(half - rad, 0.0))
    den = s1 + s2
    R = np.where(den > 0, (s1 - s2) / np.where(den > 0, den, 1.0), 0.0)
    return s1, R


@register_metric("q_metric", lower_better=False, score_range=(0.0, None), input="grey", colour="srgb",
                 family="sharpness", aliases=("zhu_milanfar", "metric_q"), min_size=16,
                 citation="X. Zhu, P. Milanfar, Automatic parameter selection for denoising algorithms using a "
                          "no-reference measure of image content, IEEE TIP 19(12):3116-3132, 2010",
                 reference="threshold tau checked by Monte Carlo on Gaussian gradients; singular values checked "
                           "against numpy SVD; blur monotonicity")
def q_metric(x: np.ndarray, N: int = 8, alpha: float = 0.001, average: str = "anisotropic") -> float:
    s1, R = patch_coherence(np.asarray(x) * 255.0, N)
    aniso = R > q_threshold(N, alpha)
    if average == "all":
        return float(np.sum(s1[aniso] * R[aniso]) / R.size)
    if average != "anisotropic":
        raise ValueError("average must be 'anisotropic' or 'all'")
    if not np.any(aniso):
        raise MetricUndefined("q_metric: no anisotropic patch in the image")
    return float(np.mean(s1[aniso] * R[aniso]))


# --------------------------------------------------------------------------------------------------
# 6. LBP sharpness (Yi & Eramian)
# --------------------------------------------------------------------------------------------------


def lbp_riu2(x: np.ndarray, threshold: float = 0.016, mode: str = "signed") -> np.ndarray:
    """Rotation-invariant uniform LBP (P = 8, R = 1) with the thresholded comparison; replicated border."""
    x = np.asarray(x, dtype=np.float64)
    h, w = x.shape
    P = np.pad(x, 1, mode="edge")

    def at(dy, dx):
        return P[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]

    t = np.sqrt(2.0) / 2.0  # offset of a diagonal sample on the unit circle

    def diag(dy, dx):  # bilinear interpolation at (dy * t, dx * t)
        return ((1 - t) * ((1 - t) * x + t * at(0, dx)) + t * ((1 - t) * at(dy, 0) + t * at(dy, dx)))

    # counter-clockwise from the right neighbour (image rows grow downwards)
    nbrs = [at(0, 1), diag(-1, 1), at(-1, 0), diag(-1, -1), at(0, -1), diag(1, -1), at(1, 0), diag(1, 1)]
    if mode == "abs":
        bits = [np.abs(n - x) >= threshold for n in nbrs]
    elif mode == "signed":
        bits = [(n - x) > threshold for n in nbrs]
    else:
        raise ValueError("mode must be 'abs' or 'signed'")
    bits = np.stack(bits).astype(np.int8)
    ones = bits.sum(axis=0)
    transitions = np.abs(bits - np.roll(bits, 1, axis=0)).sum(axis=0)
    return np.where(transitions <= 2, ones, 9).astype(np.int8)


def lbp_sharpness_map(x: np.ndarray, threshold: float = 0.016, window: int = 11, mode: str = "signed") -> np.ndarray:
    codes = lbp_riu2(x, threshold, mode)
    hit = (codes >= 6).astype(np.float64)
    return ndimage.uniform_filter(hit, size=int(window), mode="nearest")


@register_metric("lbp_sharpness", lower_better=False, score_range=(0.0, 1.0), input="grey", colour="srgb",
                 family="sharpness", aliases=("lbp", "m_lbp"), min_size=16,
                 citation="X. Yi, M. Eramian, LBP-based segmentation of defocus blur, IEEE TIP 25(4):1626-1638, "
                          "2016",
                 reference="riu2 codes checked against skimage.feature.local_binary_pattern('uniform') with "
                           "T = 0 on a continuous-valued image; blur monotonicity")
def lbp_sharpness(x: np.ndarray, threshold: float = 0.016, window: int = 11, threshold_mode: str = "signed") -> float:
    return float(np.mean(lbp_sharpness_map(x, threshold, window, threshold_mode)))


# --------------------------------------------------------------------------------------------------
# 7. Haar blur extent (Tong et al.)
# --------------------------------------------------------------------------------------------------


def _haar_level(a: np.ndarray, normalisation: str) -> tuple[np.ndarray, np.ndarray]:
    p, q = a[0::2, 0::2], a[0::2, 1::2]
    r, s = a[1::2, 0::2], a[1::2, 1::2]
    k = 0.25 if normalisation == "l1" else 0.5
    ll = k * (p + q + r + s)
    d1 = k * (p + q - r - s)
    d2 = k * (p - q + r - s)
    d3 = k * (p - q - r + s)
    return ll, np.sqrt(d1 * d1 + d2 * d2 + d3 * d3)


def tong_emax(x: np.ndarray, normalisation: str = "orthonormal") -> np.ndarray:
    """``[3, H/16, W/16]``: Emax_1..3, the window maxima of the Haar edge maps."""
    if normalisation not in ("l1", "orthonormal"):
        raise ValueError("normalisation must be 'l1' or 'orthonormal'")
    img = np.asarray(x, dtype=np.float64) * 255.0
    H, W = (img.shape[0] // 16) * 16, (img.shape[1] // 16) * 16
    if H < 16 or W < 16:
        raise MetricUndefined("the Haar blur extent needs at least 16x16 px")
    ll = img[:H, :W]
    gh, gw = H // 16, W // 16
    emax = np.empty((3, gh, gw))
    for i in range(3):
        ll, emap = _haar_level(ll, normalisation)
        t = 8 >> i  # window 8, 4, 2 coefficients
        emax[i] = emap.reshape(gh, t, gw, t).max(axis=(1, 3))
    return emax


def tong_rules(e1: np.ndarray, e2: np.ndarray, e3: np.ndarray, threshold: float = 35.0) -> dict[str, int]:
    """Counts of the paper's rules on the Emax maps: edge (rule 1), da (rule 2), rg (rules 3/4), brg (rule 5)."""
    edge = (e1 > threshold) | (e2 > threshold) | (e3 > threshold)
    da = edge & (e1 > e2) & (e2 > e3)
    rg = edge & (((e1 < e2) & (e2 < e3)) | ((e2 > e1) & (e2 > e3)))
    brg = rg & (e1 < threshold)
    return {"edge": int(edge.sum()), "da": int(da.sum()), "rg": int(rg.sum()), "brg": int(brg.sum())}


def tong_counts(x: np.ndarray, threshold: float = 35.0, normalisation: str = "orthonormal") -> dict[str, int]:
    return tong_rules(*tong_emax(x, normalisation), threshold=threshold)


@register_metric("wavelet_blur_extent", lower_better=True, score_range=(0.0, 1.0), input="grey", colour="srgb",
                 family="sharpness", aliases=("tong", "haar_blur_extent"), min_size=32,
                 citation="H. Tong, M. Li, H. Zhang, C. Zhang, Blur detection for digital images using wavelet "
                          "transform, IEEE ICME 2004, pp. 17-20",
                 reference="rules checked on hand-made Emax values and on synthetic sharp / blurred steps; blur "
                           "monotonicity")
def wavelet_blur_extent(x: np.ndarray, threshold: float = 35.0, normalisation: str = "orthonormal") -> float:
    n = tong_counts(x, threshold, normalisation)
    if n["rg"] == 0:
        raise MetricUndefined("wavelet_blur_extent: no G-step/Roof edge point (rules 3/4) in the image")
    return n["brg"] / n["rg"]

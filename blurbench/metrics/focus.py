"""Focus measure operators of Pertuz, Puig & García (2013), plus total variation.

Citation: S. Pertuz, D. Puig, M. A. García, "Analysis of focus measure operators for shape-from-focus",
Pattern Recognition 46(5):1415-1432, 2013 (doi:10.1016/j.patcog.2012.11.011). Each operator also cites the
paper that proposed it.

Conventions (all operators)
---------------------------
* Input: ``I`` = grey image, ``[H, W] float64`` in [0, 1] (MATLAB ``rgb2gray`` luma of the sRGB values, as
  prepared by the registry). Every score is in units of that [0, 1] scale (multiply by 255 or 255**2 to get
  the 8-bit numbers some papers report).
* Shape-from-focus sums a per-pixel operator response over a window; for a whole-image score we take the
  **per-pixel mean** (not the sum) of the response, so the score does not depend on the image size. The mean
  runs over the pixels whose filter support lies completely inside the image ("valid" region), so there is no
  border padding and no border artefact; statistics (variances, ratios) are taken over the same region.
* All operators are higher = sharper. ``x`` is the column (horizontal) index, ``y`` the row index;
  ``Ix = I(x+1, y) - I(x, y)``, ``Iy = I(x, y+1) - I(x, y)`` are forward differences; ``*`` is correlation with a
  3x3 (or larger) mask; ``mean`` is over the valid region; ``var`` is the population variance over it.
* Parameters that the paper does not fix are keyword options of the metric function (pass them to
  ``create_metric(name, **options)``); the defaults are listed below.

Operators
---------
=====  =========================  ==========================================================================
name   operator                   per-pixel response / score (mean over the valid region)
=====  =========================  ==========================================================================
teng   Tenengrad                  mean(Gx^2 + Gy^2), Gx = I*Sx, Gy = I*Sx', Sx = [-1 0 1; -2 0 2; -1 0 1]
                                  (Krotkov 1987; no threshold)
tenv   Tenengrad variance         var(G), G = sqrt(Gx^2 + Gy^2) (Pech-Pacheco et al. 2000)
lapv   variance of Laplacian      var(I*L), L = [0 1 0; 1 -4 1; 0 1 0] (Pech-Pacheco et al. 2000)
lapm   modified Laplacian         mean(|I*Lx| + |I*Ly|), Lx = [-1 2 -1], Ly = Lx' (Nayar & Nakagawa 1994)
lapd   diagonal Laplacian         mean(|I*Lx| + |I*Ly| + |I*Ld1| + |I*Ld2|), Ld1 = [0 0 1; 0 -2 0; 1 0 0]/sqrt2,
                                  Ld2 = [1 0 0; 0 -2 0; 0 0 1]/sqrt2 (Thelen et al. 2009)
bren   Brenner's gradient         mean(max(I(x+2,y) - I(x,y), I(x,y+2) - I(x,y))^2) (Brenner et al. 1976;
                                  the signed maximum of the two differences, squared: Pertuz et al.'s 2-D
                                  form of Brenner's 1-D measure)
grae   energy of gradient         mean(Ix^2 + Iy^2) (Subbarao et al. 1993)
grat   thresholded abs. gradient  mean(|Ix| [|Ix| >= T] + |Iy| [|Iy| >= T]), T = 0.01 (Santos et al. 1997)
sfrq   spatial frequency          mean(sqrt(Ix^2 + Iy^2)) (Eskicioglu & Fisher 1995, per-pixel form)
gder   Gaussian derivative        mean((I*Gx)^2 + (I*Gy)^2), Gx, Gy = derivative-of-Gaussian masks, sigma = 1
                                  (Geusebroek et al. 2000)
sfil   steerable filters          mean(max_theta (cos(theta) I*Gx + sin(theta) I*Gy)), theta = 0, 45, ..., 315
                                  deg, sigma = 1 (Minhas et al. 2009)
curv   image curvature            mean(|p0| + |p1| + |p2| + |p3|) of the least-squares fit
                                  f = p0 x + p1 y + p2 x^2 + p3 y^2 on the 3x3 neighbourhood:
                                  p0 = I*M1, p1 = I*M1', p2 = 3/2 I*M2 - I*M2', p3 = -I*M2 + 3/2 I*M2',
                                  M1 = [-1 0 1; -1 0 1; -1 0 1]/6, M2 = [1 0 1; 1 0 1; 1 0 1]/5
                                  (Helmli & Scherer 2001)
cont   image contrast             mean(sum_{8 neighbours (i,j)} |I(x,y) - I(i,j)|) (Nanda & Cutler 2001)
helm   Helmli's mean method       mean(R), R = max(mu, I)/min(mu, I) with mu = 3x3 local mean
                                  (Helmli & Scherer 2001; regularised, see below)
vola   Vollath's F4               mean(I(x,y) I(x+1,y)) - mean(I(x,y) I(x+2,y)), averaged over the x and y
                                  directions (Vollath 1987)
gllv   grey-level local variance  var(V), V = 3x3 local (population) variance of I (Pech-Pacheco et al. 2000)
acmo   absolute central moment    sum_k |k - m| P_k = mean(|I - m|), m = mean(I), P = grey-level histogram
                                  (Shirvaikar 2004; whole image)
dcte   DCT energy ratio           mean over 8x8 windows of sum_{(u,v) != (0,0)} F(u,v)^2 / F(0,0)^2, F = the
                                  orthonormal 2-D DCT-II of the window (Shen & Chen 2006; regularised, see
                                  below)
wavs   sum of wavelet coeffs      mean(|LH| + |HL| + |HH|), one-level db6 DWT (Yang & Nelson 2003)
wavr   ratio of wavelet coeffs    sum(LH^2 + HL^2 + HH^2) / sum(LL^2), one-level db6 DWT (Xie et al. 2006)
tv     total variation            mean(|Ix| + |Iy|) (anisotropic L1; Rudin, Osher & Fatemi 1992)
=====  =========================  ==========================================================================

Definition choices (where the paper leaves a parameter open, or a literal reading is undefined)
--------------------------------------------------------------------------------------------------
* ``grat``: threshold ``T = 0.01`` (about 2.5 grey levels of an 8-bit image, above typical sensor/JPEG noise);
  with ``T = 0`` the operator is identical to ``tv``. Normalised by the number of pixels, not by the number of
  supra-threshold gradients, so that it is a per-pixel mean like the others.
* ``sfrq``: Eskicioglu & Fisher's global form sqrt(mean Ix^2 + mean Iy^2) is a monotone function of ``grae``;
  we use the per-pixel form (mean of the gradient magnitude, the isotropic total variation), which is what a
  window sum of a per-pixel operator gives.
* ``gder`` / ``sfil``: sampled derivative-of-Gaussian masks, sigma = 1 px, radius 4 sigma, the smoothing part
  normalised to sum 1 and the derivative part to unit response on a unit ramp (so ``I*Gx`` estimates dI/dx).
* ``curv``: the fitted model has no constant term (as defined by Helmli & Scherer), so a flat image of level c
  scores 1.2 c (p2 = p3 = 0.6 c), not 0; the score therefore also grows with brightness.
* ``helm``: window 3x3. The ratio is undefined where a pixel or its local mean is 0; we regularise it as
  R = (max(mu, I) + eps)/(min(mu, I) + eps) with eps = 1/255 (one 8-bit grey level). A flat image scores 1.
* ``vola``: Vollath's F4 is a one-dimensional (line-scan) measure; the original and Pertuz et al. use one
  direction. We average the x and y versions so that the score is not blind to the direction of the blur.
* ``gllv``: local window 3x3; ``lapv`` uses the 4-neighbour Laplacian.
* ``acmo``: computed from the grey values themselves (no 256-bin quantisation): with the histogram P_k over
  the unquantised levels, sum_k |k - m| P_k is exactly the mean absolute deviation.
* ``dcte``: every 8x8 window (sliding, all positions), i.e. the window the paper's per-pixel operator uses;
  by Parseval, with the orthonormal DCT the AC energy is 64 var(window) and F(0,0)^2 = 64 mean(window)^2, so
  the ratio is var/mean^2 of the window, computed with box sums. The ratio is scale-free, so nearly black
  windows (a few grey levels, or the faint tail of a blur spreading into a black background) get huge ratios
  and the literal definition is 0/0 on black; we regularise the DC energy by one 8-bit grey level,
  var/(mean^2 + eps^2) with eps = 1/255 (changes windows of mean >= 0.1 by < 0.2 %; flat and black windows
  score 0).
* ``wavs`` / ``wavr``: Daubechies db6 (12 taps, extremal phase), one level, as in the paper. The filter is
  computed here by the spectral factorisation of Daubechies' polynomial (matches the 12 published decimals);
  the transform is the orthonormal analysis step (correlate with the filter, keep every other sample) on rows
  then columns, keeping only coefficients whose support lies inside the image (no boundary
  extension). ``wavs`` is the mean per coefficient position (about H*W/4 of them); ``wavr`` is a ratio and
  raises ``MetricUndefined`` when the approximation has no energy (a black image).
"""

from __future__ import annotations

from math import comb

import numpy as np

from ..lazy import lazy_module

cv2 = lazy_module("cv2")

from .registry import MetricUndefined, register_metric

PERTUZ = ("Pertuz, Puig, García (2013) Analysis of focus measure operators for shape-from-focus, "
          "Pattern Recognition 46(5):1415-1432")
_REF = "definition in Pertuz et al. 2013 (appendix); tests: strict decrease under Gaussian and motion blur on " \
       "real photographs, 2x2-tiling invariance, flat-image value, dtype/channel equivalence"

# ----------------------------------------------------------------------------------------------------------
# helpers


def _corr(x: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Correlation with a small odd-sized mask, cropped to the valid region (support inside the image)."""
    k = np.asarray(kernel, dtype=np.float64)
    ry, rx = k.shape[0] // 2, k.shape[1] // 2
    y = cv2.filter2D(x, cv2.CV_64F, k, borderType=cv2.BORDER_REFLECT)
    return y[ry:y.shape[0] - ry, rx:y.shape[1] - rx]


def _sep(x: np.ndarray, kx: np.ndarray, ky: np.ndarray) -> np.ndarray:
    """Separable correlation (``kx`` along rows, ``ky`` along columns), cropped to the valid region."""
    ry, rx = len(ky) // 2, len(kx) // 2
    y = cv2.sepFilter2D(x, cv2.CV_64F, np.asarray(kx, np.float64), np.asarray(ky, np.float64),
                        borderType=cv2.BORDER_REFLECT)
    return y[ry:y.shape[0] - ry, rx:y.shape[1] - rx]


def _box_mean(x: np.ndarray, n: int) -> np.ndarray:
    """Mean of every n x n window lying inside the image (valid positions). Direct separable sums of shifted
    slices, so the rounding error is relative to the window's own values (an integral image or running sum
    would make it relative to the whole row, which ruins var/mean^2 of dark windows)."""
    h, w = x.shape
    r = x[:, 0:w - n + 1].copy()
    for j in range(1, n):
        r += x[:, j:w - n + 1 + j]
    c = r[0:h - n + 1].copy()
    for i in range(1, n):
        c += r[i:h - n + 1 + i]
    return c / (n * n)


def _local_var(x: np.ndarray, n: int) -> np.ndarray:
    m = _box_mean(x, n)
    return np.maximum(_box_mean(x * x, n) - m * m, 0.0)


def _fwd_diffs(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward differences Ix, Iy on the common (H-1) x (W-1) region."""
    ix = x[:-1, 1:] - x[:-1, :-1]
    iy = x[1:, :-1] - x[:-1, :-1]
    return ix, iy


_SOBEL = np.array([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]])


def _sobel(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d, s = np.array([-1.0, 0.0, 1.0]), np.array([1.0, 2.0, 1.0])
    return _sep(x, d, s), _sep(x, s, d)


def _gauss_deriv_masks(sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """1-D Gaussian (sum 1) and its derivative (unit response to a unit ramp), radius ceil(4 sigma)."""
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    r = max(1, int(np.ceil(4.0 * sigma)))
    t = np.arange(-r, r + 1, dtype=np.float64)
    g = np.exp(-0.5 * (t / sigma) ** 2)
    g /= g.sum()
    d = t * g
    d /= np.dot(t, d)  # correlation with d of the ramp I(x) = x gives exactly 1
    return g, d


def _gauss_grad(x: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    g, d = _gauss_deriv_masks(sigma)
    return _sep(x, d, g), _sep(x, g, d)


def _daubechies(n_moments: int) -> np.ndarray:
    """Daubechies extremal-phase scaling filter with ``n_moments`` vanishing moments (2N taps, sum sqrt 2).

    |m0(w)|^2 = cos^2N(w/2) P(sin^2(w/2)) with P(y) = sum_k C(N-1+k, k) y^k; each root y of P gives the pair
    z, 1/z of z^2 - (2 - 4y) z + 1 = 0 and the minimum-phase factor keeps the root inside the unit circle.
    """
    n = n_moments
    p_desc = [comb(n - 1 + k, k) for k in range(n)][::-1]
    zs = []
    for y in np.roots(p_desc):
        r = np.roots([1.0, -(2.0 - 4.0 * y), 1.0])
        zs.append(r[np.argmin(np.abs(r))])
    h = np.convolve(np.real(np.poly([-1.0] * n)), np.real(np.poly(zs)))
    return h / h.sum() * np.sqrt(2.0)


DB6_LO = _daubechies(6)
DB6_HI = ((-1.0) ** np.arange(len(DB6_LO))) * DB6_LO[::-1]  # quadrature mirror filter


def _analysis_1d(x: np.ndarray, f: np.ndarray, axis: int) -> np.ndarray:
    """sum_j f[j] x[2k + j] along ``axis`` for every k whose support lies inside the array."""
    n, L = x.shape[axis], len(f)
    k = (n - L) // 2 + 1
    if k < 1:
        raise MetricUndefined(f"image side {n} px is shorter than the {L}-tap wavelet filter")
    out = None
    for j in range(L):
        sl = [slice(None)] * x.ndim
        sl[axis] = slice(j, j + 2 * (k - 1) + 1, 2)
        term = f[j] * x[tuple(sl)]
        out = term if out is None else out + term
    return out


def dwt2_level1(x: np.ndarray, lo: np.ndarray = DB6_LO, hi: np.ndarray = DB6_HI):
    """One level of the separable orthonormal 2-D DWT (valid coefficients only): ``LL, LH, HL, HH``
    (first letter: filter along rows/x, second: along columns/y)."""
    rl, rh = _analysis_1d(x, lo, 1), _analysis_1d(x, hi, 1)
    return (_analysis_1d(rl, lo, 0), _analysis_1d(rl, hi, 0), _analysis_1d(rh, lo, 0),
            _analysis_1d(rh, hi, 0))


def _reg(name: str, alias: tuple[str, ...], origin: str, score_range=(0.0, None), min_size: int = 16):
    return register_metric(name, lower_better=False, score_range=score_range, input="grey", colour="srgb",
                           family="focus", aliases=alias, citation=f"{PERTUZ}; {origin}", reference=_REF,
                           min_size=min_size)


# ----------------------------------------------------------------------------------------------------------
# gradient family


@_reg("teng", ("tenengrad",), "Krotkov (1987) Focusing, IJCV 1(3)", (0.0, 32.0))
def tenengrad(x: np.ndarray) -> float:
    """Tenengrad: mean of the squared Sobel gradient magnitude, Gx^2 + Gy^2 (no threshold)."""
    gx, gy = _sobel(x)
    return float(np.mean(gx * gx + gy * gy))


@_reg("tenv", ("tenengrad_variance",), "Pech-Pacheco et al. (2000) Diatom autofocusing in brightfield "
      "microscopy: a comparative study, ICPR", (0.0, 8.0))
def tenengrad_variance(x: np.ndarray) -> float:
    """Tenengrad variance: population variance of the Sobel gradient magnitude sqrt(Gx^2 + Gy^2)."""
    gx, gy = _sobel(x)
    return float(np.var(np.sqrt(gx * gx + gy * gy)))


@_reg("bren", ("brenner",), "Brenner et al. (1976) An automated microscope for cytologic research, "
      "J Histochem Cytochem 24(1)", (0.0, 1.0))
def brenner(x: np.ndarray) -> float:
    """Brenner's gradient: mean of max(I(x+2,y) - I(x,y), I(x,y+2) - I(x,y))^2 over the (H-2) x (W-2) region
    (the signed maximum, squared, as in Pertuz et al.)."""
    dh = x[:-2, 2:] - x[:-2, :-2]
    dv = x[2:, :-2] - x[:-2, :-2]
    m = np.maximum(dh, dv)
    return float(np.mean(m * m))


@_reg("grae", ("gradient_energy",), "Subbarao, Choi, Nikzad (1993) Focusing techniques, Opt Eng 32(11)",
      (0.0, 2.0))
def gradient_energy(x: np.ndarray) -> float:
    """Energy of gradient: mean(Ix^2 + Iy^2) with forward differences."""
    ix, iy = _fwd_diffs(x)
    return float(np.mean(ix * ix + iy * iy))


@_reg("grat", ("thresholded_gradient",), "Santos et al. (1997) Evaluation of autofocus functions in molecular "
      "cytogenetic analysis, J Microsc 188(3)", (0.0, 2.0))
def thresholded_gradient(x: np.ndarray, threshold: float = 0.01) -> float:
    """Thresholded absolute gradient: mean(|Ix| [|Ix| >= T] + |Iy| [|Iy| >= T]), T = ``threshold`` (default
    0.01 on the [0, 1] scale; our choice, T = 0 reduces it to ``tv``), normalised by the pixel count."""
    ix, iy = _fwd_diffs(x)
    ax, ay = np.abs(ix), np.abs(iy)
    return float(np.mean(np.where(ax >= threshold, ax, 0.0) + np.where(ay >= threshold, ay, 0.0)))


@_reg("sfrq", ("spatial_frequency",), "Eskicioglu & Fisher (1995) Image quality measures and their "
      "performance, IEEE Trans Commun 43(12)", (0.0, float(np.sqrt(2.0))))
def spatial_frequency(x: np.ndarray) -> float:
    """Spatial frequency, per-pixel form: mean(sqrt(Ix^2 + Iy^2)) with forward differences."""
    ix, iy = _fwd_diffs(x)
    return float(np.mean(np.sqrt(ix * ix + iy * iy)))


@_reg("gder", ("gaussian_derivative",), "Geusebroek et al. (2000) Robust autofocusing in microscopy, "
      "Cytometry 39(1)")
def gaussian_derivative(x: np.ndarray, sigma: float = 1.0) -> float:
    """Gaussian derivative: mean((I*Gx)^2 + (I*Gy)^2), derivative-of-Gaussian masks with ``sigma`` (default
    1 px; our choice), radius ceil(4 sigma)."""
    gx, gy = _gauss_grad(x, sigma)
    return float(np.mean(gx * gx + gy * gy))


_SFIL_ANGLES = np.deg2rad(np.arange(0, 360, 45, dtype=np.float64))


@_reg("sfil", ("steerable_filters",), "Minhas et al. (2009) 3D shape from focus and depth map computation "
      "using steerable filters, ICIAR")
def steerable_filters(x: np.ndarray, sigma: float = 1.0) -> float:
    """Steerable filters: mean over pixels of max_theta (cos(theta) I*Gx + sin(theta) I*Gy), theta = 0, 45,
    ..., 315 deg, Gaussian-derivative basis with ``sigma`` (default 1 px; our choice)."""
    gx, gy = _gauss_grad(x, sigma)
    best = gx  # theta = 0
    for t in _SFIL_ANGLES[1:]:
        best = np.maximum(best, np.cos(t) * gx + np.sin(t) * gy)
    return float(np.mean(best))


@_reg("tv", ("total_variation",), "Rudin, Osher, Fatemi (1992) Nonlinear total variation based noise removal "
      "algorithms, Physica D 60", (0.0, 2.0))
def total_variation(x: np.ndarray) -> float:
    """Total variation (anisotropic, L1): mean(|Ix| + |Iy|) with forward differences."""
    ix, iy = _fwd_diffs(x)
    return float(np.mean(np.abs(ix) + np.abs(iy)))


# ----------------------------------------------------------------------------------------------------------
# Laplacian family

_LAP4 = np.array([[0.0, 1.0, 0.0], [1.0, -4.0, 1.0], [0.0, 1.0, 0.0]])
_D2 = np.array([-1.0, 2.0, -1.0])
_ID3 = np.array([0.0, 1.0, 0.0])
_LD1 = np.array([[0.0, 0.0, 1.0], [0.0, -2.0, 0.0], [1.0, 0.0, 0.0]]) / np.sqrt(2.0)
_LD2 = np.array([[1.0, 0.0, 0.0], [0.0, -2.0, 0.0], [0.0, 0.0, 1.0]]) / np.sqrt(2.0)


@_reg("lapv", ("laplacian_variance",), "Pech-Pacheco et al. (2000) Diatom autofocusing in brightfield "
      "microscopy: a comparative study, ICPR", (0.0, 16.0))
def laplacian_variance(x: np.ndarray, border: str = "valid") -> float:
    """Variance of the Laplacian: population variance of I*[0 1 0; 1 -4 1; 0 1 0].

    border: which pixels the variance runs over — ``"valid"`` (default, the convention of every operator here):
    those whose 3x3 support lies inside the image; ``"reflect101"``: every pixel, the image mirrored about its edge
    pixels (OpenCV's ``BORDER_REFLECT_101``), i.e. ``cv2.Laplacian(I, cv2.CV_64F).var()`` — the Unblur-SLAM
    authors' deblurring success test, which :func:`blurbench.slam.frontend.laplacian_ratio` reproduces. The two
    differ only by the one-pixel frame (≈ 2(H+W)/(HW) of the pixels)."""
    if border == "valid":
        return float(np.var(_corr(x, _LAP4)))
    if border == "reflect101":
        return float(np.var(cv2.filter2D(x, cv2.CV_64F, _LAP4, borderType=cv2.BORDER_REFLECT_101)))
    raise ValueError(f"laplacian_variance: border must be 'valid' or 'reflect101', not {border!r}")


@_reg("lapm", ("modified_laplacian",), "Nayar & Nakagawa (1994) Shape from focus, IEEE TPAMI 16(8)", (0.0, 4.0))
def modified_laplacian(x: np.ndarray) -> float:
    """Modified Laplacian: mean(|I*Lx| + |I*Ly|), Lx = [-1 2 -1], Ly = Lx' (step 1, no threshold)."""
    lx = _sep(x, _D2, _ID3)
    ly = _sep(x, _ID3, _D2)
    return float(np.mean(np.abs(lx) + np.abs(ly)))


@_reg("lapd", ("diagonal_laplacian",), "Thelen et al. (2009) Improvements in shape-from-focus for holographic "
      "reconstructions with regard to focus operators, neighborhood-size, and height value interpolation, "
      "IEEE TIP 18(1)")
def diagonal_laplacian(x: np.ndarray) -> float:
    """Diagonal Laplacian: mean(|I*Lx| + |I*Ly| + |I*Ld1| + |I*Ld2|), diagonal masks weighted 1/sqrt 2."""
    lx = _sep(x, _D2, _ID3)
    ly = _sep(x, _ID3, _D2)
    return float(np.mean(np.abs(lx) + np.abs(ly) + np.abs(_corr(x, _LD1)) + np.abs(_corr(x, _LD2))))


# ----------------------------------------------------------------------------------------------------------
# miscellaneous / statistics family

_M1 = np.array([[-1.0, 0.0, 1.0]] * 3) / 6.0
_M2 = np.array([[1.0, 0.0, 1.0]] * 3) / 5.0


@_reg("curv", ("curvature",), "Helmli & Scherer (2001) Adaptive shape from focus with an error estimation in "
      "light microscopy, ISPA")
def curvature(x: np.ndarray) -> float:
    """Image curvature: mean(|p0| + |p1| + |p2| + |p3|), the least-squares coefficients of
    f = p0 x + p1 y + p2 x^2 + p3 y^2 on each 3x3 neighbourhood (no constant term: a flat image of level c
    scores 1.2 c)."""
    p0 = _corr(x, _M1)
    p1 = _corr(x, _M1.T)
    a, b = _corr(x, _M2), _corr(x, _M2.T)
    p2 = 1.5 * a - b
    p3 = -a + 1.5 * b
    return float(np.mean(np.abs(p0) + np.abs(p1) + np.abs(p2) + np.abs(p3)))


@_reg("cont", ("image_contrast",), "Nanda & Cutler (2001) Practical calibrations for a real-time digital "
      "omnidirectional camera, CVPR technical sketch", (0.0, 8.0))
def image_contrast(x: np.ndarray) -> float:
    """Image contrast: mean over interior pixels of sum over the 8 neighbours of |I(x,y) - I(i,j)|."""
    h, w = x.shape
    c = x[1:h - 1, 1:w - 1]
    tot = np.zeros_like(c)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy or dx:
                tot += np.abs(c - x[1 + dy:h - 1 + dy, 1 + dx:w - 1 + dx])
    return float(np.mean(tot))


_HELM_EPS = 1.0 / 255.0


@_reg("helm", ("helmli_mean",), "Helmli & Scherer (2001) Adaptive shape from focus with an error estimation in "
      "light microscopy, ISPA", (1.0, None))
def helmli_mean(x: np.ndarray, window: int = 3) -> float:
    """Helmli's mean method: mean of R = max(mu, I)/min(mu, I), mu = ``window`` x ``window`` local mean
    (default 3; our choice; odd), regularised with eps = 1/255 on both sides (R = 1 on flat areas)."""
    if window < 3 or window % 2 == 0:
        raise ValueError(f"helm: window must be odd and >= 3, got {window}")
    mu = _box_mean(x, window)
    r = window // 2
    c = x[r:r + mu.shape[0], r:r + mu.shape[1]]
    return float(np.mean((np.maximum(mu, c) + _HELM_EPS) / (np.minimum(mu, c) + _HELM_EPS)))


@_reg("vola", ("vollath_f4",), "Vollath (1987) Automatic focusing by correlative methods, J Microsc 147(3)",
      (-1.0, 1.0))
def vollath_f4(x: np.ndarray) -> float:
    """Vollath's F4 autocorrelation: mean(I(x) I(x+1)) - mean(I(x) I(x+2)), averaged over the x and y
    directions (both products over the same positions, so a flat image scores exactly 0)."""
    fx = np.mean(x[:, :-2] * (x[:, 1:-1] - x[:, 2:]))
    fy = np.mean(x[:-2, :] * (x[1:-1, :] - x[2:, :]))
    return float(0.5 * (fx + fy))


@_reg("gllv", ("local_variance",), "Pech-Pacheco et al. (2000) Diatom autofocusing in brightfield microscopy: "
      "a comparative study, ICPR", (0.0, 1.0 / 64.0))
def local_variance(x: np.ndarray, window: int = 3) -> float:
    """Grey-level local variance: population variance of the ``window`` x ``window`` local (population)
    variance image (default 3; our choice)."""
    return float(np.var(_local_var(x, window)))


@_reg("acmo", ("absolute_central_moment",), "Shirvaikar (2004) An optimal measure for camera focus and "
      "exposure, SSST", (0.0, 0.5))
def absolute_central_moment(x: np.ndarray) -> float:
    """Absolute central moment sum_k |k - m| P_k of the grey-level histogram = mean(|I - mean(I)|)."""
    return float(np.mean(np.abs(x - x.mean())))


# ----------------------------------------------------------------------------------------------------------
# DCT and wavelet families


_DCTE_EPS = 1.0 / 255.0


@_reg("dcte", ("dct_energy_ratio",), "Shen & Chen (2006) Robust focus measure for low-contrast images, ICCE",
      (0.0, 63.0))
def dct_energy_ratio(x: np.ndarray, block: int = 8) -> float:
    """DCT energy ratio AC/DC of every ``block`` x ``block`` window (default 8, as in the paper), averaged over
    window positions; = var/mean^2 of the window by Parseval (orthonormal DCT-II), with the DC energy
    regularised by one 8-bit grey level: var/(mean^2 + eps^2), eps = 1/255 (a flat window, black included,
    scores 0)."""
    m = _box_mean(x, block)
    v = np.maximum(_box_mean(x * x, block) - m * m, 0.0)
    return float(np.mean(v / (m * m + _DCTE_EPS * _DCTE_EPS)))


@_reg("wavs", ("wavelet_sum",), "Yang & Nelson (2003) Wavelet-based autofocusing and unsupervised "
      "segmentation of microscopic images, IROS")
def wavelet_sum(x: np.ndarray) -> float:
    """Sum of wavelet coefficients: mean over coefficient positions of |LH| + |HL| + |HH| (one-level db6)."""
    _, lh, hl, hh = dwt2_level1(x)
    return float(np.mean(np.abs(lh) + np.abs(hl) + np.abs(hh)))


@_reg("wavr", ("wavelet_ratio",), "Xie, Rong, Sun (2006) Wavelet-based focus measure and 3-D surface "
      "reconstruction method for microscopy images, IROS")
def wavelet_ratio(x: np.ndarray) -> float:
    """Ratio of wavelet coefficients: sum(LH^2 + HL^2 + HH^2) / sum(LL^2) (one-level db6)."""
    ll, lh, hl, hh = dwt2_level1(x)
    low = float(np.sum(ll * ll))
    if not low > 0.0:
        raise MetricUndefined("wavr is undefined for an all-black image (no low-frequency energy)")
    return float(np.sum(lh * lh) + np.sum(hl * hl) + np.sum(hh * hh)) / low


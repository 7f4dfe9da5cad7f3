"""Edge-width, perceptual-blur and spectral sharpness metrics.

Every function receives the prepared grey image ``x`` (``[H, W] float64`` in [0, 1], MATLAB ``rgb2gray`` luma of
the sRGB image, see :mod:`.registry`) and works on ``I = 255 x`` where the method is defined on 8-bit values.

``marziliano`` — Marziliano, Dufaux, Winkler, Ebrahimi, "A no-reference perceptual blur metric", ICIP 2002.
    Vertical edges are found with the Sobel operator (MATLAB ``edge(I, 'sobel', 'vertical')`` convention: horizontal
    derivative ``g = I * [1 0 -1; 2 0 -2; 1 0 -1] / 8``, cut-off ``g^2 > 4 mean(g^2)``, thinned to horizontal local
    maxima of ``g^2``). For each edge pixel ``(r, c)`` the row profile ``I[r, :]`` is followed from ``c`` in both
    directions to the nearest local extrema: for a rising edge (``g > 0``) the local minimum on the left and the
    local maximum on the right (mirrored for a falling edge). The edge width is the distance between the two
    extrema, ``w = c_max - c_min`` (pixels); pixels where the profile is flat on both sides (``w = 0``) are not
    counted. Score = mean width over all edge pixels (lower = sharper).

``jnb`` — Ferzli & Karam, "A no-reference objective image sharpness metric based on the notion of just noticeable
    blur (JNB)", IEEE TIP 18(4) 2009. The image is divided into 64x64 blocks (incomplete border blocks are dropped);
    a block is an edge block when more than 0.2 % of its pixels are Sobel edge pixels. In an edge block with contrast
    ``C = floor(max I - min I)`` each edge ``e_i`` has width ``w(e_i)`` and just-noticeable width ``w_JNB = 5`` if
    ``C <= 50`` else ``3``. Block distortion ``D_b = (sum_i |w(e_i) / w_JNB|^beta)^(1/beta)``, ``beta = 3.6``;
    Minkowski pooling over blocks ``D = (sum_b |D_b|^beta)^(1/beta)``; the sharpness metric of the paper is
    ``S = L / D`` with ``L`` the number of processed (edge) blocks (higher = sharper). The edge detector and the
    edge widths are those of ``cpbd`` below (same laboratory, same definitions).

``cpbd`` — Narvekar & Karam, "A no-reference image blur metric based on the cumulative probability of blur detection
    (CPBD)", IEEE TIP 20(9) 2011. Canny edges classify the 64x64 blocks (edge block: > 0.2 % Canny pixels); the
    widths of the Sobel edges inside edge blocks are measured and each edge gets the probability of blur detection
    ``P_blur = 1 - exp(-|w / w_JNB(C)|^beta)``, ``beta = 3.6``, ``w_JNB`` as in JNB. CPBD = P(P_blur <= P_JNB) with
    ``P_JNB = 63 %``: the fraction of edges whose ``P_blur`` rounded to a whole percent is <= 63 (higher = sharper,
    in [0, 1]). Conventions follow the ``cpbd`` Python package (python-cpbd, the reference these tests compare
    with): Canny is ``skimage.feature.canny`` with its defaults (sigma 1, hysteresis thresholds 0.1 / 0.2 in the units
    of ``I``); Sobel edges are the horizontal derivative with kernel ``[1 0 -1; 2 0 -2; 1 0 -1] / 8`` (reflect
    borders), kept where ``g^2 > 2 sqrt(mean(g^2))`` and thinned to pixels that are strict maxima of ``g^2`` either
    horizontally or vertically (that package's port of Octave's ``edge``; MATLAB's own cut-off would be
    ``4 mean(g^2)``); the gradient direction is ``atan2(dI/dy, dI/dx)`` of the central-difference gradient, quantised
    to multiples of 45 degrees (0 where ``dI/dx = 0``), and only edges quantised to 0 or +-180 degrees are measured.
    Width of such an edge at column ``c``: ``w = w_left + w_right``, where ``w_left = 1 + n_left`` and ``n_left`` is the
    number of consecutive monotone steps of the row profile (decreasing leftwards for a rising edge) starting between
    ``c - 1`` and ``c - 2`` (at most 100), and likewise to the right from ``c + 1``. Edges in the first/last row or
    column are not measured.

``blur_effect`` (alias ``crete_roffet``) — Crete-Roffet, Dolmiere, Ladret, Nicolas, "The blur effect: perception
    and estimation with a new no-reference perceptual blur metric", SPIE 6492, 2007. The image is re-blurred with a
    1 x h averaging filter along each axis, ``B = uniform(I, h)``; with neighbour differences ``D_I = |d I|`` and
    ``D_B = |d B|`` along that axis, ``V = max(0, D_I - D_B)``, ``b = (sum D_I - sum V) / sum D_I``; the score is the
    maximum of ``b`` over the two axes (0 = sharp, 1 = blurred; lower = sharper). Conventions follow
    ``skimage.measure.blur_effect`` (the reference the tests compare with): ``h = 11`` (the paper uses 9; pass
    ``h_size=9`` to get it), the difference ``d`` is the Sobel derivative ``[1 0 -1]`` along the axis smoothed by
    ``[1 2 1] / 4`` across it, reflect borders, both ``D`` clipped below at machine epsilon, sums over ``[2 : -1]`` in
    every axis. A constant image scores 1 (maximal blur), as in scikit-image.

``s3`` — Vu, Phan, Chandler, "S3: A spectral and spatial measure of local perceived sharpness in natural images",
    IEEE TIP 21(3) 2012. Spectral map: 32x32 blocks with 24 px overlap (stride 8); each block is windowed with a
    (MATLAB ``hanning``) Hann window, its magnitude spectrum ``|X(f, theta)|`` is averaged over 360 orientations
    (bilinear interpolation) at radii ``f = 1 .. 16``, and the slope ``alpha`` of ``log z(f) = -alpha log f + c`` is
    fitted; ``S1 = 1 - 1 / (1 + exp(tau1 (alpha - tau2)))``, ``tau1 = -3``, ``tau2 = 2``. Blocks whose luminance
    ``L = (0.7656 + 0.0364 I)^2.2`` spans 5 or less (flat regions) get ``S1 = 0``. Spatial map: for every 2x2
    neighbourhood ``v = (1/255) sum |x_i - x_j|`` over its 6 pixel pairs; ``S2`` of an 8x8 block is ``max v / 4``.
    ``S3 = S1^a S2^(1-a)``, ``a = 1/2``. Sampling: the map is one value per 8x8 cell, the cell centred in each 32x32
    spectral block (so both maps share the stride-8 grid and every cell has equal weight). Score = mean of the largest
    1 % of the S3 map (at least one cell) (higher = sharper).

``spectral_slope`` — the exponent of the radially averaged amplitude spectrum ``|F(f)| ~ f^(-alpha)`` (Field,
    "Relations between the statistics of natural images and the response properties of cortical cells", JOSA A 4,
    1987: ``alpha ~ 1`` for natural scenes; used as a blur cue by Liu, Li, Jia, "Image partial blur detection and
    classification", CVPR 2008). The mean-removed image ``I`` is windowed with a 2-D Hann window, ``|FFT|`` is averaged
    in 24 logarithmically spaced rings of radial frequency ``f = sqrt((k/W)^2 + (l/H)^2)`` (cycles / pixel) over
    ``0.02 <= f <= 0.25`` and ``log10 |F|`` is fitted against ``log10 f`` by least squares. The score is the fitted
    slope ``-alpha`` (negative; blur removes high frequencies and makes it steeper, i.e. more negative), so higher =
    sharper.

``fm_demasilamani`` (alias ``frequency_measure``) — De & Masilamani, "Image sharpness measure for blurred images in
    frequency domain", Procedia Engineering 64, 2013: ``F = fftshift(fft2(I))``, ``A = |F|``, ``T = max(A) / 1000``;
    ``FM = #{A > T} / (M N)`` (higher = sharper, in (0, 1]).
"""

from __future__ import annotations

import functools

import numpy as np

from ..lazy import lazy_module
from .registry import MetricUndefined, register_metric

ndi = lazy_module("scipy.ndimage")
sparse = lazy_module("scipy.sparse")

# ---------------------------------------------------------------------------------------------------------------
# shared edge machinery (JNB / CPBD)

_BLOCK = 64            # JNB / CPBD block side (px)
_EDGE_FRACTION = 0.002  # edge block: more than 0.2 % edge pixels
_BETA = 3.6            # psychometric slope of the probability of blur detection
_P_JNB = 63            # CPBD: P_blur (whole percent) at the just-noticeable blur
_MAX_RUN = 100         # the reference follows a profile at most 100 steps per side

_SOBEL_X = np.array([[1.0, 0.0, -1.0], [2.0, 0.0, -2.0], [1.0, 0.0, -1.0]]) / 8.0


def _run_left(mask: np.ndarray) -> np.ndarray:
    """For each element, the number of consecutive True values ending there, scanning each row leftwards."""
    n = mask.shape[1]
    idx = np.broadcast_to(np.arange(n), mask.shape)
    last_false = np.maximum.accumulate(np.where(mask, -1, idx), axis=1)
    return idx - last_false


def _run_right(mask: np.ndarray) -> np.ndarray:
    """For each element, the number of consecutive True values starting there, scanning each row rightwards."""
    return _run_left(mask[:, ::-1])[:, ::-1]


def _sobel_vertical_edges_reference(img: np.ndarray) -> np.ndarray:
    """Thinned vertical Sobel edges with the cpbd-package conventions (see the module docstring)."""
    s2 = ndi.convolve(img, _SOBEL_X, mode="reflect") ** 2
    s2[s2 <= 2.0 * np.sqrt(np.mean(s2))] = 0.0
    pad = np.pad(s2, 1)  # zero border
    c = pad[1:-1, 1:-1]
    horiz = (c > pad[1:-1, :-2]) & (c > pad[1:-1, 2:])
    vert = (c > pad[:-2, 1:-1]) & (c > pad[2:, 1:-1])
    return horiz | vert


def _edge_widths_reference(img: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Edge widths (0 where no measured edge) with the cpbd-package conventions (see the module docstring)."""
    h, w = img.shape
    widths = np.zeros((h, w))
    if h < 3 or w < 4:
        return widths
    gy, gx = np.gradient(img)
    with np.errstate(invalid="ignore", divide="ignore"):
        angle = np.where(gx != 0, np.degrees(np.arctan2(gy, gx)), 0.0)
    q = np.rint(angle / 45.0)
    d = np.diff(img, axis=1)  # d[:, j] = I[:, j + 1] - I[:, j], shape (h, w - 1)
    zero = np.zeros((h, 1), dtype=np.int64)
    # left runs end at column c - 2 (index into d), right runs start at column c + 1
    rise_l = np.minimum(np.hstack([zero, zero, _run_left(d > 0)[:, :-1]]), _MAX_RUN)     # index c -> run at d[c-2]
    fall_l = np.minimum(np.hstack([zero, zero, _run_left(d < 0)[:, :-1]]), _MAX_RUN)
    rise_r = np.minimum(np.hstack([_run_right(d > 0)[:, 1:], zero, zero]), _MAX_RUN)    # index c -> run at d[c+1]
    fall_r = np.minimum(np.hstack([_run_right(d < 0)[:, 1:], zero, zero]), _MAX_RUN)
    inner = np.zeros((h, w), dtype=bool)
    inner[1:-1, 1:-1] = True
    e = edges & inner
    rising = e & (q == 0)
    falling = e & (np.abs(q) == 4)
    widths[rising] = (rise_l[rising] + 1) + (rise_r[rising] + 1)
    widths[falling] = (fall_l[falling] + 1) + (fall_r[falling] + 1)
    return widths


def _blocks(a: np.ndarray, op) -> np.ndarray:
    """Reduce every complete 64x64 block of ``a`` with ``op`` (a numpy reduction taking ``axis``)."""
    nby, nbx = a.shape[0] // _BLOCK, a.shape[1] // _BLOCK
    t = a[:nby * _BLOCK, :nbx * _BLOCK].reshape(nby, _BLOCK, nbx, _BLOCK)
    return op(t, axis=(1, 3))


def _block_jnb_width(img: np.ndarray) -> np.ndarray:
    """Just-noticeable width per complete block: 5 for contrast <= 50, else 3 (contrast = floor(max - min))."""
    contrast = np.floor(_blocks(img, np.max) - _blocks(img, np.min))
    return np.where(contrast <= 50, 5.0, 3.0)


def _edge_block_widths(img: np.ndarray, block_edges: np.ndarray, widths: np.ndarray, what: str):
    """(widths / w_JNB of all measured edges in edge blocks, number of edge blocks)."""
    h, w = img.shape
    nby, nbx = h // _BLOCK, w // _BLOCK
    if nby == 0 or nbx == 0:
        raise MetricUndefined(f"{what} needs at least one complete {_BLOCK}x{_BLOCK} block, got a {w}x{h} image")
    is_edge_block = _blocks(block_edges.astype(np.int64), np.sum) > _BLOCK * _BLOCK * _EDGE_FRACTION
    n_blocks = int(is_edge_block.sum())
    if n_blocks == 0:
        raise MetricUndefined(f"{what} is undefined: no {_BLOCK}x{_BLOCK} edge block (more than "
                              f"{100 * _EDGE_FRACTION:.1f} % edge pixels) in the image")
    wjnb = _block_jnb_width(img)
    wc = widths[:nby * _BLOCK, :nbx * _BLOCK]
    rr, cc = np.nonzero(wc)
    by, bx = rr // _BLOCK, cc // _BLOCK
    keep = is_edge_block[by, bx]
    ratio = wc[rr[keep], cc[keep]] / wjnb[by[keep], bx[keep]]
    return ratio, n_blocks


def _cpbd(x: np.ndarray) -> float:
    from skimage.feature import canny

    img = 255.0 * x
    ratio, _ = _edge_block_widths(img, canny(img), _edge_widths_reference(img, _sobel_vertical_edges_reference(img)),
                                  "CPBD")
    if ratio.size == 0:
        raise MetricUndefined("CPBD is undefined: no measurable (horizontal-gradient) edges in the edge blocks")
    p_blur = 1.0 - np.exp(-np.abs(ratio) ** _BETA)
    return float(np.mean(np.rint(100.0 * p_blur) <= _P_JNB))


def _jnb(x: np.ndarray) -> float:
    img = 255.0 * x
    edges = _sobel_vertical_edges_reference(img)
    ratio, n_blocks = _edge_block_widths(img, edges, _edge_widths_reference(img, edges), "JNB")
    if ratio.size == 0:
        raise MetricUndefined("JNB is undefined: no measurable (horizontal-gradient) edges in the edge blocks")
    # D_b pooled over blocks with the same exponent = Minkowski sum over all edges of the edge blocks
    d = np.sum(np.abs(ratio) ** _BETA) ** (1.0 / _BETA)
    return float(n_blocks / d)


# ---------------------------------------------------------------------------------------------------------------
# Marziliano et al. 2002

def _marziliano(x: np.ndarray) -> float:
    img = 255.0 * x
    h, w = img.shape
    g = ndi.correlate(img, -_SOBEL_X, mode="reflect")  # positive where intensity rises to the right
    b = g * g
    cutoff = 4.0 * np.mean(b)
    e = np.zeros((h, w), dtype=bool)
    c = b[:, 1:-1]
    e[:, 1:-1] = (c > cutoff) & (c > b[:, :-2]) & (c >= b[:, 2:])
    if not e.any():
        raise MetricUndefined("Marziliano edge width is undefined: no vertical Sobel edges in the image")
    d = np.diff(img, axis=1)  # d[:, j] = I[j + 1] - I[j]
    zero = np.zeros((h, 1), dtype=np.int64)
    # runs of monotone steps ending at step c-1 (between c-1 and c) / starting at step c (between c and c+1)
    left_rise = np.hstack([zero, _run_left(d > 0)])    # index c -> run ending at d[c-1]
    left_fall = np.hstack([zero, _run_left(d < 0)])
    right_rise = np.hstack([_run_right(d > 0), zero])  # index c -> run starting at d[c]
    right_fall = np.hstack([_run_right(d < 0), zero])
    rise = e & (g > 0)
    fall = e & (g < 0)
    widths = np.concatenate([left_rise[rise] + right_rise[rise], left_fall[fall] + right_fall[fall]])
    widths = widths[widths > 0]
    if widths.size == 0:
        raise MetricUndefined("Marziliano edge width is undefined: no edge with a monotone row profile")
    return float(widths.mean())


# ---------------------------------------------------------------------------------------------------------------
# Crete-Roffet et al. 2007 (scikit-image conventions)

_EPS = np.spacing(np.float64(1.0))


def _blur_effect(x: np.ndarray, h_size: int = 11) -> float:
    img = np.asarray(x, dtype=np.float64)
    inner = (slice(2, img.shape[0] - 1), slice(2, img.shape[1] - 1))
    smooth = np.array([1.0, 2.0, 1.0]) / 4.0
    deriv = np.array([1.0, 0.0, -1.0])
    scores = []
    for ax in (0, 1):
        blurred = ndi.uniform_filter1d(img, h_size, axis=ax, mode="reflect")
        k = np.outer(deriv, smooth) if ax == 0 else np.outer(smooth, deriv)
        d_sharp = np.maximum(_EPS, np.abs(ndi.convolve(img, k, mode="reflect")))
        d_blur = np.maximum(_EPS, np.abs(ndi.convolve(blurred, k, mode="reflect")))
        v = np.maximum(0.0, d_sharp - d_blur)
        m1 = np.sum(d_sharp[inner])
        m2 = np.sum(v[inner])
        scores.append(abs(m1 - m2) / m1)
    return float(max(scores))


# ---------------------------------------------------------------------------------------------------------------
# S3 (Vu, Phan, Chandler 2012)

_S3_M = 32        # spectral block side
_S3_STRIDE = 8    # 24 px overlap
_S3_CELL = 8      # spatial block side (one S3 map cell)
_S3_TAU1, _S3_TAU2 = -3.0, 2.0
_S3_LUM_RANGE = 5.0
_S3_TOP = 0.01


def _polar_average_matrix(m: int) -> np.ndarray:
    """``[m/2, m*m]`` matrix: row r-1 averages the ``m x m`` magnitude spectrum (unshifted, DC at index 0, indices
    periodic) over 360 orientations 1 degree apart at radius r, with bilinear interpolation."""
    radii = np.arange(1, m // 2 + 1, dtype=np.float64)
    theta = np.deg2rad(np.arange(360.0))
    px = radii[:, None] * np.cos(theta)[None, :]
    py = radii[:, None] * np.sin(theta)[None, :]
    x0, y0 = np.floor(px), np.floor(py)
    fx, fy = px - x0, py - y0
    out = np.zeros((m // 2, m * m))
    rows = np.broadcast_to(np.arange(m // 2)[:, None], px.shape)
    for dx, dy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        xi = (x0.astype(np.int64) + dx) % m
        yi = (y0.astype(np.int64) + dy) % m
        np.add.at(out, (rows, yi * m + xi), wgt / 360.0)
    return out


# sparse (each radius touches ~2 pi r * 4 spectrum samples): single-threaded, no BLAS oversubscription
@functools.cache
def _s3_polar():
    """The sparse polar-averaging matrix of S3's spectrum (built on first use)."""
    return sparse.csr_matrix(_polar_average_matrix(_S3_M))


_S3_LOGF = np.log(np.arange(1, _S3_M // 2 + 1) / _S3_M)
_S3_WINDOW = np.outer(*(2 * [0.5 * (1.0 - np.cos(2.0 * np.pi * np.arange(1, _S3_M + 1) / (_S3_M + 1)))]))


def _s3_spectral(img: np.ndarray) -> np.ndarray:
    """S1 per 32x32 block on the stride-8 grid."""
    from numpy.lib.stride_tricks import sliding_window_view

    m, s = _S3_M, _S3_STRIDE
    blocks = sliding_window_view(img, (m, m))[::s, ::s]          # (ny, nx, m, m) view
    ny, nx = blocks.shape[:2]
    lum = (0.7656 + 0.0364 * img) ** 2.2
    lum_blocks = sliding_window_view(lum, (m, m))[::s, ::s]
    lum_range = lum_blocks.max(axis=(2, 3)) - lum_blocks.min(axis=(2, 3))
    s1 = np.zeros((ny, nx))
    xc = _S3_LOGF - _S3_LOGF.mean()
    for i in range(ny):  # one block row at a time keeps memory small
        active = lum_range[i] > _S3_LUM_RANGE
        if not active.any():
            continue
        b = blocks[i][active] * _S3_WINDOW
        mag = np.abs(np.fft.fft2(b)).reshape(b.shape[0], m * m)
        z = np.asarray(_s3_polar() @ mag.T).T
        logz = np.log(np.maximum(z, 1e-300))
        slope = ((logz - logz.mean(axis=1, keepdims=True)) @ xc) / np.sum(xc * xc)
        alpha = -slope
        s1[i, active] = 1.0 - 1.0 / (1.0 + np.exp(_S3_TAU1 * (alpha - _S3_TAU2)))
    return s1


def _s3_spatial(img: np.ndarray, ny: int, nx: int) -> np.ndarray:
    """S2 per 8x8 cell centred in each spectral block."""
    a, b = img[:-1, :-1], img[:-1, 1:]
    c, d = img[1:, :-1], img[1:, 1:]
    tv = (np.abs(a - b) + np.abs(a - c) + np.abs(a - d) + np.abs(b - c) + np.abs(b - d) + np.abs(c - d)) / 255.0
    off = (_S3_M - _S3_CELL) // 2
    k = _S3_CELL - 1  # 2x2 windows inside an 8x8 cell: 7x7 top-left corners
    # max of tv over every kxk window, then sample at the cell origins
    mx = ndi.maximum_filter(tv, size=k, origin=-(k // 2), mode="nearest")
    rows = off + _S3_STRIDE * np.arange(ny)
    cols = off + _S3_STRIDE * np.arange(nx)
    return mx[np.ix_(rows, cols)] / 4.0


def s3_map(x: np.ndarray) -> np.ndarray:
    """The S3 sharpness map (one value per 8x8 cell on the stride-8 grid; see the module docstring)."""
    img = 255.0 * np.asarray(x, dtype=np.float64)
    if min(img.shape) < _S3_M:
        raise MetricUndefined(f"S3 needs images of at least {_S3_M} px per side, got {img.shape[1]}x{img.shape[0]}")
    s1 = _s3_spectral(img)
    s2 = _s3_spatial(img, *s1.shape)
    return np.sqrt(s1) * np.sqrt(s2)


def _s3(x: np.ndarray) -> float:
    v = np.sort(s3_map(x).ravel())[::-1]
    n = max(1, int(np.floor(_S3_TOP * v.size)))
    return float(v[:n].mean())


# ---------------------------------------------------------------------------------------------------------------
# spectral slope (Field 1987)

_SLOPE_BAND = (0.02, 0.25)  # cycles / pixel
_SLOPE_RINGS = 24


def _spectral_slope(x: np.ndarray) -> float:
    img = 255.0 * np.asarray(x, dtype=np.float64)
    h, w = img.shape
    if np.ptp(img) == 0:
        raise MetricUndefined("spectral slope is undefined for a constant image (no non-DC spectrum)")
    win = np.outer(np.hanning(h), np.hanning(w))
    amp = np.abs(np.fft.rfft2((img - img.mean()) * win))
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    lo, hi = _SLOPE_BAND
    edges = np.logspace(np.log10(lo), np.log10(hi), _SLOPE_RINGS + 1)
    ring = np.digitize(f.ravel(), edges) - 1
    ok = (ring >= 0) & (ring < _SLOPE_RINGS)
    ring, a, lf = ring[ok], amp.ravel()[ok], np.log10(f.ravel()[ok])
    count = np.bincount(ring, minlength=_SLOPE_RINGS)
    filled = count > 0
    if filled.sum() < 3:
        raise MetricUndefined(f"spectral slope needs a larger image: fewer than 3 frequency rings in "
                              f"{lo}..{hi} cycles/px for {w}x{h}")
    mean_amp = np.bincount(ring, weights=a, minlength=_SLOPE_RINGS)[filled] / count[filled]
    mean_lf = np.bincount(ring, weights=lf, minlength=_SLOPE_RINGS)[filled] / count[filled]
    if np.any(mean_amp <= 0):
        raise MetricUndefined("spectral slope is undefined: zero amplitude in the fitted band")
    slope, _ = np.polyfit(mean_lf, np.log10(mean_amp), 1)
    return float(slope)


# ---------------------------------------------------------------------------------------------------------------
# De & Masilamani 2013

def _fm(x: np.ndarray) -> float:
    a = np.abs(np.fft.fftshift(np.fft.fft2(255.0 * np.asarray(x, dtype=np.float64))))
    amax = a.max()
    if amax == 0:
        raise MetricUndefined("frequency-domain measure is undefined for an all-black image (zero spectrum)")
    return float(np.count_nonzero(a > amax / 1000.0) / a.size)


# ---------------------------------------------------------------------------------------------------------------
# registration

register_metric(
    "marziliano", lower_better=True, score_range=(0.0, None), input="grey", colour="srgb", family="sharpness",
    citation="P. Marziliano, F. Dufaux, S. Winkler, T. Ebrahimi, 'A no-reference perceptual blur metric', "
             "ICIP 2002",
    reference="property: mean vertical-edge width grows with Gaussian/motion blur (no reference package)",
    min_size=16)(_marziliano)

register_metric(
    "jnb", lower_better=False, score_range=(0.0, None), input="grey", colour="srgb", family="sharpness",
    citation="R. Ferzli, L. J. Karam, 'A no-reference objective image sharpness metric based on the notion of just "
             "noticeable blur (JNB)', IEEE TIP 18(4), 2009",
    reference="property: S = L/D decreases with blur; edge widths shared with cpbd (checked against python-cpbd)",
    min_size=_BLOCK)(_jnb)

register_metric(
    "cpbd", lower_better=False, score_range=(0.0, 1.0), input="grey", colour="srgb", family="sharpness",
    citation="N. D. Narvekar, L. J. Karam, 'A no-reference image blur metric based on the cumulative probability "
             "of blur detection (CPBD)', IEEE TIP 20(9), 2011",
    reference="cpbd (PyPI cpbd-py312 / python-cpbd) compute()", min_size=_BLOCK)(_cpbd)

register_metric(
    "blur_effect", lower_better=True, score_range=(0.0, 1.0), input="grey", colour="srgb", family="sharpness",
    citation="F. Crete-Roffet, T. Dolmiere, P. Ladret, M. Nicolas, 'The blur effect: perception and estimation "
             "with a new no-reference perceptual blur metric', SPIE 6492, 2007",
    reference="skimage.measure.blur_effect (h_size=11)", min_size=16, aliases=("crete_roffet",))(_blur_effect)

register_metric(
    "s3", lower_better=False, score_range=(0.0, 1.0), input="grey", colour="srgb", family="sharpness",
    citation="C. T. Vu, T. D. Phan, D. M. Chandler, 'S3: A spectral and spatial measure of local perceived "
             "sharpness in natural images', IEEE TIP 21(3), 2012",
    reference="property: decreases with Gaussian/motion blur (no reference package)", min_size=_S3_M)(_s3)

register_metric(
    "spectral_slope", lower_better=False, score_range=(None, None), input="grey", colour="srgb",
    family="sharpness",
    citation="D. J. Field, 'Relations between the statistics of natural images and the response properties of "
             "cortical cells', JOSA A 4(12), 1987; R. Liu, Z. Li, J. Jia, 'Image partial blur detection and "
             "classification', CVPR 2008",
    reference="property: a synthetic f^-alpha image returns -alpha; slope decreases with blur", min_size=32)(
    _spectral_slope)

register_metric(
    "fm_demasilamani", lower_better=False, score_range=(0.0, 1.0), input="grey", colour="srgb", family="sharpness",
    citation="K. De, V. Masilamani, 'Image sharpness measure for blurred images in frequency domain', Procedia "
             "Engineering 64, 2013",
    reference="property: fraction of |FFT| above max/1000; decreases with blur", min_size=16,
    aliases=("frequency_measure",))(_fm)

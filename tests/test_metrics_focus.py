"""Focus measure operators (``blurbench.metrics.focus``, Pertuz et al. 2013, plus total variation).

Properties checked for every metric of the ``focus`` family: strict decrease under Gaussian and horizontal
motion blur on real photographs shipped with scikit-image; size independence (per-pixel mean) under 2x2
tiling; the value the definition gives on a flat image; the same score for uint8 / uint16 / float, RGB /
RGBA inputs of one picture. A few operators are also checked against an independent computation (OpenCV,
an explicit DCT, the published db6 filter).

Timings are not a test; ``python tests/test_metrics_focus.py`` prints them for a 640x480 image.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
import scipy.fft

from blurbench.metrics import MetricUndefined, create_metric, list_metrics, prepare, resolve
from blurbench.metrics import focus

skdata = pytest.importorskip("skimage.data")

FOCUS = [s.name for s in list_metrics("focus")]
PHOTOS = ("camera", "astronaut", "coffee", "chelsea", "brick")
SIGMAS = (0.5, 1.0, 2.0, 4.0)
MOTION = (3, 7, 15)

# the value the definition gives on a flat image of level c (default 0); "undefined" on black
FLAT_VALUE = {"helm": lambda c: 1.0, "curv": lambda c: 1.2 * c}
UNDEFINED_ON_BLACK = {"wavr"}


def test_family_is_complete():
    expected = {"teng", "tenv", "lapv", "lapm", "lapd", "bren", "grae", "grat", "sfrq", "gder", "sfil", "curv",
                "cont", "helm", "vola", "gllv", "acmo", "dcte", "wavs", "wavr", "tv"}
    assert expected <= set(FOCUS)
    assert len(FOCUS) >= 21
    for name in FOCUS:
        spec = resolve(name)
        assert spec.family == "focus" and spec.input == "grey" and spec.lower_better is False
        assert spec.aliases, f"{name} has no descriptive alias"
        for a in spec.aliases:
            assert resolve(a) is spec
        assert "Pertuz" in spec.citation or name == "tv"


def test_alias_tenengrad():
    img = skdata.camera()
    assert create_metric("tenengrad").name == "teng"
    assert create_metric("Tenengrad")(img) == create_metric("teng")(img)


# ----------------------------------------------------------------------------------------------------------
# blur monotonicity on real photographs


def _gauss(x: np.ndarray, s: float) -> np.ndarray:
    return cv2.GaussianBlur(x, (0, 0), s, borderType=cv2.BORDER_REFLECT)


def _motion(x: np.ndarray, n: int) -> np.ndarray:
    return cv2.filter2D(x, -1, np.full((1, n), 1.0 / n), borderType=cv2.BORDER_REFLECT)


@pytest.fixture(scope="module")
def blur_stacks() -> dict[str, tuple[list[np.ndarray], list[np.ndarray]]]:
    """photo -> (Gaussian stack [sharp, sigma 0.5, 1, 2, 4], motion stack [sharp, 3, 7, 15 px]), grey float."""
    out = {}
    for name in PHOTOS:
        x = prepare(getattr(skdata, name)(), "grey", "srgb")
        out[name] = ([x] + [_gauss(x, s) for s in SIGMAS], [x] + [_motion(x, n) for n in MOTION])
    return out


@pytest.mark.parametrize("name", FOCUS)
def test_strictly_decreasing_under_blur(name, blur_stacks):
    m = create_metric(name)
    bad = []
    for photo, (gstack, mstack) in blur_stacks.items():
        g = [m(x) for x in gstack]
        if not all(a > b for a, b in zip(g, g[1:])):
            bad.append(f"{photo} Gaussian sigma 0,{','.join(map(str, SIGMAS))}: {g}")
        v = [m(x) for x in mstack]
        if not all(a > b for a, b in zip(v, v[1:])):
            bad.append(f"{photo} motion 0,{','.join(map(str, MOTION))} px: {v}")
    assert not bad, f"{name} is not strictly decreasing:\n" + "\n".join(bad)


# ----------------------------------------------------------------------------------------------------------
# size independence


def _seamless(x: np.ndarray) -> np.ndarray:
    """A periodic image made from a photo by mirroring it into a 2x2 block (no seam when tiled)."""
    return np.block([[x, x[:, ::-1]], [x[::-1], x[::-1, ::-1]]])


@pytest.fixture(scope="module")
def periodic_photos() -> dict[str, np.ndarray]:
    out = {}
    for name in PHOTOS:
        x = prepare(getattr(skdata, name)(), "grey", "srgb")
        x = cv2.resize(x, (x.shape[1] // 2, x.shape[0] // 2), interpolation=cv2.INTER_AREA)
        out[name] = _seamless(x)
    return out


@pytest.mark.parametrize("name", FOCUS)
def test_tiling_invariance(name, periodic_photos):
    """Score of an image and of its 2x2-tiled copy agree within 5 % (per-pixel mean, not a sum).

    The base image is made periodic first (mirrored photo): tiling a non-periodic photo as it is adds real
    step edges at the seams, which every focus operator rightly counts (up to +58 % for gllv on chelsea)."""
    m = create_metric(name)
    for photo, p in periodic_photos.items():
        a, b = m(p), m(np.tile(p, (2, 2)))
        assert b == pytest.approx(a, rel=0.05), f"{name} on {photo}: {a} vs tiled {b}"


# ----------------------------------------------------------------------------------------------------------
# flat images


@pytest.mark.parametrize("name", FOCUS)
@pytest.mark.parametrize("level", [0.0, 0.5, 1.0])
def test_flat_image(name, level):
    m = create_metric(name)
    img = np.full((64, 80), level)
    if level == 0.0 and name in UNDEFINED_ON_BLACK:
        with pytest.raises(MetricUndefined):
            m(img)
        return
    want = FLAT_VALUE.get(name, lambda c: 0.0)(level)
    assert m(img) == pytest.approx(want, abs=1e-12)
    # the same through uint8 RGB
    u = np.full((64, 80, 3), round(255 * level), np.uint8)
    want8 = FLAT_VALUE.get(name, lambda c: 0.0)(prepare(u, "grey", "srgb")[0, 0])
    assert m(u) == pytest.approx(want8, abs=1e-12)


# ----------------------------------------------------------------------------------------------------------
# input types


@pytest.fixture(scope="module")
def rgb8() -> np.ndarray:
    return np.ascontiguousarray(skdata.astronaut()[100:260, 150:350])


@pytest.mark.parametrize("name", FOCUS)
def test_dtype_and_channels(name, rgb8):
    m = create_metric(name)
    ref = m(rgb8)
    rng = np.random.default_rng(1)
    rgba = np.dstack([rgb8, rng.integers(0, 256, rgb8.shape[:2], dtype=np.uint8)])
    variants = {
        "RGBA uint8": rgba,
        "RGB uint16": rgb8.astype(np.uint16) * 257,
        "RGBA uint16": rgba.astype(np.uint16) * 257,
        "RGB float64": rgb8 / 255.0,
        "RGBA float64": rgba / 255.0,
        "RGB float32": (rgb8 / 255.0).astype(np.float32),  # ~1e-7 relative rounding per pixel
    }
    for what, img in variants.items():
        assert m(img) == pytest.approx(ref, rel=1e-6, abs=1e-15), f"{name}: {what}"
    # grey input is used as it is
    g = prepare(rgb8, "grey", "srgb")
    assert m(g) == pytest.approx(ref, rel=1e-12)


@pytest.mark.parametrize("name", FOCUS)
def test_scores_in_declared_range(name):
    spec = resolve(name)
    lo, hi = spec.score_range
    rng = np.random.default_rng(2)
    yy, xx = np.mgrid[0:48, 0:48]
    for img in (rng.random((48, 48)), ((xx + yy) % 2).astype(float), skdata.camera()[:64, :64] / 255.0):
        v = create_metric(name)(img)
        assert np.isfinite(v)
        assert lo is None or v >= lo - 1e-12
        assert hi is None or v <= hi + 1e-12


def test_too_small_is_undefined():
    with pytest.raises(MetricUndefined):
        create_metric("wavs")(np.zeros((8, 8)))


# ----------------------------------------------------------------------------------------------------------
# independent reference computations


@pytest.fixture(scope="module")
def grey() -> np.ndarray:
    return prepare(skdata.coffee(), "grey", "srgb")


def test_teng_tenv_lapv_match_opencv(grey):
    gx = cv2.Sobel(grey, cv2.CV_64F, 1, 0, ksize=3)[1:-1, 1:-1]
    gy = cv2.Sobel(grey, cv2.CV_64F, 0, 1, ksize=3)[1:-1, 1:-1]
    assert focus.tenengrad(grey) == pytest.approx(np.mean(gx ** 2 + gy ** 2), rel=1e-12)
    assert focus.tenengrad_variance(grey) == pytest.approx(np.var(np.hypot(gx, gy)), rel=1e-12)
    lap = cv2.Laplacian(grey, cv2.CV_64F, ksize=1)[1:-1, 1:-1]
    assert focus.laplacian_variance(grey) == pytest.approx(np.var(lap), rel=1e-12)


def test_gradient_family_explicit(grey):
    x = grey
    ix, iy = np.diff(x, axis=1)[:-1, :], np.diff(x, axis=0)[:, :-1]
    assert focus.total_variation(x) == pytest.approx(np.mean(np.abs(ix) + np.abs(iy)), rel=1e-12)
    assert focus.gradient_energy(x) == pytest.approx(np.mean(ix ** 2 + iy ** 2), rel=1e-12)
    assert focus.spatial_frequency(x) == pytest.approx(np.mean(np.hypot(ix, iy)), rel=1e-12)
    assert focus.thresholded_gradient(x, threshold=0.0) == pytest.approx(focus.total_variation(x), rel=1e-12)
    assert focus.thresholded_gradient(x) < focus.total_variation(x)
    # 8-bit histogram form of the absolute central moment
    u = (np.arange(256) / 255.0)
    q = np.rint(x * 255).astype(int)
    p = np.bincount(q.ravel(), minlength=256) / q.size
    mu = np.sum(u * p)
    assert focus.absolute_central_moment(q / 255.0) == pytest.approx(np.sum(np.abs(u - mu) * p), rel=1e-12)


def test_dcte_matches_explicit_dct():
    x = skdata.camera()[200:224, 240:266] / 255.0
    eps2 = (1.0 / 255.0) ** 2
    vals = []
    for i in range(x.shape[0] - 7):
        for j in range(x.shape[1] - 7):
            f = scipy.fft.dctn(x[i:i + 8, j:j + 8], norm="ortho")
            ac = np.sum(f ** 2) - f[0, 0] ** 2
            vals.append(ac / (f[0, 0] ** 2 + 64 * eps2))
    assert focus.dct_energy_ratio(x) == pytest.approx(np.mean(vals), rel=1e-9)


def test_db6_filter():
    # Daubechies, Ten Lectures on Wavelets (1992), Table 6.1, N = 6 (normalised to sum sqrt 2)
    published = [0.111540743350, 0.494623890398, 0.751133908021, 0.315250351709, -0.226264693965,
                 -0.129766867567, 0.097501605587, 0.027522865530, -0.031582039318, 0.000553842201,
                 0.004777257511, -0.001077301085]
    h, g = focus.DB6_LO, focus.DB6_HI
    np.testing.assert_allclose(h, published, atol=1e-11)
    assert np.dot(h, h) == pytest.approx(1.0, abs=1e-13)
    for k in range(1, 6):  # orthogonal to its even shifts, and to the wavelet filter
        assert abs(np.dot(h[2 * k:], h[:-2 * k])) < 1e-13
    assert abs(np.dot(h, g)) < 1e-13
    t = np.arange(12.0)
    for p in range(6):  # six vanishing moments
        assert abs(np.dot(g, t ** p)) < 1e-8 * max(1.0, 11.0 ** p)


def test_wavelets_vanish_on_polynomials():
    yy, xx = np.mgrid[0:64, 0:80] / 80.0
    img = 0.2 + 0.3 * xx ** 3 - 0.2 * yy ** 2 + 0.25 * xx * yy + 0.1 * yy ** 5
    ll, lh, hl, hh = focus.dwt2_level1(img)
    assert max(np.abs(lh).max(), np.abs(hl).max(), np.abs(hh).max()) < 1e-9
    assert ll.shape == (27, 35)
    assert focus.wavelet_sum(img) < 1e-9 and focus.wavelet_ratio(img) < 1e-15


def test_options_pass_through(grey):
    assert create_metric("gder", sigma=2.0)(grey) < create_metric("gder")(grey)
    assert create_metric("grat", threshold=0.0)(grey) == pytest.approx(create_metric("tv")(grey), rel=1e-12)


if __name__ == "__main__":  # per-metric timings on a 640x480 grey image (not a test)
    img = cv2.resize(prepare(skdata.astronaut(), "grey", "srgb"), (640, 480), interpolation=cv2.INTER_AREA)
    for spec in list_metrics("focus"):
        spec.fn(img)
        ts = []
        for _ in range(30):
            t0 = time.perf_counter()
            spec.fn(img)
            ts.append(time.perf_counter() - t0)
        print(f"{spec.name:5s} ({','.join(spec.aliases)}): min {1e3 * min(ts):6.2f} ms, "
              f"median {1e3 * float(np.median(ts)):6.2f} ms")


def test_lapv_border_rules(grey):
    """``border="reflect101"`` is OpenCV's ``Laplacian(ksize=1).var()`` over the whole image (the SLAM deblurring
    success test of the authors); the default keeps the valid region, like every operator here."""
    full = cv2.Laplacian(grey, cv2.CV_64F, ksize=1)
    assert focus.laplacian_variance(grey, border="reflect101") == pytest.approx(full.var(), rel=1e-12)
    assert focus.laplacian_variance(grey) == pytest.approx(full[1:-1, 1:-1].var(), rel=1e-12)
    with pytest.raises(ValueError, match="border"):
        focus.laplacian_variance(grey, border="zero")

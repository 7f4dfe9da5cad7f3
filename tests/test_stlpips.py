"""ST-LPIPS (blurbench.evaluation.stlpips): equal to the ``stlpips-pytorch`` package's own implementation on
real image pairs, and the metric's properties (zero on identical images, symmetric, monotone in blur, tolerant
to a 1-px shift); the unavailable path names the package and the install command."""

from __future__ import annotations

import contextlib
import importlib
import importlib.metadata
import sys
import types

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter
from skimage import data as skdata

from blurbench.evaluation import images as ev
from blurbench.evaluation import stlpips as st
from blurbench.io import read_rgb, write_image

REF_TOL = 1e-5


def _need_weights(net: str = "alex") -> None:
    ok, why = st.stlpips_status(net)
    if not ok:
        pytest.skip(why)


def _resize(img: np.ndarray, width: int) -> np.ndarray:
    import cv2

    h = int(round(img.shape[0] * width / img.shape[1]))
    return cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)


def _f(img_u8: np.ndarray) -> np.ndarray:
    return img_u8.astype(np.float64) / 255.0


def _blur(img: np.ndarray, s: float) -> np.ndarray:
    return gaussian_filter(img, sigma=(s, s, 0))


# ------------------------------------------------------------------------------------------ real image pairs


@pytest.fixture(scope="module")
def real_pairs(shared_data):
    """Real pairs: a GoPro frame and its real motion-blurred capture, two consecutive 7-Scenes frames (real
    hand-held motion), and scikit-image's astronaut against a blurred, noisy copy of itself."""
    gp = shared_data / "gopro_pairs"
    ks = shared_data / "7scenes_redkitchen"
    for p in (gp / "sharp" / "Flower1.png", gp / "blur" / "Flower1.png", ks / "frame-000005.color.jpg",
              ks / "frame-000006.color.jpg"):
        if not p.is_file():
            pytest.skip(f"shared data file not available: {p}")
    astro = _f(_resize(skdata.astronaut(), 256))
    rng = np.random.default_rng(0)
    return {
        "gopro_sharp_vs_blurry": (_f(_resize(read_rgb(gp / "sharp" / "Flower1.png"), 320)),
                                  _f(_resize(read_rgb(gp / "blur" / "Flower1.png"), 320))),
        "7scenes_000005_vs_000006": (_f(_resize(read_rgb(ks / "frame-000005.color.jpg"), 320)),
                                     _f(_resize(read_rgb(ks / "frame-000006.color.jpg"), 320))),
        "astronaut_vs_blurred_noisy": (astro, np.clip(_blur(astro, 1.2) + rng.normal(0, 0.02, astro.shape), 0, 1)),
    }


@contextlib.contextmanager
def _stand_ins():
    """The package's modules import torchvision, IPython and torchsummary at the top, but its shift-tolerant
    path uses none of them (torchvision only builds the vanilla backbones, ``embed`` and ``summary`` are debug
    helpers). Where one is missing (a CPU torch has no matching torchvision on PyPI), an empty stand-in lets
    the package import; the stand-ins are removed again afterwards."""
    added = []
    for name in ("torchvision", "IPython", "torchsummary"):
        try:
            importlib.import_module(name)
            continue
        except Exception:  # missing, or a torchvision built for another torch
            pass
        for k in [k for k in sys.modules if k == name or k.startswith(name + ".")]:
            sys.modules.pop(k)
        mod = types.ModuleType(name)
        if name == "torchvision":
            mod.models = types.ModuleType("torchvision.models")
            sys.modules["torchvision.models"] = mod.models
            added.append("torchvision.models")
        mod.embed = mod.summary = lambda *a, **k: None
        sys.modules[name] = mod
        added.append(name)
    try:
        yield [a for a in added if "." not in a]
    finally:
        for name in added:
            sys.modules.pop(name, None)


@pytest.fixture(scope="module")
def reference():
    """The package's own ``stlpips.LPIPS`` class (skipped, with the reason, when it is not installed)."""
    try:
        importlib.metadata.distribution(st.PACKAGE)
    except importlib.metadata.PackageNotFoundError:
        pytest.skip(f"reference comparison skipped: the '{st.PACKAGE}' package is not installed "
                    f"({st.INSTALL_COMMAND})")
    with _stand_ins() as stood_in:
        from stlpips_pytorch import stlpips as ref_module
    if stood_in:
        print(f"stlpips_pytorch imported with empty stand-ins for {stood_in} (unused by the shift-tolerant path)")
    return ref_module.LPIPS


def _nchw(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(img, dtype=np.float32)).permute(2, 0, 1)[None]


@pytest.mark.parametrize("net", st.NETS)
def test_equals_the_package_on_real_pairs(net, reference, real_pairs):
    ref = reference(net=net, variant="shift_tolerant", verbose=False).eval()
    mine = st.STLPIPS(net)
    worst = {}
    for name, (a, b) in real_pairs.items():
        x, y = _nchw(a), _nchw(b)
        with torch.no_grad():
            r = float(ref(x, y, normalize=True).reshape(-1)[0])  # normalize: [0, 1] inputs mapped to [-1, 1]
        m = st.st_lpips_distance(a, b, net)
        worst[name] = abs(r - m)
        print(f"{net} {name} {a.shape[1]}x{a.shape[0]}: package {r:.8f}, blurbench {m:.8f}, |diff| {abs(r - m):.2e}")
        assert r > 1e-3  # a real difference, not two zeros
    assert max(worst.values()) <= REF_TOL, worst


def test_batch_equals_single_images():
    _need_weights()
    astro = _f(_resize(skdata.astronaut(), 96))
    coffee = _f(_resize(skdata.coffee(), 144))[:, :96]  # 96x96 too
    x = torch.cat([_nchw(astro), _nchw(coffee)])
    y = torch.cat([_nchw(_blur(astro, 1.5)), _nchw(_blur(coffee, 1.5))])
    batch = st.st_lpips_distance(x, y)
    assert isinstance(batch, torch.Tensor) and batch.shape == (2,)
    singles = [st.st_lpips_distance(astro, _blur(astro, 1.5)), st.st_lpips_distance(coffee, _blur(coffee, 1.5))]
    np.testing.assert_allclose(batch.numpy(), singles, atol=1e-6)


# ------------------------------------------------------------------------------------------------ properties


@pytest.fixture(scope="module")
def sharp_images(shared_data):
    p = shared_data / "gopro_pairs" / "sharp" / "Flower1.png"
    if not p.is_file():
        pytest.skip(f"shared data file not available: {p}")
    return {"gopro_flower": _f(_resize(read_rgb(p), 224)), "astronaut": _f(_resize(skdata.astronaut(), 160))}


@pytest.mark.parametrize("net", st.NETS)
def test_identical_images_score_zero_and_symmetric(net, sharp_images):
    _need_weights(net)
    img = sharp_images["gopro_flower"]
    assert st.st_lpips_distance(img, img, net) == pytest.approx(0.0, abs=1e-7)
    other = _blur(img, 1.0)
    ab, ba = st.st_lpips_distance(img, other, net), st.st_lpips_distance(other, img, net)
    assert ab > 0.05 and ab == pytest.approx(ba, rel=1e-5, abs=1e-7)


@pytest.mark.parametrize("name", ["gopro_flower", "astronaut"])
def test_monotone_in_blur_and_shift_tolerant(name, sharp_images):
    _need_weights()
    img = sharp_images[name]
    scores = [st.st_lpips_distance(img, _blur(img, s)) for s in (0.5, 1.0, 2.0)]
    print(name, "blur sigma 0.5/1/2:", [round(s, 4) for s in scores])
    assert scores[0] < scores[1] < scores[2]
    # a 1-px shift (the same content, one pixel over) scores far below a noticeable blur (sigma 1 px)
    shift_x = st.st_lpips_distance(img[:, 1:], img[:, :-1])
    shift_y = st.st_lpips_distance(img[1:], img[:-1])
    print(name, "1-px shift x/y:", round(shift_x, 4), round(shift_y, 4))
    assert max(shift_x, shift_y) < 0.2 * scores[1]


# ------------------------------------------------------------------------------------- inputs, availability


def test_input_checks():
    _need_weights()
    img = np.zeros((32, 32, 3))
    with pytest.raises(ValueError, match="uint8"):
        st.st_lpips_distance(np.zeros((32, 32, 3), np.uint8), np.zeros((32, 32, 3), np.uint8))
    with pytest.raises(ValueError, match="differ in shape"):
        st.st_lpips_distance(img, img[:, :31])
    with pytest.raises(ValueError, match="at least 21 px"):
        st.st_lpips_distance(img[:20], img[:20])
    with pytest.raises(ValueError, match="unknown ST-LPIPS network"):
        st.stlpips_weights_path("squeeze")


def test_explicit_weight_path(tmp_path):
    _need_weights()
    path = st.stlpips_weights_path("alex")
    img = _f(_resize(skdata.astronaut(), 64))
    assert st.st_lpips_distance(img, _blur(img, 1), weights=path) == st.st_lpips_distance(img, _blur(img, 1))
    with pytest.raises(FileNotFoundError, match="weight file not found"):
        st.STLPIPS("alex", weights=tmp_path / "none.pth")
    torch.save({"lin0.model.1.weight": torch.zeros(1, 64, 1, 1)}, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="not an ST-LPIPS alex state dict"):
        st.STLPIPS("alex", weights=tmp_path / "bad.pth")


@pytest.fixture
def no_stlpips(monkeypatch):
    """The ``stlpips-pytorch`` distribution looks uninstalled, whatever is installed."""
    real = importlib.metadata.distribution

    def distribution(name):
        if name.replace("_", "-").lower() == st.PACKAGE:
            raise importlib.metadata.PackageNotFoundError(name)
        return real(name)

    monkeypatch.setattr(importlib.metadata, "distribution", distribution)
    st._cached.cache_clear()
    yield
    st._cached.cache_clear()


def test_unavailable_names_the_package_and_command(no_stlpips):
    ok, why = st.stlpips_status()
    assert not ok and "'stlpips-pytorch'" in why and "pip install --no-deps stlpips-pytorch" in why
    img = np.zeros((32, 32, 3))
    with pytest.raises(st.StlpipsUnavailable, match="pip install --no-deps stlpips-pytorch"):
        st.st_lpips_distance(img, img)
    assert isinstance(st.StlpipsUnavailable("x"), ImportError)


def _u8(img):
    return (np.clip(img, 0, 1) * 255).round().astype(np.uint8)


def _folders(tmp_path, size=(64, 80)):
    rd, gd = tmp_path / "renders", tmp_path / "gt"
    src = skdata.coffee().astype(np.float64) / 255.0
    for k in range(2):
        g = src[k * 60:k * 60 + size[0], :size[1]]
        write_image(gd / f"frame{k}.png", _u8(g))
        write_image(rd / f"frame{k}.png", _u8(_blur(g, 1.0 + k)))
    return rd, gd


def test_evaluate_folders_reports_st_lpips(tmp_path):
    _need_weights()
    rd, gd = _folders(tmp_path)
    res = ev.evaluate_folders(rd, gd)
    vals = [r["st_lpips"] for r in res["rows"]]
    for r in res["rows"]:
        want = st.st_lpips_distance(read_rgb(r["render"]) / 255.0, read_rgb(r["gt"]) / 255.0)
        assert r["st_lpips"] == pytest.approx(want, abs=1e-7)
    assert vals[1] > vals[0] > 0  # stronger blur, larger distance
    assert res["mean"]["st_lpips"] == pytest.approx(np.mean(vals)) and "available" in res["st_lpips_note"]

    from blurbench.evaluation.run import evaluate, format_table

    m = evaluate(None, None, renders=rd, gt_images=gd)
    assert m["st_lpips"] == pytest.approx(np.mean(vals))
    assert m["contract"]["images"]["st_lpips"].startswith("shift-tolerant LPIPS")
    assert "ST-LPIPS" in format_table(m)


def test_evaluate_folders_without_the_package(tmp_path, no_stlpips):
    rd, gd = _folders(tmp_path)
    res = ev.evaluate_folders(rd, gd)
    assert res["mean"]["st_lpips"] is None and all(r["st_lpips"] is None for r in res["rows"])
    assert "pip install --no-deps stlpips-pytorch" in res["st_lpips_note"]
    from blurbench.evaluation.run import evaluate, format_table

    m = evaluate(None, None, renders=rd, gt_images=gd)
    assert m["st_lpips"] is None and m["contract"]["images"]["st_lpips"].startswith("unavailable: ST-LPIPS")
    assert "pip install --no-deps stlpips-pytorch" in format_table(m)


def test_evaluate_folders_too_small_for_the_network(tmp_path):
    _need_weights()
    rd, gd = _folders(tmp_path, size=(16, 40))
    res = ev.evaluate_folders(rd, gd)
    assert res["mean"]["st_lpips"] is None and "smaller than the network's minimum size" in res["st_lpips_note"]
    assert res["mean"]["psnr_db"] is not None

"""blurbench.slam.deblur: the per-pixel motion-blur field against closed-form pixel motion, the blur operator against
grid_sample / OpenCV and its adjoint, Richardson–Lucy and Wiener on a real photograph blurred by our model and by
OpenCV, the demo scene's truly re-rendered blur, and the ONNX deblurrer end to end."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from blurbench.color import linear_to_srgb8, srgb8_to_linear
from blurbench.errors import ConfigError, DataFormatError, DataMissingError
from blurbench.geometry import invert_T, make_T, rotation_exp
from blurbench.motion import exposure_instants
from blurbench.slam import deblur as D
from blurbench.slam.frontend import laplacian_ratio


def _photo(name: str = "astronaut", size: int = 128) -> np.ndarray:
    """A real photograph from scikit-image, centre-cropped to ``size``², sRGB uint8 [size, size, 3]."""
    import skimage.data

    img = getattr(skimage.data, name)()
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if name == "astronaut":
        img = img[60:60 + 2 * size, 150:150 + 2 * size]  # face and suit: texture at every scale
        img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    else:
        h, w = img.shape[:2]
        img = img[(h - size) // 2:(h - size) // 2 + size, (w - size) // 2:(w - size) // 2 + size]
    return np.ascontiguousarray(img)


def _psnr8(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR (dB) of two sRGB uint8 images."""
    e = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * math.log10(255.0 ** 2 / e)


def _K(w: int, h: int, f: float = 200.0) -> np.ndarray:
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


# -- the field ------------------------------------------------------------------------------------------------------


def test_field_pure_rotation_about_z_is_a_rotation_about_the_principal_point():
    H, W, S, a = 30, 40, 5, math.radians(6.0)
    K = _K(W, H)
    Rz = lambda t: make_T(rotation_exp(np.array([0, 0, t])), np.zeros(3))  # noqa: E731
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.5, 4.0, (H, W)).astype(np.float32)
    depth[::7, ::5] = 0  # invalid pixels: rotation does not depend on depth at all
    field = D.motion_blur_field(depth, K, Rz(a), Rz(-a), S).numpy()
    assert field.shape == (S, H, W, 2) and field.dtype == np.float32
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    cx, cy = K[0, 2], K[1, 2]
    for s, u in enumerate(exposure_instants(S)):
        phi = -a * (1 - 2 * u)  # T_c_mid_c_s = Rz(phi): the sub-camera's pixel ray seen from the mid camera
        ex = cx + math.cos(phi) * (xs - cx) - math.sin(phi) * (ys - cy)
        ey = cy + math.sin(phi) * (xs - cx) + math.cos(phi) * (ys - cy)
        np.testing.assert_allclose(field[s, ..., 0], ex, atol=2e-3)
        np.testing.assert_allclose(field[s, ..., 1], ey, atol=2e-3)
    np.testing.assert_allclose(field[S // 2], D.pixel_grid(H, W).numpy(), atol=1e-4)  # mid-exposure: no motion


def test_field_pure_translation_along_x_is_disparity_over_depth_with_median_fallback():
    H, W, S, b = 20, 30, 7, 0.02  # camera moves from x = -2 cm to x = +2 cm over the exposure
    K = _K(W, H, f=250.0)
    ys, xs = np.mgrid[0:H, 0:W]
    depth = (1.0 + 0.05 * xs + 0.02 * ys).astype(np.float32)
    depth[3:6, 4:9] = 0.0  # invalid: the median of the valid depths is used
    med = float(np.median(depth[depth > 0]))
    T_start = make_T(np.eye(3), np.array([b, 0, 0]))  # points mid -> start camera: X + b·ex
    T_end = make_T(np.eye(3), np.array([-b, 0, 0]))
    field = D.motion_blur_field(depth, K, T_start, T_end, S).numpy()
    d = np.where(depth > 0, depth, med)
    for s, u in enumerate(exposure_instants(S)):
        tx = -b * (1 - 2 * u)  # T_c_mid_c_s translation
        np.testing.assert_allclose(field[s, ..., 0], xs + K[0, 0] * tx / d, atol=1e-3)
        np.testing.assert_allclose(field[s, ..., 1], ys, atol=1e-4)
    # an explicit fallback is used where given; with no depth at all it is required
    f2 = D.motion_blur_field(depth, K, T_start, T_end, S, fallback_depth_m=0.5).numpy()
    np.testing.assert_allclose(f2[0, 4, 5, 0], 5 + K[0, 0] * (-b * (1 - 2 * exposure_instants(S)[0])) / 0.5,
                               atol=1e-3)
    with pytest.raises(ConfigError, match="fallback_depth_m"):
        D.motion_blur_field(np.zeros((H, W), np.float32), K, T_start, T_end, S)


def test_automatic_sample_count_follows_the_blur_length():
    H, W = 24, 32
    K = _K(W, H)
    small = D.motion_blur_field(None, K, make_T(np.eye(3), [0.001, 0, 0]), make_T(np.eye(3), [-0.001, 0, 0]),
                                None, fallback_depth_m=1.0, shape_hw=(H, W))
    big = D.motion_blur_field(None, K, make_T(np.eye(3), [0.04, 0, 0]), make_T(np.eye(3), [-0.04, 0, 0]), None,
                              fallback_depth_m=1.0, shape_hw=(H, W))
    assert small.shape[0] == 3  # 0.4 px of motion
    assert big.shape[0] == 17  # 16 px: about one sample per pixel, odd
    assert [D.auto_samples(x) for x in (0, 3, 10, 100)] == [3, 5, 11, 25]


# -- the operator ---------------------------------------------------------------------------------------------------


def _random_field(S=4, H=17, W=23, seed=0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    base = D.pixel_grid(H, W)[None].repeat(S, 1, 1, 1)
    return base + 3.0 * torch.randn(S, H, W, 2, generator=g)  # spatially varying, some positions off the image


def test_sparse_operator_equals_grid_sample_and_its_adjoint_is_exact():
    field = _random_field()
    op = D.FieldBlurOperator(field)
    x = torch.rand(3, 17, 23, generator=torch.Generator().manual_seed(1))
    y = torch.rand(3, 17, 23, generator=torch.Generator().manual_seed(2))
    ref = D.blur_with_field(x, field)  # [3, H, W] in, [3, H, W] out
    torch.testing.assert_close(op.forward(x), ref, atol=2e-6, rtol=0)
    # <A x, y> = <x, Aᵀ y>
    lhs = float((op.forward(x).double() * y.double()).sum())
    rhs = float((x.double() * op.adjoint(y).double()).sum())
    assert lhs == pytest.approx(rhs, rel=1e-5)
    # and Aᵀ equals the vector-Jacobian product of the independent grid_sample operator
    xr = x.clone().requires_grad_(True)
    (vjp,) = torch.autograd.grad((D.blur_with_field(xr, field) * y).sum(), xr)
    torch.testing.assert_close(op.adjoint(y), vjp, atol=2e-6, rtol=0)
    # rows sum to one (border clamping): a flat image stays flat
    torch.testing.assert_close(op.forward(torch.ones(1, 17, 23)), torch.ones(1, 17, 23), atol=1e-6, rtol=0)


def test_layouts_of_blur_with_field():
    field = _random_field(S=2, H=9, W=11)
    x = torch.rand(9, 11, 3)
    hwc = D.blur_with_field(x, field)
    chw = D.blur_with_field(x.permute(2, 0, 1), field)
    assert hwc.shape == (9, 11, 3) and chw.shape == (3, 9, 11)
    torch.testing.assert_close(hwc.permute(2, 0, 1), chw)
    torch.testing.assert_close(D.blur_with_field(x[..., 0].numpy(), field), hwc[..., 0])
    with pytest.raises(ConfigError, match="field is"):
        D.blur_with_field(torch.rand(8, 11, 3), field)


def test_uniform_field_equals_opencv_convolution_with_its_kernel():
    L = srgb8_to_linear(_photo("camera", 64)).astype(np.float64)
    disp = np.array([[0.0, 0.0], [1.5, 0.5], [3.0, 1.0], [4.5, 1.5], [6.0, 2.0]])  # one-sided: direction matters
    field = D.uniform_field(64, 64, disp)
    ours = D.blur_with_field(L.astype(np.float32), field).numpy()
    psf = D.kernel_from_field(field)  # B = L ⊛ psf; OpenCV correlates, so it takes the flipped kernel
    ref = cv2.filter2D(L, -1, np.ascontiguousarray(psf[::-1, ::-1]), borderType=cv2.BORDER_REPLICATE)
    m = 8
    np.testing.assert_allclose(ours[m:-m, m:-m], ref[m:-m, m:-m], atol=1e-5)
    assert psf.sum() == pytest.approx(1.0) and psf.shape == (13, 13)
    k = D.line_kernel(9.0, 30.0)
    np.testing.assert_allclose(k, k[::-1, ::-1], atol=1e-12)  # centred segment: point-symmetric


# -- deblurring -----------------------------------------------------------------------------------------------------


def _blur_own_model(sharp8: np.ndarray, K: np.ndarray):
    """Spatially varying motion (rotation about the optical axis + sideways translation, a slanted plane)."""
    H, W = sharp8.shape[:2]
    ys, xs = np.mgrid[0:H, 0:W]
    depth = (1.2 + 0.004 * xs).astype(np.float32)
    R = rotation_exp(np.array([0.0, 0.006, 0.05]))
    T_end = make_T(R, np.array([-0.02, 0.006, 0.0]))
    T_start = invert_T(T_end)
    field = D.motion_blur_field(depth, K, T_start, T_end, None)
    blurry = linear_to_srgb8(D.blur_with_field(srgb8_to_linear(sharp8), field).numpy())  # 8-bit, like a camera
    return blurry, field


def test_richardson_lucy_restores_a_photo_blurred_by_the_spatially_varying_model():
    sharp = _photo("astronaut", 128)
    K = _K(128, 128, 150.0)
    blurry, field = _blur_own_model(sharp, K)
    disp = (field - D.pixel_grid(128, 128)).norm(dim=-1)
    assert float(disp.max()) > 4.0 and float(disp.max() - disp.mean(dim=(1, 2)).max()) > 0.5  # real, varying blur
    out = D.create_deblurrer("richardson_lucy").deblur(srgb8_to_linear(blurry), field)
    out8 = linear_to_srgb8(out)
    gain = _psnr8(out8, sharp) - _psnr8(blurry, sharp)
    assert gain > 3.0, gain
    assert laplacian_ratio(blurry, out8) < 0.99
    assert out.dtype == np.float32 and out.shape == (128, 128, 3)


def test_deblurring_a_blur_made_by_opencv_with_a_line_kernel():
    sharp = _photo("astronaut", 128)
    k = D.line_kernel(9.0, 30.0)
    blurry = linear_to_srgb8(cv2.filter2D(srgb8_to_linear(sharp), -1, k.astype(np.float32),
                                          borderType=cv2.BORDER_REFLECT))
    base = _psnr8(blurry, sharp)
    n = 2 * 9 + 1
    t = (np.arange(n) + 0.5) / n - 0.5
    disp = np.stack([9 * t * math.cos(math.radians(30)), 9 * t * math.sin(math.radians(30))], -1)
    field = D.uniform_field(128, 128, disp)  # the same motion as a field (the kernel is symmetric: signs agree)
    np.testing.assert_allclose(D.kernel_from_field(field), k, atol=1e-6)  # float32 field
    rl = linear_to_srgb8(D.RichardsonLucyDeblurrer().deblur(srgb8_to_linear(blurry), field))
    wi = linear_to_srgb8(D.WienerDeblurrer().deblur(srgb8_to_linear(blurry), field))
    wk = linear_to_srgb8(D.WienerDeblurrer(kernel=k).deblur(srgb8_to_linear(blurry)))
    assert np.abs(wi.astype(int) - wk).max() <= 1  # same kernel up to float32 rounding of the field
    assert _psnr8(rl, sharp) - base > 2.5, (_psnr8(rl, sharp), base)
    assert _psnr8(wi, sharp) - base > 1.5, (_psnr8(wi, sharp), base)
    assert laplacian_ratio(blurry, rl) < 0.99 and laplacian_ratio(blurry, wi) < 0.99


def test_no_motion_returns_the_image():
    img = srgb8_to_linear(_photo("camera", 64))
    field = D.identity_field(64, 64, 3)
    plain = D.RichardsonLucyDeblurrer(iterations=20, tv_weight=0.0).deblur(img, field)
    np.testing.assert_allclose(plain, np.clip(img, 1e-4, 1), atol=1e-6)
    tv = D.RichardsonLucyDeblurrer(iterations=20).deblur(img, field)  # TV only smooths a little
    assert 10 * math.log10(1 / np.mean((tv - img) ** 2)) > 40
    for name in ("richardson_lucy", "wiener", "none"):
        np.testing.assert_array_equal(D.create_deblurrer(name).deblur(img, None), img)  # no kernel known


def test_demo_scene_rerendered_blur_is_reduced_with_the_true_exposure_poses():
    """Independent forward model: the demo renderer re-renders 9 sub-frames over the exposure (true per-pixel depth
    and occlusions) and averages them in linear light; the field comes from the exposure's start/end poses."""
    from blurbench.datasets import open_sequence

    seq = open_sequence("demo")
    i = 30
    f = seq[i]
    E = f.timestamp_s - seq[i - 1].timestamp_s  # exposure = one frame interval
    n = 9
    ts = f.timestamp_s + ((np.arange(n) + 0.5) / n - 0.5) * E
    sharp, depth = seq.render_at(f.T_wc)
    blurry = linear_to_srgb8(np.mean([seq.render_at(seq.pose_at(t))[0] for t in ts], 0))
    T_start, T_end = seq.pose_at(np.array([f.timestamp_s - E / 2, f.timestamp_s + E / 2]))
    field = D.motion_blur_field(depth, seq.intrinsics.K, invert_T(T_start) @ f.T_wc, invert_T(T_end) @ f.T_wc,
                                None)
    model = D.blur_with_field(sharp, field).numpy()
    assert _psnr8(linear_to_srgb8(model), blurry) > 35  # our blur model reproduces the rendered blur
    out = linear_to_srgb8(D.RichardsonLucyDeblurrer(iterations=20).deblur(srgb8_to_linear(blurry), field))
    sharp8 = linear_to_srgb8(sharp)
    assert _psnr8(out, sharp8) - _psnr8(blurry, sharp8) > 2.0


def test_wiener_deconvolve_rejects_bad_kernels():
    img = np.zeros((16, 16), np.float32)
    with pytest.raises(ConfigError, match="odd"):
        D.wiener_deconvolve(img, np.ones((4, 4)))
    with pytest.raises(ConfigError, match="regulariser"):
        D.wiener_deconvolve(img, np.ones((3, 3)), regulariser="tv")


# -- registry and ONNX ----------------------------------------------------------------------------------------------


def test_registry_and_typos():
    assert {s.name for s in D.list_deblurrers()} == {"richardson_lucy", "wiener", "onnx", "learned", "none"}
    assert isinstance(D.create_deblurrer(), D.RichardsonLucyDeblurrer)
    assert isinstance(D.create_deblurrer("none"), D.Deblurrer)
    with pytest.raises(ConfigError, match="did you mean richardson_lucy"):
        D.create_deblurrer("richardson-lucy")
    with pytest.raises(ConfigError, match="bad options"):
        D.create_deblurrer("wiener", iterations=3)
    with pytest.raises(ConfigError, match="iterations"):
        D.RichardsonLucyDeblurrer(iterations=-1)
    with pytest.raises(ConfigError, match="linear-light"):
        D.NoDeblurrer().deblur(np.zeros((4, 4, 3), np.uint8))


def _export(tmp_path, name="tiny"):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")

    class Tiny(torch.nn.Module):  # channel swap, one-pixel shift to the right, affine: checks layout and colour
        def forward(self, x):
            y = x[:, [2, 1, 0]]
            y = torch.nn.functional.pad(y, (1, 0, 0, 0))[:, :, :, :-1]
            return 0.8 * y + 0.1

    path = tmp_path / f"{name}.onnx"
    torch.onnx.export(Tiny(), torch.rand(1, 3, 16, 16), str(path), input_names=["image"], output_names=["sharp"],
                      dynamic_axes={"image": {2: "h", 3: "w"}, "sharp": {2: "h", 3: "w"}}, dynamo=False)
    return path


def test_onnx_deblurrer_end_to_end(tmp_path, monkeypatch):
    path = _export(tmp_path)
    rng = np.random.default_rng(0)
    lin = rng.uniform(0, 1, (13, 21, 3)).astype(np.float32)  # odd sizes: padding to multiple_of and back
    from blurbench.color import linear_to_srgb, srgb_to_linear

    s = linear_to_srgb(lin)
    expect_srgb = 0.8 * np.concatenate([np.zeros((13, 1, 3)), s[:, :-1, ::-1]], 1) + 0.1
    expect = srgb_to_linear(expect_srgb)
    for m in (1, 8):
        out = D.create_deblurrer("onnx", path=str(path), multiple_of=m).deblur(lin, None)
        assert out.shape == (13, 21, 3) and out.dtype == np.float32
        np.testing.assert_allclose(out, expect, atol=2e-5)
    lin_model = D.OnnxDeblurrer(path, colour="linear").deblur(lin)
    np.testing.assert_allclose(lin_model, 0.8 * np.concatenate([np.zeros((13, 1, 3)), lin[:, :-1, ::-1]], 1) + 0.1,
                               atol=1e-6)
    # a bare name is looked up in <weights>/deblur
    monkeypatch.setenv("BLURBENCH_WEIGHTS", str(tmp_path / "w"))
    (tmp_path / "w" / "deblur").mkdir(parents=True)
    (tmp_path / "w" / "deblur" / "mynet.onnx").write_bytes(path.read_bytes())
    assert D.OnnxDeblurrer("mynet").path == tmp_path / "w" / "deblur" / "mynet.onnx"


def test_onnx_deblurrer_errors(tmp_path, monkeypatch):
    monkeypatch.setenv("BLURBENCH_WEIGHTS", str(tmp_path / "weights"))
    with pytest.raises(DataMissingError) as e:
        D.OnnxDeblurrer(tmp_path / "missing.onnx")
    assert "missing.onnx" in str(e.value) and str(tmp_path / "weights" / "deblur") in str(e.value)
    with pytest.raises(DataMissingError, match="weights/deblur/nonet.onnx"):
        D.OnnxDeblurrer("nonet")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    pytest.importorskip("onnxruntime")
    with pytest.raises(DataFormatError, match="bad.onnx"):
        D.OnnxDeblurrer(bad)
    path = _export(tmp_path)
    with pytest.raises(ConfigError, match="no input named"):
        D.OnnxDeblurrer(path, input_name="rgb")

"""Rendering metrics for SLAM renderings: PSNR, SSIM, LPIPS, exposure compensation, folder evaluation.

All images here are **sRGB-encoded values as stored** in the files (not linear light): ``uint8`` codes at
the file boundary (:func:`evaluate_pair`, :func:`evaluate_folders`) and ``float`` values in [0, 1]
(code / 255) for the metric functions. Shapes are ``[H, W, 3]`` (RGB) unless stated otherwise; masks are
``[H, W] bool`` with ``True`` marking pixels whose ground truth is valid.

Metrics (BRIEF: PSNR masked to valid ground truth, SSIM, LPIPS with AlexNet on keyframes, after optional
exposure compensation):

- :func:`psnr`: ``10 log10(R² / MSE)`` dB, MSE over the masked pixels and all channels;
- :func:`ssim` / :func:`ssim_map`: Wang et al. (2004) SSIM with an 11×11 Gaussian window (σ = 1.5),
  identical to ``skimage.metrics.structural_similarity(gaussian_weights=True, sigma=1.5,
  use_sample_covariance=False, data_range=1.0, channel_axis=-1)``; written in torch, in :mod:`blurbench.ssim`
  (re-exported here with :func:`ssim_torch`, the differentiable mean of the mapping losses);
- :func:`lpips_distance`: LPIPS through the optional ``lpips`` package; raises :class:`LpipsUnavailable`
  (never a made-up number) when the package or the backbone weights are not there (:func:`lpips_status`);
- ``st_lpips``: shift-tolerant LPIPS (Ghildyal & Liu 2022, AlexNet), blurbench's own network in
  :mod:`blurbench.evaluation.stlpips` with the weights the optional ``stlpips-pytorch`` package ships
  (:func:`~blurbench.evaluation.stlpips.stlpips_status` says when it is unavailable, and why);
- :func:`fit_exposure` / :func:`apply_exposure`: per-channel affine ``gt ≈ a·pred + b`` (least squares).
"""

from __future__ import annotations

import functools
import importlib
import logging
import math
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import torch

from ..errors import BlurbenchError, DataFormatError, DataMissingError
from ..io import list_images, read_rgb
from .stlpips import StlpipsUnavailable, st_lpips_distance, stlpips_status
from ..ssim import (SSIM_K1, SSIM_K2, SSIM_MIN_SIZE, SSIM_SIGMA, SSIM_TRUNCATE,  # noqa: F401  (re-exported)
                    _as_float_image, _blur_matrix, _gaussian_blur, _gaussian_taps, _resolve, _ssim_chw, _ssim_map_t,
                    _symmetric_index, _to_chw_tensor, ssim, ssim_map, ssim_torch)

log = logging.getLogger(__name__)

__all__ = [
    "LpipsUnavailable", "psnr", "ssim", "ssim_map", "SSIM_MIN_SIZE", "lpips_status", "lpips_distance",
    "lpips_weights_path", "fit_exposure", "apply_exposure", "evaluate_pair", "evaluate_folders",
]

# --------------------------------------------------------------------------------------------------------------
# input checks (float images: blurbench.ssim._as_float_image)
# --------------------------------------------------------------------------------------------------------------


def _check_pair(pred: np.ndarray, gt: np.ndarray) -> None:
    if pred.shape != gt.shape:
        raise ValueError(f"pred and gt differ in shape: pred {pred.shape}, gt {gt.shape}")


def _check_mask(mask: Any, shape: tuple[int, ...]) -> np.ndarray | None:
    if mask is None:
        return None
    m = np.asarray(mask.detach().cpu().numpy() if isinstance(mask, torch.Tensor) else mask)
    if m.dtype != np.bool_:
        raise TypeError(f"mask must be a bool array [H, W] (True = valid ground truth), got dtype {m.dtype}")
    if m.shape != tuple(shape[:2]):
        raise ValueError(f"mask has shape {m.shape}, images have shape {tuple(shape)} "
                         f"(expected mask {tuple(shape[:2])})")
    if not m.any():
        raise ValueError("mask selects no pixel (no valid ground truth)")
    return m


def _masked_pixels(img: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """``[N, C]`` rows of the masked pixels (all pixels without a mask)."""
    img3 = img if img.ndim == 3 else img[:, :, None]
    return img3[mask] if mask is not None else img3.reshape(-1, img3.shape[2])


# --------------------------------------------------------------------------------------------------------------
# PSNR
# --------------------------------------------------------------------------------------------------------------


def psnr(pred: Any, gt: Any, mask: Any = None, data_range: float = 1.0) -> float:
    """Peak signal-to-noise ratio in dB: ``10 · log10(data_range² / MSE)``.

    ``pred``, ``gt``: float ``[H, W, 3]`` (or ``[H, W]``) sRGB-encoded values as stored, in [0, 1] (code / 255).
    ``mask``: optional ``[H, W] bool`` of valid ground-truth pixels; the MSE is the mean of the squared
    differences over the masked pixels and all channels (without a mask: over all pixels). Computed in float64.
    Returns ``inf`` when the (masked) images are identical. Raises ``ValueError`` naming both shapes when they
    differ, or when the mask selects nothing.
    """
    p = _as_float_image(pred, "pred")
    g = _as_float_image(gt, "gt")
    _check_pair(p, g)
    m = _check_mask(mask, p.shape)
    d = _masked_pixels(p, m) - _masked_pixels(g, m)
    mse = float(np.mean(d * d))
    if mse == 0.0:
        return math.inf
    return float(10.0 * np.log10(float(data_range) ** 2 / mse))


# --------------------------------------------------------------------------------------------------------------
# SSIM
# --------------------------------------------------------------------------------------------------------------

# SSIM lives in blurbench.ssim (a floor module the rasteriser and the mapping loss import without the
# evaluation harness); it is re-exported here: ssim, ssim_map, ssim_torch, SSIM_*.


# --------------------------------------------------------------------------------------------------------------
# LPIPS (optional)
# --------------------------------------------------------------------------------------------------------------

# torchvision's ImageNet backbone checkpoints, as torch.hub caches them under $TORCH_HOME/hub/checkpoints.
_LPIPS_BACKBONES = {
    "alex": "alexnet-owt-7be5be79.pth",
    "vgg": "vgg16-397923af.pth",
    "squeeze": "squeezenet1_1-b8a52dc0.pth",
}


class LpipsUnavailable(BlurbenchError):
    """LPIPS cannot be computed here: the ``lpips`` package (or torchvision) or the backbone weights are missing.

    The message names what is missing and where it goes."""


def lpips_weights_path(net: str = "alex") -> Path:
    """Where the backbone weights of ``net`` must be: ``$TORCH_HOME/hub/checkpoints/<file>``
    (``TORCH_HOME`` defaults to ``$XDG_CACHE_HOME/torch``, i.e. ``~/.cache/torch``; as ``torch.hub.get_dir()``)."""
    if net not in _LPIPS_BACKBONES:
        raise ValueError(f"unknown LPIPS network {net!r} (expected one of {sorted(_LPIPS_BACKBONES)})")
    return Path(torch.hub.get_dir()) / "checkpoints" / _LPIPS_BACKBONES[net]


def _missing_module(name: str) -> str | None:
    """``None`` if ``name`` imports, else why not."""
    try:
        importlib.import_module(name)
    except Exception as e:  # ImportError, or a broken install raising something else
        return f"{type(e).__name__}: {e}"
    return None


def lpips_status(net: str = "alex") -> tuple[bool, str]:
    """``(available, reason)``: whether :func:`lpips_distance` can run offline, and a one-line explanation
    naming what is missing (the package to install, the weights file and its path)."""
    weights = lpips_weights_path(net)
    missing = []
    for mod, fix in (("lpips", "`pip install lpips`"),
                     ("torchvision", "`pip install torchvision` (the build matching torch)")):
        why = _missing_module(mod)
        if why is not None:
            missing.append(f"the Python package '{mod}' is not importable ({why}); install it with {fix}")
    if not weights.is_file():
        missing.append(f"the {net} backbone weights are not on disk: put {_LPIPS_BACKBONES[net]} at {weights} "
                       "(torchvision downloads it there when online; set TORCH_HOME to use another folder)")
    if missing:
        return False, "LPIPS unavailable: " + "; ".join(missing)
    return True, f"LPIPS ({net}) available, backbone weights {weights}"


@functools.lru_cache(maxsize=4)
def _lpips_model(net: str, device: str) -> torch.nn.Module:
    import lpips  # optional dependency, imported only when used

    return lpips.LPIPS(net=net, verbose=False).eval().to(device)


def lpips_distance(pred: Any, gt: Any, net: str = "alex", *, device: str | torch.device | None = None) -> float:
    """LPIPS distance (Zhang et al. 2018; 0 = identical, larger = more different) with the ``net`` backbone.

    ``pred``, ``gt``: float ``[H, W, 3]`` sRGB-encoded values in [0, 1] (numpy or torch); they are mapped to
    [-1, 1] (``2x − 1``) as ``lpips`` expects. Raises :class:`LpipsUnavailable` (see :func:`lpips_status`)
    when the ``lpips`` package, torchvision or the backbone weights are missing — never a made-up number.
    """
    ok, reason = lpips_status(net)
    if not ok:
        raise LpipsUnavailable(reason)
    dev, _ = _resolve(device, None)
    x = _to_chw_tensor(pred, "pred", dev, torch.float32)  # [3, 1, H, W]
    y = _to_chw_tensor(gt, "gt", dev, torch.float32)
    if x.shape != y.shape or x.shape[0] != 3:
        raise ValueError(f"LPIPS needs two [H, W, 3] images of the same shape: pred {tuple(np.shape(pred))}, "
                         f"gt {tuple(np.shape(gt))}")
    x = x.permute(1, 0, 2, 3) * 2.0 - 1.0  # [1, 3, H, W] in [-1, 1]
    y = y.permute(1, 0, 2, 3) * 2.0 - 1.0
    with torch.no_grad():
        d = _lpips_model(net, str(dev))(x, y)
    return float(d.reshape(-1)[0])


# --------------------------------------------------------------------------------------------------------------
# exposure compensation
# --------------------------------------------------------------------------------------------------------------


def fit_exposure(pred: Any, gt: Any, mask: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel affine exposure ``gt ≈ a·pred + b`` by least squares over the masked pixels (closed form).

    ``pred``, ``gt``: float ``[H, W, 3]`` sRGB-encoded values in [0, 1]; ``mask``: optional ``[H, W] bool``
    of valid ground truth. For each channel ``a = cov(pred, gt) / var(pred)``, ``b = mean(gt) − a·mean(pred)``
    (float64). A channel where ``pred`` is constant over the mask has no unique slope: it gets ``a = 1`` and
    the offset ``b = mean(gt) − mean(pred)``. Returns ``(a, b)``, each ``[C]`` float64.
    """
    p = _as_float_image(pred, "pred")
    g = _as_float_image(gt, "gt")
    _check_pair(p, g)
    m = _check_mask(mask, p.shape)
    P = _masked_pixels(p, m)
    G = _masked_pixels(g, m)
    mp, mg = P.mean(axis=0), G.mean(axis=0)
    dp, dg = P - mp, G - mg
    var = np.einsum("nc,nc->c", dp, dp)
    cov = np.einsum("nc,nc->c", dp, dg)
    degenerate = var <= P.shape[0] * 1e-24  # standard deviation below 1e-12: constant
    a = np.where(degenerate, 1.0, cov / np.where(degenerate, 1.0, var))
    b = mg - a * mp
    return a, b


def apply_exposure(pred: Any, a: Any, b: Any) -> np.ndarray:
    """``clip(a·pred + b, 0, 1)`` per channel: ``pred`` float ``[H, W, C]`` in [0, 1], ``a``, ``b`` ``[C]``
    (from :func:`fit_exposure`). Returns float64 ``[H, W, C]``."""
    p = _as_float_image(pred, "pred")
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    b = np.asarray(b, dtype=np.float64).reshape(-1)
    if p.ndim == 3 and (a.size != p.shape[2] or b.size != p.shape[2]):
        raise ValueError(f"exposure has {a.size} gains and {b.size} offsets for an image of {p.shape[2]} channels")
    return np.clip(p * a + b, 0.0, 1.0)


# --------------------------------------------------------------------------------------------------------------
# pairs and folders
# --------------------------------------------------------------------------------------------------------------


def evaluate_pair(pred_u8: np.ndarray, gt_u8: np.ndarray, mask: Any = None, exposure_compensation: bool = False,
                  *, compute_lpips: bool = True, lpips_net: str = "alex", compute_st_lpips: bool = False,
                  st_lpips_net: str = "alex", device: str | torch.device | None = None) -> dict[str, Any]:
    """Metrics of one rendering against its ground truth.

    ``pred_u8``, ``gt_u8``: ``[H, W, 3] uint8`` sRGB codes as stored (RGB); they are scaled to [0, 1] (÷255),
    no linearisation. ``mask``: optional ``[H, W] bool`` of valid ground truth (PSNR and the exposure fit use
    it; SSIM and LPIPS see the whole image). With ``exposure_compensation`` the rendering is first mapped by
    the per-channel affine :func:`fit_exposure` (then clipped to [0, 1]).

    Returns ``{"psnr_db", "ssim", "lpips"}`` (``lpips`` is ``None`` when unavailable or ``compute_lpips`` is
    false), plus ``"st_lpips"`` (shift-tolerant LPIPS, ``None`` when unavailable) with ``compute_st_lpips``, plus
    ``"exposure": {"a": [3], "b": [3]}`` when compensated.
    """
    for name, img in (("pred_u8", pred_u8), ("gt_u8", gt_u8)):
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"{name} must be an [H, W, 3] uint8 array, got "
                             f"{getattr(img, 'dtype', type(img).__name__)} {getattr(img, 'shape', '')}")
    if pred_u8.shape != gt_u8.shape:
        raise ValueError(f"pred and gt differ in shape: pred {pred_u8.shape}, gt {gt_u8.shape}")
    pred = pred_u8.astype(np.float64) / 255.0
    gt = gt_u8.astype(np.float64) / 255.0
    out: dict[str, Any] = {}
    if exposure_compensation:
        a, b = fit_exposure(pred, gt, mask)
        pred = apply_exposure(pred, a, b)
        out["exposure"] = {"a": a.tolist(), "b": b.tolist()}
    lp = None
    if compute_lpips:
        try:
            lp = lpips_distance(pred, gt, lpips_net, device=device)
        except LpipsUnavailable:
            lp = None
    if compute_st_lpips:
        from .stlpips import MIN_SIZE

        try:
            if min(pred.shape[:2]) < MIN_SIZE[st_lpips_net]:
                raise StlpipsUnavailable(f"the image ({pred.shape[1]}x{pred.shape[0]}) is smaller than the "
                                         f"{MIN_SIZE[st_lpips_net]} px per side the network needs")
            out["st_lpips"] = st_lpips_distance(pred, gt, st_lpips_net, device=device)
        except StlpipsUnavailable:
            out["st_lpips"] = None
    return {"psnr_db": psnr(pred, gt, mask), "ssim": ssim(pred, gt, device=device), "lpips": lp, **out}


_PAIR_EXTENSIONS = (".png", ".jpg", ".jpeg")


def _by_stem(folder: Path, what: str) -> dict[str, Path]:
    if not folder.is_dir():
        raise DataMissingError(f"{what} folder not found: {folder}")
    found: dict[str, Path] = {}
    for p in list_images(folder):
        if p.suffix.lower() not in _PAIR_EXTENSIONS:
            continue
        if p.stem in found:
            raise DataFormatError(p, f"two {what} images share the name '{p.stem}': "
                                     f"{found[p.stem].name} and {p.name}", expected="one image per name (PNG or JPG)")
        found[p.stem] = p
    return found


def _listing(names: Iterable[str], limit: int = 10) -> str:
    names = list(names)
    shown = ", ".join(names[:limit])
    return shown + (f", ... ({len(names) - limit} more)" if len(names) > limit else "")


def evaluate_folders(renders_dir: str | Path, gt_dir: str | Path, exposure_compensation: bool = False,
                     names: Iterable[str] | None = None, *, lpips_net: str = "alex",
                     device: str | torch.device | None = None, perceptual: bool = True) -> dict[str, Any]:
    """Evaluate every rendering in ``renders_dir`` against the ground-truth image of the same stem in ``gt_dir``.

    Files are PNG/JPG (``.png``, ``.jpg``, ``.jpeg``), matched by stem (``000123.png`` ↔ ``000123.jpg``), read
    with :func:`blurbench.io.read_rgb` (sRGB codes as stored). ``names``: optional stems to evaluate (e.g. the
    keyframes); without it, every rendering. No masks: all pixels count.

    Raises :class:`DataMissingError` when a folder is missing, nothing is to be evaluated, a rendering has no
    ground truth, or a requested name has no rendering (listing them); ground-truth images without a rendering
    are only a warning (logged, and listed in ``gt_without_render``). Raises :class:`DataFormatError` naming
    both files when a rendering and its ground truth differ in size.

    Returns ``{"renders_dir", "gt_dir", "exposure_compensation", "count", "rows": [{"name", "render", "gt",
    "psnr_db", "ssim", "lpips", "st_lpips"[, "exposure"]}], "mean": {"psnr_db", "ssim", "lpips", "st_lpips"},
    "lpips_note", "st_lpips_note", "gt_without_render"}``. Means are plain averages of the per-image values (PSNR:
    of the dB values; ``inf`` if any image is identical); ``mean["lpips"]`` / ``mean["st_lpips"]`` are ``None``
    when LPIPS / ST-LPIPS (AlexNet, :mod:`blurbench.evaluation.stlpips`) is unavailable, and ``lpips_note`` /
    ``st_lpips_note`` (from :func:`lpips_status` / ``stlpips_status``, checked once) say why. ``perceptual=False``
    skips LPIPS and ST-LPIPS (PSNR and SSIM only).
    """
    renders_dir, gt_dir = Path(renders_dir), Path(gt_dir)
    renders = _by_stem(renders_dir, "renders")
    gts = _by_stem(gt_dir, "ground-truth")
    if names is not None:
        wanted = [str(n) for n in names]
        missing_renders = [n for n in wanted if n not in renders]
        if missing_renders:
            raise DataMissingError(f"{len(missing_renders)} requested image(s) have no rendering in {renders_dir}: "
                                   f"{_listing(missing_renders)}")
    else:
        wanted = list(renders)
    if not wanted:
        raise DataMissingError(f"no renderings (PNG/JPG) to evaluate in {renders_dir}")
    no_gt = [n for n in wanted if n not in gts]
    if no_gt:
        raise DataMissingError(f"{len(no_gt)} rendering(s) in {renders_dir} have no ground truth of the same name "
                               f"in {gt_dir}: {_listing(no_gt)}",
                               hint="render only frames that have ground truth, or pass the keyframe names")
    gt_only = [n for n in gts if n not in renders] if names is None else []
    if gt_only:
        log.warning("%d ground-truth image(s) in %s have no rendering in %s: %s", len(gt_only), gt_dir, renders_dir,
                    _listing(gt_only))

    lpips_ok, lpips_note = lpips_status(lpips_net) if perceptual else (False, "not computed (perceptual=False)")
    st_ok, st_note = stlpips_status("alex") if perceptual else (False, "not computed (perceptual=False)")
    rows = []
    for n in wanted:
        rp, gp = renders[n], gts[n]
        pred, gt = read_rgb(rp), read_rgb(gp)
        if pred.shape != gt.shape:
            raise DataFormatError(rp, f"rendering is {pred.shape[1]}x{pred.shape[0]} but its ground truth {gp} is "
                                      f"{gt.shape[1]}x{gt.shape[0]}", expected="the same size as the ground truth")
        m = evaluate_pair(pred, gt, exposure_compensation=exposure_compensation, compute_lpips=lpips_ok,
                          lpips_net=lpips_net, compute_st_lpips=st_ok, device=device)
        m.setdefault("st_lpips", None)
        rows.append({"name": n, "render": str(rp), "gt": str(gp), **m})

    def mean(key: str) -> float | None:
        vals = [r[key] for r in rows]
        return None if any(v is None for v in vals) else float(np.mean(vals))

    if st_ok and mean("st_lpips") is None:
        small = [r["name"] for r in rows if r["st_lpips"] is None]
        st_note = f"ST-LPIPS unavailable: image(s) smaller than the network's minimum size: {_listing(small)}"

    return {
        "renders_dir": str(renders_dir),
        "gt_dir": str(gt_dir),
        "exposure_compensation": bool(exposure_compensation),
        "count": len(rows),
        "rows": rows,
        "mean": {"psnr_db": mean("psnr_db"), "ssim": mean("ssim"), "lpips": mean("lpips"),
                 "st_lpips": mean("st_lpips")},
        "lpips_note": lpips_note,
        "st_lpips_note": st_note,
        "gt_without_render": gt_only,
    }

"""A camera and depth-sensor model for synthesis: what a real RGB-D sensor does to the ideal images.

Every effect is one option of :class:`SensorConfig` (unit and default in its help text), applied by one function
here and tested against its definition. The ideal inputs are the linear-light colour average over the exposure
and the depth of the latent sub-frames; the outputs are what the files hold.

Depth (a structured-light / ToF sensor like the Kinect; order of application)
    1. **Exposure integration** (``depth_integration="exposure"``): the sensor integrates over the exposure too, so
       the depth of a blurred frame is the mean of the valid sub-frame depths (mixed depths where an edge moves
       during the exposure); ``"mid"`` writes the sharp mid-exposure depth. ``depth_time_offset_s`` shifts the
       depth exposure in time against the colour one (unsynchronised sensors).
    2. **Misregistration** (``depth_registration_t_m``, ``depth_registration_deg``): the depth camera sits at a
       small rigid offset ``T_c_d`` from the colour camera that the files pretend is the identity; the depth image
       is the one the offset camera sees (z-buffered re-projection, :func:`misregister_depth`).
    3. **Range** ``[depth_min_m, depth_max_m]``: outside, depth is 0 (invalid).
    4. **Projector shadows** (``depth_shadow_baseline_m`` b): a projector offset by b along the camera's x axis
       cannot illuminate background next to a foreground edge; those pixels are invalid. A pixel at column u
       projects to projector column ``u_p = u − f·b/z``; it is shadowed when a pixel to its right in the same row
       (for b > 0) projects to a smaller ``u_p``, so the shadow beside a foreground edge is ``f·b·(1/z_fg − 1/z_bg)``
       pixels wide (:func:`projector_shadow_mask`).
    5. **Edge dropouts** (``depth_edge_dropout`` p): pixels on a depth discontinuity (a 4-neighbour differs by more
       than ``EDGE_REL_STEP`` of the depth) are invalid with probability p (mixed-pixel rejection).
    6. **Grazing angles** (``depth_max_incidence_deg``): invalid where the angle between the viewing ray and the
       surface normal (from the back-projected neighbours) exceeds it.
    7. **Dark surfaces** (``depth_dark_threshold``): invalid where the sharp linear luminance is below it (too little
       reflected light; visible luminance stands in for the infrared reflectance).
    8. **Axial noise and disparity quantisation**, in inverse depth ρ = 1/z (the sensor measures disparity
       ``f·b·ρ``): ``ρ̃ = round((ρ + n) / q) · q``, ``n ~ N(0, σ_ρ²)`` optionally correlated over
       ``depth_noise_corr_px`` pixels. To first order ``σ_z = σ_ρ · z²`` (``depth_noise`` is the Kinect's
       σ_z/z² ≈ 1.4e-3 /m) and the depth steps are ``q · z²`` (``depth_quantisation`` q; 1/8 px of disparity at
       f·b = 585 px × 0.075 m is 2.85e-3 /m).

Colour (in linear light before the response; the ideal blurred image ``B`` and the sharp latent ``S``)
    ``y = V(r) · g_i · B``, then Poisson–Gaussian noise with the gain (``Var = g·a·y + b²``: a brighter gain
    amplifies the shot noise), clipping to [0, 1], and the camera response curve (``response``): ``srgb`` (IEC
    61966-2-1, what readers assume) or ``gamma`` (``y^(1/γ)``, ``response_gamma``). ``V(r) = 1 − v·r²`` is the
    vignetting (``vignetting`` v: the light lost in the image corners, r = 1 there). ``g_i`` is the per-frame gain:
    1, or with ``auto_exposure`` a controller that meters the previous frame's mean luminance ``m`` and moves the
    log gain by ``ae_speed`` of the way to the target, ``log g_{i+1} = log g_i + s·(log t − log m_i)``, clamped to
    ``[1/ae_max_gain, ae_max_gain]`` (:func:`auto_exposure_gains`). The sharp ground truth passes through the same
    vignetting, gain and response, without blur or noise: what this camera would record with an instantaneous
    exposure.

Presets (``preset``): ``none`` (an ideal sensor: every effect off; depth still integrated over the exposure) and
``kinect`` (a Kinect-v1-like RGB-D camera; the values of :data:`PRESETS`). An option left unset takes its preset's
value; the manifest records the resolved values.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..color import LUMA_WEIGHTS, linear_to_srgb8
from ..errors import ConfigError

EDGE_REL_STEP = 0.05
"""A depth discontinuity: a 4-neighbour differing by more than 5 % of the pixel's depth."""
DEPTH_INTEGRATION = ("exposure", "mid")
RESPONSES = ("srgb", "gamma")


def _f(default, help_text: str):
    return field(default=default, metadata={"help": help_text})


@dataclass
class SensorConfig:
    """Options of the sensor model (unset: the preset's value, see :data:`PRESETS`)."""

    preset: str = _f("none", "sensor preset: none (ideal: every effect off) | kinect (Kinect-v1-like RGB-D: depth "
                             "noise, quantisation, range, shadows, dropouts, vignetting, gamma response, "
                             "auto-exposure); any option below overrides its preset value")
    depth_integration: str | None = _f(None, "depth of a blurred frame: exposure (mean of the sub-frames' depths: "
                                             "mixed depths at moving edges, as a sensor integrating over the "
                                             "exposure) | mid (the sharp mid-exposure depth)")
    depth_time_offset_s: float | None = _f(None, "depth exposure shifted by this many seconds against the colour "
                                                 "exposure (unsynchronised sensors)")
    depth_registration_t_m: tuple[float, ...] | None = _f(None, "depth camera position in the colour camera frame "
                                                                "(x, y, z metres) that the files pretend is 0: "
                                                                "colour-depth misregistration")
    depth_registration_deg: tuple[float, ...] | None = _f(None, "depth camera rotation against the colour camera "
                                                                "(rotation vector x, y, z in degrees)")
    depth_min_m: float | None = _f(None, "closest measurable depth (metres; closer: invalid)")
    depth_max_m: float | None = _f(None, "farthest measurable depth (metres; farther: invalid)")
    depth_shadow_baseline_m: float | None = _f(None, "projector offset along the camera x axis (metres; 0: no "
                                                     "projector shadows)")
    depth_edge_dropout: float | None = _f(None, "probability that a pixel on a depth discontinuity is invalid "
                                                "(0..1)")
    depth_max_incidence_deg: float | None = _f(None, "largest angle between viewing ray and surface normal that "
                                                     "still returns depth (degrees; 90: no limit)")
    depth_dark_threshold: float | None = _f(None, "surfaces darker than this linear luminance return no depth "
                                                  "(0..1; 0: none)")
    depth_noise: float | None = _f(None, "axial depth noise as noise in inverse depth, σ_ρ (1/m): σ_z ≈ σ_ρ·z² "
                                         "(Kinect ≈ 1.4e-3; 0: none)")
    depth_noise_corr_px: float | None = _f(None, "lateral correlation of the depth noise: Gaussian σ in pixels "
                                                 "(0: independent pixels)")
    depth_quantisation: float | None = _f(None, "inverse-depth (disparity) quantisation step q (1/m): depth steps "
                                                "of q·z² (Kinect 1/8 px disparity ≈ 2.85e-3; 0: none)")
    vignetting: float | None = _f(None, "fraction of the light lost in the image corners, V(r) = 1 − v·r² "
                                        "(0..1; 0: none)")
    response: str | None = _f(None, "camera response curve from linear light to the 8-bit codes: srgb | gamma")
    response_gamma: float | None = _f(None, "response=gamma: the exponent γ of y^(1/γ)")
    auto_exposure: bool | None = _f(None, "per-frame gain from an auto-exposure controller that meters the previous "
                                          "frame")
    ae_target: float | None = _f(None, "auto-exposure: target mean linear luminance (0..1)")
    ae_speed: float | None = _f(None, "auto-exposure: fraction of the log-brightness error corrected per frame "
                                      "(0..1)")
    ae_max_gain: float | None = _f(None, "auto-exposure: gains are clamped to [1/max, max]")

    def __post_init__(self):
        if self.preset not in PRESETS:
            raise ConfigError(f"sensor preset must be one of {', '.join(PRESETS)}, not {self.preset!r}")

    def resolved(self) -> "SensorConfig":
        """A copy with every unset option taken from the preset, validated."""
        base = PRESETS[self.preset]
        vals = {f.name: (getattr(self, f.name) if getattr(self, f.name) is not None else base[f.name])
                for f in dataclasses.fields(self) if f.name != "preset"}
        out = SensorConfig(preset=self.preset, **vals)
        out._validate()
        return out

    def _validate(self) -> None:
        def bad(msg: str):
            raise ConfigError(f"sensor: {msg}")

        if self.depth_integration not in DEPTH_INTEGRATION:
            bad(f"depth_integration must be one of {', '.join(DEPTH_INTEGRATION)}, not {self.depth_integration!r}")
        if self.response not in RESPONSES:
            bad(f"response must be one of {', '.join(RESPONSES)}, not {self.response!r}")
        for name in ("depth_registration_t_m", "depth_registration_deg"):
            if len(getattr(self, name)) != 3:
                bad(f"{name} needs three values (x, y, z), got {getattr(self, name)!r}")
        if not 0 <= self.depth_min_m < self.depth_max_m:
            bad(f"need 0 <= depth_min_m < depth_max_m, got {self.depth_min_m}, {self.depth_max_m}")
        for name in ("depth_edge_dropout", "vignetting", "depth_dark_threshold", "ae_target", "ae_speed"):
            if not 0 <= getattr(self, name) <= 1:
                bad(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        for name in ("depth_noise", "depth_noise_corr_px", "depth_quantisation"):
            if getattr(self, name) < 0:
                bad(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.depth_max_incidence_deg <= 90:
            bad(f"depth_max_incidence_deg must lie in (0, 90], got {self.depth_max_incidence_deg}")
        if not self.response_gamma > 0:
            bad(f"response_gamma must be > 0, got {self.response_gamma}")
        if not self.ae_max_gain >= 1:
            bad(f"ae_max_gain must be >= 1, got {self.ae_max_gain}")
        if self.auto_exposure and self.ae_target <= 0:
            bad("ae_target must be > 0 with auto_exposure")

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly: tuples as lists, an infinite range limit as None (no limit)."""
        def plain(v):
            if isinstance(v, tuple):
                return list(v)
            return None if isinstance(v, float) and not math.isfinite(v) else v

        return {f.name: plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    # what the pipeline asks
    @property
    def has_depth_effects(self) -> bool:
        return (self.depth_time_offset_s != 0 or any(self.depth_registration_t_m) or any(self.depth_registration_deg)
                or self.depth_min_m > 0 or math.isfinite(self.depth_max_m) or self.depth_shadow_baseline_m != 0
                or self.depth_edge_dropout > 0 or self.depth_max_incidence_deg < 90 or self.depth_dark_threshold > 0
                or self.depth_noise > 0 or self.depth_quantisation > 0)


_IDEAL: dict[str, Any] = {
    "depth_integration": "exposure", "depth_time_offset_s": 0.0, "depth_registration_t_m": (0.0, 0.0, 0.0),
    "depth_registration_deg": (0.0, 0.0, 0.0), "depth_min_m": 0.0, "depth_max_m": math.inf,
    "depth_shadow_baseline_m": 0.0, "depth_edge_dropout": 0.0, "depth_max_incidence_deg": 90.0,
    "depth_dark_threshold": 0.0, "depth_noise": 0.0, "depth_noise_corr_px": 0.0, "depth_quantisation": 0.0,
    "vignetting": 0.0, "response": "srgb", "response_gamma": 2.2, "auto_exposure": False, "ae_target": 0.18,
    "ae_speed": 0.25, "ae_max_gain": 4.0,
}
PRESETS: dict[str, dict[str, Any]] = {
    "none": _IDEAL,
    # Kinect v1: 0.4-4.5 m, σ_z ≈ 1.4e-3 z² m (Khoshelham & Elberink 2012), 1/8 px disparity steps, projector 7.5 cm
    # beside the IR camera, mixed-pixel and grazing-angle dropouts; a webcam-like colour camera with vignetting, a
    # plain gamma response and auto-exposure
    "kinect": {**_IDEAL, "depth_min_m": 0.4, "depth_max_m": 4.5, "depth_shadow_baseline_m": 0.075,
               "depth_edge_dropout": 0.5, "depth_max_incidence_deg": 80.0, "depth_dark_threshold": 0.01,
               "depth_noise": 1.4e-3, "depth_noise_corr_px": 1.0, "depth_quantisation": 2.85e-3,
               "vignetting": 0.25, "response": "gamma", "response_gamma": 2.2, "auto_exposure": True},
}


# ----------------------------------------------------------------------------------------------------------------
# depth


def integrate_depth(depths_m: list[np.ndarray], min_valid_fraction: float = 0.5) -> np.ndarray:
    """Mean of the valid (> 0) values of ``depths_m`` (sub-frame depths ``[H, W]``, metres) per pixel; 0 where fewer
    than ``min_valid_fraction`` of them are valid."""
    stack = np.stack([np.asarray(d, dtype=np.float64) for d in depths_m], 0)
    valid = stack > 0
    n = valid.sum(0)
    mean = np.where(valid, stack, 0.0).sum(0) / np.maximum(n, 1)
    return np.where(n >= min_valid_fraction * len(depths_m), mean, 0.0).astype(np.float32)


def registration_transform(t_m: tuple[float, ...], rot_deg: tuple[float, ...]) -> np.ndarray:
    """``T_c_d`` [4, 4]: the depth camera in the colour camera frame (rotation vector in degrees, translation m)."""
    import cv2  # here, not at the top: SensorConfig is imported by `blurbench --help`, which needs no OpenCV

    R, _ = cv2.Rodrigues(np.radians(np.asarray(rot_deg, dtype=np.float64)).reshape(3, 1))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t_m, dtype=np.float64)
    return T


def misregister_depth(depth_m: np.ndarray, K: np.ndarray, T_c_d: np.ndarray) -> np.ndarray:
    """The depth image ``[H, W]`` a depth camera at ``T_c_d`` (in the colour frame, same intrinsics ``K``) sees of the
    surfaces of ``depth_m`` (colour frame): z-buffered re-projection; one-pixel cracks between valid neighbours at
    similar depth are closed with their mean."""
    import torch

    from .warp import forward_warp

    H, W = depth_m.shape
    d = torch.from_numpy(np.ascontiguousarray(depth_m, dtype=np.float32))
    Kt = torch.as_tensor(K, dtype=torch.float64)
    T_d_c = torch.as_tensor(np.linalg.inv(T_c_d), dtype=torch.float64)
    _, dz, _ = forward_warp(d[..., None], d, Kt, Kt, T_d_c)
    out = dz.numpy().astype(np.float32)
    for axis in (0, 1):  # close cracks: a hole between two valid neighbours of similar depth
        a, b = np.roll(out, 1, axis), np.roll(out, -1, axis)
        crack = (out == 0) & (a > 0) & (b > 0) & (np.abs(a - b) <= EDGE_REL_STEP * np.minimum(a, b))
        if axis == 0:
            crack[0], crack[-1] = False, False
        else:
            crack[:, 0], crack[:, -1] = False, False
        out = np.where(crack, 0.5 * (a + b), out)
    return out


def projector_shadow_mask(depth_m: np.ndarray, fx_px: float, baseline_m: float, tol_px: float = 0.25) -> np.ndarray:
    """``bool [H, W]``: pixels the projector, offset by ``baseline_m`` along the camera x axis (same focal length
    ``fx_px``), cannot see. A pixel at column u with depth z lands on projector column ``u_p = u − fx·b/z``; for
    b > 0 it is shadowed when some valid pixel to its right in the same row lands more than ``tol_px`` to the left
    of it in the projector (its ray passes in front), for b < 0 mirrored. Invalid pixels cast no shadow."""
    d = np.asarray(depth_m, dtype=np.float64)
    if baseline_m == 0:
        return np.zeros(d.shape, dtype=bool)
    flip = baseline_m < 0
    if flip:
        d = d[:, ::-1]
    H, W = d.shape
    u = np.arange(W, dtype=np.float64)[None, :]
    with np.errstate(divide="ignore"):
        up = np.where(d > 0, u - fx_px * abs(baseline_m) / d, np.inf)
    # suffix minimum over the pixels strictly to the right
    suffix = np.minimum.accumulate(up[:, ::-1], axis=1)[:, ::-1]
    right_min = np.concatenate([suffix[:, 1:], np.full((H, 1), np.inf)], axis=1)
    shadow = (d > 0) & (right_min < up - tol_px)
    return shadow[:, ::-1] if flip else shadow


def depth_edge_mask(depth_m: np.ndarray, rel_step: float = EDGE_REL_STEP) -> np.ndarray:
    """``bool [H, W]``: valid pixels with a valid 4-neighbour whose depth differs by more than ``rel_step`` of theirs."""
    d = np.asarray(depth_m, dtype=np.float64)
    p = np.pad(d, 1, mode="edge")
    edge = np.zeros(d.shape, dtype=bool)
    for nb in (p[1:-1, 2:], p[1:-1, :-2], p[2:, 1:-1], p[:-2, 1:-1]):
        edge |= (nb > 0) & (np.abs(nb - d) > rel_step * d)
    return edge & (d > 0)


def incidence_angle_deg(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``[H, W]`` angle (degrees) between each pixel's viewing ray and the surface normal from the cross product of
    the back-projected central differences; NaN where a neighbour is invalid or across a depth edge."""
    d = np.asarray(depth_m, dtype=np.float64)
    H, W = d.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    X = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], -1)
    P = np.pad(X, ((1, 1), (1, 1), (0, 0)), mode="edge")
    dx = P[1:-1, 2:] - P[1:-1, :-2]
    dy = P[2:, 1:-1] - P[:-2, 1:-1]
    n = np.cross(dx, dy)
    nn = np.linalg.norm(n, axis=-1)
    ray = X / np.maximum(np.linalg.norm(X, axis=-1, keepdims=True), 1e-12)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.abs((n * ray).sum(-1)) / nn
    ang = np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))
    pd = np.pad(d, 1, mode="constant")
    ok = (d > 0) & (pd[1:-1, 2:] > 0) & (pd[1:-1, :-2] > 0) & (pd[2:, 1:-1] > 0) & (pd[:-2, 1:-1] > 0) & (nn > 0)
    ok &= ~depth_edge_mask(d, 4 * EDGE_REL_STEP)
    return np.where(ok, ang, np.nan)


def correlated_normal(shape: tuple[int, int], sigma_px: float, rng: np.random.Generator) -> np.ndarray:
    """Standard normal noise ``[H, W]`` with a Gaussian lateral correlation of ``sigma_px`` pixels (white noise
    filtered by a normalised Gaussian and divided by the kernel's L2 norm, so the per-pixel variance stays 1)."""
    n = rng.standard_normal(shape)
    if sigma_px <= 0:
        return n
    import cv2

    r = max(1, int(math.ceil(3 * sigma_px)))
    k = cv2.getGaussianKernel(2 * r + 1, sigma_px).astype(np.float64)[:, 0]
    out = cv2.sepFilter2D(n, cv2.CV_64F, k, k, borderType=cv2.BORDER_REFLECT_101)
    return out / float(np.sum(k * k))  # ||k ⊗ k||₂ = ||k||₂²


def inverse_depth_noise(depth_m: np.ndarray, sigma_inv_m: float, step_inv_m: float, rng: np.random.Generator,
                        corr_px: float = 0.0) -> np.ndarray:
    """Axial noise and disparity quantisation in inverse depth: ``ρ̃ = round((1/z + σ·n) / q)·q``, ``z̃ = 1/ρ̃``
    (0 where the input is invalid or ρ̃ ≤ 0). ``sigma_inv_m`` σ and ``step_inv_m`` q in 1/m (0: off)."""
    d = np.asarray(depth_m, dtype=np.float64)
    valid = d > 0
    rho = np.where(valid, 1.0 / np.where(valid, d, 1.0), 0.0)
    if sigma_inv_m > 0:
        rho = rho + sigma_inv_m * correlated_normal(d.shape, corr_px, rng)
    if step_inv_m > 0:
        rho = np.round(rho / step_inv_m) * step_inv_m
    ok = valid & (rho > 0)
    return np.where(ok, 1.0 / np.where(ok, rho, 1.0), 0.0).astype(np.float32)


def apply_depth_sensor(depth_m: np.ndarray, luminance_linear: np.ndarray | None, K: np.ndarray, cfg: SensorConfig,
                       rng: np.random.Generator) -> tuple[np.ndarray, dict[str, float]]:
    """Steps 2–8 of the module docstring on ``depth_m [H, W]`` (colour frame, metres, 0 = invalid, already integrated
    over the exposure); ``luminance_linear [H, W]`` of the sharp frame for the dark-surface test (None: skipped).
    Returns the depth and the fraction of pixels each step invalidated (for the manifest)."""
    d = np.array(depth_m, dtype=np.float32)
    lost: dict[str, float] = {}

    def drop(name: str, mask: np.ndarray) -> None:
        nonlocal d
        m = mask & (d > 0)
        lost[name] = float(m.mean())
        d = np.where(m, 0.0, d).astype(np.float32)

    if any(cfg.depth_registration_t_m) or any(cfg.depth_registration_deg):
        before = float((d > 0).mean())
        d = misregister_depth(d, K, registration_transform(cfg.depth_registration_t_m, cfg.depth_registration_deg))
        lost["misregistration"] = max(0.0, before - float((d > 0).mean()))
    drop("range", (d < cfg.depth_min_m) | (d > cfg.depth_max_m))
    if cfg.depth_shadow_baseline_m:
        drop("shadow", projector_shadow_mask(d, float(K[0, 0]), cfg.depth_shadow_baseline_m))
    if cfg.depth_edge_dropout > 0:
        drop("edge", depth_edge_mask(d) & (rng.random(d.shape) < cfg.depth_edge_dropout))
    if cfg.depth_max_incidence_deg < 90:
        with np.errstate(invalid="ignore"):
            drop("grazing", incidence_angle_deg(d, K) > cfg.depth_max_incidence_deg)
    if cfg.depth_dark_threshold > 0 and luminance_linear is not None:
        drop("dark", np.asarray(luminance_linear) < cfg.depth_dark_threshold)
    if cfg.depth_noise > 0 or cfg.depth_quantisation > 0:
        d = inverse_depth_noise(d, cfg.depth_noise, cfg.depth_quantisation, rng, cfg.depth_noise_corr_px)
    return d, lost


# ----------------------------------------------------------------------------------------------------------------
# colour


def luminance(rgb_linear: np.ndarray) -> np.ndarray:
    """``[H, W]`` linear luminance (Rec. 709 weights) of ``[H, W, 3]`` linear RGB."""
    return np.asarray(rgb_linear, dtype=np.float32) @ np.asarray(LUMA_WEIGHTS, dtype=np.float32)


def vignetting_map(height: int, width: int, strength: float, cx: float | None = None,
                   cy: float | None = None) -> np.ndarray:
    """``V(r) = 1 − v·r²`` ``[H, W]`` float32, r the distance from the principal point ``(cx, cy)`` (default: the image
    centre) divided by the distance to the farthest image corner."""
    cx = (width - 1) / 2.0 if cx is None else cx
    cy = (height - 1) / 2.0 if cy is None else cy
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    rmax2 = max((cx - a) ** 2 + (cy - b) ** 2 for a in (0, width - 1) for b in (0, height - 1))
    r2 = ((x - cx) ** 2 + (y - cy) ** 2) / rmax2
    return (1.0 - strength * r2).astype(np.float32)


def encode_response(y_linear: np.ndarray, cfg: SensorConfig) -> np.ndarray:
    """Linear light (clipped to [0, 1]) -> ``uint8`` codes through the camera response (``srgb`` or ``gamma``)."""
    y = np.clip(np.asarray(y_linear, dtype=np.float32), 0.0, 1.0)
    if cfg.response == "srgb":
        return linear_to_srgb8(y)
    return np.clip(np.round(255.0 * np.power(y, 1.0 / cfg.response_gamma)), 0, 255).astype(np.uint8)


def auto_exposure_gains(mean_luminance: np.ndarray, cfg: SensorConfig) -> np.ndarray:
    """Per-frame gains of the auto-exposure controller (module docstring) for the frames' mean scene luminance
    ``[N]`` (linear, before any gain); the first frame starts converged (``g_0 = t / m_0``, clamped). All ones without
    ``auto_exposure``."""
    m = np.asarray(mean_luminance, dtype=np.float64)
    if not cfg.auto_exposure or m.size == 0:
        return np.ones(m.size)
    lo, hi = -math.log(cfg.ae_max_gain), math.log(cfg.ae_max_gain)
    logt = math.log(cfg.ae_target)
    g = np.empty(m.size)
    lg = float(np.clip(logt - math.log(max(m[0], 1e-6)), lo, hi))
    for i in range(m.size):
        g[i] = math.exp(lg)
        metered = max(g[i] * m[i], 1e-6)
        lg = float(np.clip(lg + cfg.ae_speed * (logt - math.log(metered)), lo, hi))
    return g

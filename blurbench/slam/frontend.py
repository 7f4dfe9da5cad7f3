"""The blur-aware front end (BRIEF §3, paper Sec. hybrid_bundle and Algorithm 1): score every frame with the blur
detector of our study, route it to **sharp**, **deblurred** or **failed**, and give the poses that failed frames and
blur kernels need (constant-velocity extrapolation, exposure start/end poses).

Detector: a ``detector.json`` written by ``blurbench rank-metrics`` (schema ``blurbench.detector.v1``: ``metric``,
``lower_better``, ``threshold`` in the metric's own units, ``blurry_when`` ``"below"``/``"above"``); by default the
one committed in ``reports/study/detector.json`` (shipped as package data ``blurbench/data/detector_default.json``).
All decisions are taken on the polarity-normalised **sharpness** (higher = sharper): ``sharpness = score`` for a
higher-is-better metric, ``−score`` otherwise.

Threshold policies (:func:`create_threshold_policy`):

- ``fixed`` — the detector's calibrated threshold, as the paper does (its thresholds "are fixed for all
  experiments");
- ``relative`` — blurry when the sharpness falls below ``ratio`` × a high percentile of the last ``window`` frames'
  sharpness (the fixed threshold during the first ``warmup`` frames). Why: a no-reference sharpness score depends
  on the scene's content (texture, contrast, noise) as much as on blur, so a threshold calibrated on other images
  can call every frame of a low-texture room blurry, or every frame of a busy one sharp. Against the camera's own
  recent frames, the content is nearly the same and the drop in sharpness is the blur. The percentile (not the
  mean) keeps the reference at the sharp frames' level through bursts of blur: with the 90th percentile of 30
  frames, 3 sharp frames in the window are enough.

Routing (:class:`Router`, BRIEF §3): a frame the detector calls sharp is ``sharp``; a blurry one is deblurred
(:mod:`blurbench.slam.deblur`, with the per-pixel kernel from the tracker's velocity × exposure projected through
depth), then the authors' success test decides: **failed when** ``Var(∇²I_in) / Var(∇²I_deblurred) > 0.99``
(deblurring did not sharpen) **and** the detector says the input is severely blurry, else ``deblurred``. The authors
use ARNIQA-CSIQ with "blurry below 0.81" and "severe below 0.45"; for another detector the severe level is expressed
on its own scale as the same fraction of the blurry threshold, ``fail_fraction = 0.45 / 0.81 ≈ 0.556``: severe when
``sharpness < t_blurry − (1 − fail_fraction)·|t_blurry|`` (that is ``fail_fraction × t_blurry`` for a positive
higher-is-better score such as S3), or at ``fail_score`` (native units) when given. ``blur_handling``:
``"detector"`` (default), ``"off"`` (every frame sharp, nothing scored: the ablation "blur handling off") and ``"all"``
(no detector: every frame deblurred and classed ``deblurred``, since without a score the "severely blurry" half of the
failure test cannot hold — like peers that treat every frame as blurry).

Poses: ``T_wc`` camera-to-world ``[4, 4]`` float64, OpenCV axes, metres (``T_a_b`` maps frame-b points to frame a).
Images: sRGB ``uint8 [H, W, 3]`` in and out; linear light float32 inside the deblurrer.
"""

from __future__ import annotations

import collections
import dataclasses
import difflib
import json
import math
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Callable, NamedTuple, Protocol

import cv2
import numpy as np

from ..color import linear_to_srgb8, srgb8_to_linear
from ..errors import ConfigError, DataFormatError, DataMissingError
from ..geometry import extrapolate_pose, interpolate_pose, invert_T
from .deblur import Deblurrer, create_deblurrer, motion_blur_field
from .exposure import exposure_relative_poses, twist_between

DETECTOR_SCHEMA = "blurbench.detector.v1"
ARNIQA_BLURRY_THRESHOLD = 0.81
"""The authors' "blurry" level on the ARNIQA-CSIQ scale (BRIEF §3)."""
ARNIQA_FAIL_SCORE = 0.45
"""The authors' "severely blurry" level of the deblurring failure test, ARNIQA-CSIQ scale."""
DEFAULT_FAIL_FRACTION = ARNIQA_FAIL_SCORE / ARNIQA_BLURRY_THRESHOLD
"""0.45 / 0.81: the severe level as a fraction of the blurry threshold, carried over to other detectors."""
MAX_LAPLACIAN_RATIO = 0.99
"""Deblurring failed when ``Var(∇²I_in) / Var(∇²I_deblurred)`` is above this (and the frame is severely
blurry)."""
LAPLACIAN_KERNEL = np.array([[0.0, 1.0, 0.0], [1.0, -4.0, 1.0], [0.0, 1.0, 0.0]])
FRAME_CLASSES = ("sharp", "deblurred", "failed")
PENDING = "blurry"
"""The class of a frame :meth:`Router.classify` found blurry, before :meth:`Router.restore` decides."""
SUCCESS_TESTS = ("robust", "paper")
BLUR_HANDLING = ("detector", "off", "all")

_REPO_DETECTOR = Path(__file__).resolve().parents[2] / "reports" / "study" / "detector.json"
_PACKAGE_DETECTOR = "detector_default.json"


# ----------------------------------------------------------------------------------------------------------------
# detector


class Detector:
    """The blur detector of a ``detector.json``: one registered metric, its polarity and calibrated threshold.

    ``score(rgb)`` is the metric in its own units; ``sharpness(score)`` is the polarity-normalised value (higher =
    sharper); ``sharpness_threshold`` is the calibrated threshold on that scale (blurry when below).
    """

    def __init__(self, metric: str, lower_better: bool, threshold: float, blurry_when: str | None = None,
                 source: str | Path | None = None, info: dict[str, Any] | None = None, device: str = "cpu"):
        from ..metrics import MetricUnavailable, create_metric, resolve

        where = f"{source}: " if source else ""
        try:
            spec = resolve(metric)
        except ConfigError as e:
            raise ConfigError(f"{where}detector metric: {e}") from None
        if bool(lower_better) != spec.lower_better:
            raise ConfigError(f"{where}the detector says lower_better={lower_better} but metric {spec.name} has "
                              f"lower_better={spec.lower_better} in the registry (a detector.json from another "
                              "version?)")
        expect = "above" if spec.lower_better else "below"
        if blurry_when is not None and blurry_when != expect:
            raise ConfigError(f"{where}blurry_when={blurry_when!r} contradicts the polarity of {spec.name} "
                              f"(expected {expect!r})")
        if not (isinstance(threshold, (int, float)) and math.isfinite(threshold)):
            raise ConfigError(f"{where}detector threshold must be a finite number, got {threshold!r}")
        try:
            self._metric = create_metric(spec.name, device=device)
        except MetricUnavailable as e:
            raise MetricUnavailable(f"{where}the detector's metric cannot run here: {e}") from None
        self.metric = spec.name
        self.lower_better = spec.lower_better
        self.threshold = float(threshold)
        self.blurry_when = expect
        self.source = str(source) if source else None
        self.info = dict(info or {})

    # -- construction
    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str | Path | None = None, device: str = "cpu") -> "Detector":
        where = source or "<detector>"
        expected = ('{"schema": "blurbench.detector.v1", "metric": NAME, "lower_better": BOOL, "threshold": NUMBER, '
                    '"blurry_when": "below"|"above", ...}')
        if not isinstance(d, dict):
            raise DataFormatError(where, "a detector must be a JSON object", expected=expected)
        if d.get("schema") != DETECTOR_SCHEMA:
            raise DataFormatError(where, f"schema is {d.get('schema')!r}, not {DETECTOR_SCHEMA!r}", expected=expected)
        for key, kind in (("metric", str), ("lower_better", bool), ("threshold", (int, float))):
            if key not in d or not isinstance(d[key], kind) or (key == "threshold" and isinstance(d[key], bool)):
                raise DataFormatError(where, f"missing or invalid {key!r}", expected=expected)
        if d.get("blurry_when", "below") not in ("below", "above"):
            raise DataFormatError(where, f"blurry_when is {d.get('blurry_when')!r}", expected=expected)
        try:
            return cls(d["metric"], d["lower_better"], float(d["threshold"]), d.get("blurry_when"), source,
                       info=d, device=device)
        except ConfigError as e:
            raise DataFormatError(where, str(e).removeprefix(f"{source}: "), expected=expected) from None

    @classmethod
    def from_json(cls, path: str | Path, device: str = "cpu") -> "Detector":
        """Load ``detector.json`` (from ``blurbench rank-metrics``); clear errors for a missing or malformed file, an
        unknown metric, or one that cannot run here (e.g. pyiqa weights missing: which file, where)."""
        p = Path(path).expanduser()
        if not p.is_file():
            raise DataMissingError(f"detector file not found: {p}",
                                   hint="run `blurbench rank-metrics PAIRS --out DIR` to make DIR/detector.json, or "
                                        "leave --detector unset for the committed default")
        try:
            d = json.loads(p.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise DataFormatError(p, f"cannot read the detector ({e})", expected="a JSON object") from None
        return cls.from_dict(d, source=p, device=device)

    @classmethod
    def default(cls, device: str = "cpu") -> "Detector":
        """The detector committed with the repository (``reports/study/detector.json``); installed without the
        repository, the same file shipped as ``blurbench/data/detector_default.json``."""
        if _REPO_DETECTOR.is_file():
            return cls.from_json(_REPO_DETECTOR, device=device)
        res = resources.files("blurbench").joinpath("data", _PACKAGE_DETECTOR)
        if not res.is_file():
            raise DataMissingError(f"no default detector: neither {_REPO_DETECTOR} nor the package file "
                                   f"blurbench/data/{_PACKAGE_DETECTOR} exists",
                                   hint="pass --detector FILE (a detector.json from `blurbench rank-metrics`)")
        with resources.as_file(res) as p:
            return cls.from_json(p, device=device)

    # -- use
    def score(self, rgb: np.ndarray) -> float:
        """The metric on an sRGB ``uint8 [H, W, 3]`` frame, in the metric's own units."""
        return self._metric(rgb)

    def sharpness(self, score: float) -> float:
        """Polarity-normalised value: higher = sharper (``−score`` for a lower-is-better metric)."""
        return -float(score) if self.lower_better else float(score)

    @property
    def sharpness_threshold(self) -> float:
        """The calibrated threshold on the sharpness scale: blurry when ``sharpness < sharpness_threshold``."""
        return self.sharpness(self.threshold)

    def is_blurry(self, score: float) -> bool:
        """The fixed rule of the file (``blurry_when`` relative to ``threshold``)."""
        return self.sharpness(score) < self.sharpness_threshold

    def __repr__(self) -> str:
        rel = "<" if self.blurry_when == "below" else ">"
        return f"Detector({self.metric}: blurry when score {rel} {self.threshold:.6g}; {self.source})"


# ----------------------------------------------------------------------------------------------------------------
# threshold policies


def scaled_toward_zero(threshold: float, fraction: float) -> float:
    """``threshold − (1 − fraction)·|threshold|`` on the sharpness scale: ``fraction × threshold`` for a positive
    threshold and a lower (stricter) value for a negative one, so "severe" always lies below "blurry"."""
    return float(threshold) - (1.0 - float(fraction)) * abs(float(threshold))


class ThresholdPolicy(Protocol):
    """``threshold(detector)``: the blurry threshold (sharpness scale) for the next frame; ``update(sharpness)``:
    record a scored frame; ``reset()``: forget the history."""

    name: str

    def threshold(self, detector: Detector) -> float: ...

    def update(self, sharpness: float) -> None: ...

    def reset(self) -> None: ...


@dataclass
class FixedThreshold:
    """The detector's calibrated threshold for every frame (the paper's choice)."""

    name: str = "fixed"

    def threshold(self, detector: Detector) -> float:
        return detector.sharpness_threshold

    def update(self, sharpness: float) -> None:
        pass

    def reset(self) -> None:
        pass


@dataclass
class RelativeThreshold:
    """Blurry when ``sharpness < ref − (1 − ratio)·|ref|`` (= ``ratio × ref`` for positive sharpness), ``ref`` the
    ``percentile``-th percentile of the last ``window`` scored frames' sharpness; the detector's fixed threshold
    until ``warmup`` frames have been seen. See the module docstring for why."""

    ratio: float = 0.8
    window: int = 30
    percentile: float = 90.0
    warmup: int = 5
    name: str = "relative"
    _history: collections.deque = field(default=None, init=False, repr=False)

    def __post_init__(self):
        if not 0 < self.ratio <= 1:
            raise ConfigError(f"relative threshold: ratio must be in (0, 1], got {self.ratio}")
        if self.window < 1 or not 1 <= self.warmup <= self.window:
            raise ConfigError("relative threshold: need window ≥ 1 and 1 ≤ warmup ≤ window, got "
                              f"window={self.window}, warmup={self.warmup}")
        if not 0 <= self.percentile <= 100:
            raise ConfigError(f"relative threshold: percentile must be in [0, 100], got {self.percentile}")
        self._history = collections.deque(maxlen=int(self.window))

    def reference(self) -> float | None:
        """The running statistic, or None during the warm-up."""
        if len(self._history) < self.warmup:
            return None
        return float(np.percentile(np.asarray(self._history), self.percentile))

    def threshold(self, detector: Detector | None) -> float:
        ref = self.reference()
        if ref is None:
            if detector is None:
                raise ConfigError("relative threshold during warm-up needs a detector for its fixed fallback")
            return detector.sharpness_threshold
        return scaled_toward_zero(ref, self.ratio)

    def update(self, sharpness: float) -> None:
        if math.isfinite(sharpness):
            self._history.append(float(sharpness))

    def reset(self) -> None:
        self._history.clear()


THRESHOLD_POLICIES: dict[str, Callable[..., ThresholdPolicy]] = {"fixed": FixedThreshold,
                                                                  "relative": RelativeThreshold}


def create_threshold_policy(name: str = "fixed", **options: Any) -> ThresholdPolicy:
    """A threshold policy by name (``fixed`` | ``relative``); ``options`` go to its constructor."""
    key = name.strip().lower()
    if key not in THRESHOLD_POLICIES:
        close = difflib.get_close_matches(key, sorted(THRESHOLD_POLICIES), n=2)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise ConfigError(f"unknown threshold policy {name!r}{hint} (known: {', '.join(THRESHOLD_POLICIES)})")
    try:
        return THRESHOLD_POLICIES[key](**options)
    except TypeError as e:
        raise ConfigError(f"threshold policy {key!r}: bad options {sorted(options)} ({e})") from None


def make_threshold_policy(name: str = "fixed", detector: Detector | None = None, **options: Any) -> ThresholdPolicy:
    """:func:`create_threshold_policy`, ignoring options that only the other policy takes (so one set of CLI options
    serves both): ``ratio``, ``window``, ``percentile``, ``warmup`` matter for ``relative`` only. ``detector`` is
    accepted for symmetry; policies receive it at each :meth:`ThresholdPolicy.threshold` call."""
    if name.strip().lower() == "fixed":
        options = {k: v for k, v in options.items() if k not in ("ratio", "window", "percentile", "warmup")}
    return create_threshold_policy(name, **{k: v for k, v in options.items() if v is not None})


# ----------------------------------------------------------------------------------------------------------------
# the deblurring success test


def _grey_srgb(img: np.ndarray) -> np.ndarray:
    from ..metrics.registry import GREY_WEIGHTS

    a = np.asarray(img)
    a = a.astype(np.float64) / 255.0 if a.dtype == np.uint8 else a.astype(np.float64)
    if a.ndim == 3:
        a = a[..., :3] @ np.asarray(GREY_WEIGHTS)
    if a.ndim != 2:
        raise ConfigError(f"expected an [H, W, 3] or [H, W] image, got shape {np.asarray(img).shape}")
    return a


def laplacian_variance(img: np.ndarray) -> float:
    """``Var(∇²I)`` of the grey image (luma of the sRGB-encoded values in [0, 1], MATLAB ``rgb2gray`` weights), with
    the 5-point kernel ``[[0,1,0],[1,−4,1],[0,1,0]]`` and reflected borders (OpenCV's ``Laplacian(ksize=1)``).
    ``img``: ``uint8`` sRGB or float sRGB in [0, 1], ``[H, W, 3]`` or ``[H, W]``."""
    g = _grey_srgb(img)
    lap = cv2.filter2D(g, cv2.CV_64F, LAPLACIAN_KERNEL, borderType=cv2.BORDER_REFLECT_101)
    return float(lap.var())


def laplacian_ratio(img_in: np.ndarray, img_deblurred: np.ndarray, sigma_px: float = 0.0) -> float:
    """``Var(∇²I_in) / Var(∇²I_deblurred)`` (BRIEF §3): below 1 when deblurring sharpened the image. Two flat
    images give 1; a flat output of a textured input gives ``inf``.

    ``sigma_px > 0``: both images are first smoothed by a Gaussian of that standard deviation (pixels), so the ratio
    compares the Laplacian of Gaussian, the edges at and above that scale: pixel noise, which a deblurrer amplifies
    most, no longer counts as sharpening (the LoG of white noise has ~1/200 of the 5-point Laplacian's variance at
    σ = 1 px, an edge keeps most of its response)."""
    a_img, b_img = _grey_srgb(img_in), _grey_srgb(img_deblurred)
    if sigma_px > 0:
        a_img = cv2.GaussianBlur(a_img, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT_101)
        b_img = cv2.GaussianBlur(b_img, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT_101)
    a, b = laplacian_variance(a_img), laplacian_variance(b_img)
    if b == 0:
        return 1.0 if a == 0 else math.inf
    return a / b


def deblur_failed(laplacian_ratio_value: float, sharpness: float | None, fail_sharpness: float | None,
                  max_ratio: float = MAX_LAPLACIAN_RATIO) -> bool:
    """The authors' failure rule: deblurring did not sharpen (``ratio > max_ratio``) **and** the frame is severely
    blurry (``sharpness < fail_sharpness``, sharpness scale). Without a score (``None``) the second half cannot hold."""
    if sharpness is None or fail_sharpness is None:
        return False
    return bool(laplacian_ratio_value > max_ratio and sharpness < fail_sharpness)


# ----------------------------------------------------------------------------------------------------------------
# router


def _f(default, help: str):
    return field(default=default, metadata={"help": help})


@dataclass
class FrontendConfig:
    """The front end's options (every field: unit and default in its help text)."""

    blur_handling: str = _f("detector", "detector (score, route sharp/deblurred/failed) | off (every frame sharp) | "
                                        "all (no detector: every frame deblurred)")
    threshold_policy: str = _f("fixed", "blurry threshold: fixed (the detector's calibrated one, as the paper) | "
                                        "relative (a fraction of the recent frames' sharpness)")
    relative_ratio: float = _f(0.8, "relative policy: blurry below this fraction of the running statistic")
    relative_window: int = _f(30, "relative policy: frames in the running statistic")
    relative_percentile: float = _f(90.0, "relative policy: percentile of the window taken as the sharp level")
    relative_warmup: int = _f(5, "relative policy: frames before it replaces the fixed threshold")
    fail_fraction: float = _f(DEFAULT_FAIL_FRACTION, "failure test: 'severely blurry' level as a fraction of the "
                                                     "blurry threshold (authors: 0.45/0.81 on ARNIQA)")
    fail_score: float | None = _f(None, "failure test: 'severely blurry' level in the detector's own units "
                                        "(overrides fail_fraction)")
    max_laplacian_ratio: float = _f(MAX_LAPLACIAN_RATIO, "failure test: deblurring failed above this "
                                                         "Var(∇²I_in)/Var(∇²I_deblurred)")
    success_test: str = _f("robust", "deblurring success test: robust (the Laplacian ratio of both images smoothed "
                                     "by a Gaussian of success_sigma_px, failed above robust_max_ratio: amplified "
                                     "pixel noise does not pass for sharpening) | paper (the authors' ratio on the raw "
                                     "images, failed above max_laplacian_ratio); both also need the frame severely "
                                     "blurry")
    success_sigma_px: float = _f(2.0, "success_test=robust: Gaussian σ in pixels before the Laplacian")
    robust_max_ratio: float = _f(0.9, "success_test=robust: deblurring failed above this ratio (it must raise the "
                                      "edge energy at the σ scale by at least 1/0.9 ≈ 11 %)")
    deblurrer: str = _f("richardson_lucy", "richardson_lucy | wiener | onnx | none")
    deblur_iterations: int = _f(30, "richardson_lucy: iterations (fixed count)")
    tv_weight: float = _f(0.002, "richardson_lucy: total-variation weight λ (0 = plain RL)")
    deblur_model: str | None = _f(None, "onnx: model path or name in <weights>/deblur")
    blur_samples: int | None = _f(None, "sub-instants S of the per-pixel blur field over the exposure (unset: about "
                                        "one per pixel of the longest blur path, 3 to max_blur_samples)")
    max_blur_samples: int = _f(25, "cap on the automatic number of blur sub-instants")
    exposure_fraction: float = _f(0.5, "exposure time as a fraction of the frame interval (for the blur kernel)")
    device: str = _f("cpu", "torch device for deblurring (cpu, cuda, ...)")

    def __post_init__(self):
        if self.blur_handling not in BLUR_HANDLING:
            raise ConfigError(f"blur_handling must be one of {', '.join(BLUR_HANDLING)}, not {self.blur_handling!r}")
        if not 0 < self.fail_fraction <= 1:
            raise ConfigError(f"fail_fraction must be in (0, 1], got {self.fail_fraction}")
        if self.success_test not in SUCCESS_TESTS:
            raise ConfigError(f"success_test must be one of {', '.join(SUCCESS_TESTS)}, not {self.success_test!r}")
        if not self.success_sigma_px > 0:
            raise ConfigError(f"success_sigma_px must be > 0, got {self.success_sigma_px}")
        if not 0 < self.robust_max_ratio <= 1:
            raise ConfigError(f"robust_max_ratio must lie in (0, 1], got {self.robust_max_ratio}")
        if self.blur_samples is not None and self.blur_samples < 1:
            raise ConfigError(f"blur_samples must be ≥ 1, got {self.blur_samples}")
        if not 0 <= self.exposure_fraction <= 1:
            raise ConfigError(f"exposure_fraction must be in [0, 1], got {self.exposure_fraction}")

    def make_policy(self) -> ThresholdPolicy:
        if self.threshold_policy.strip().lower() == "relative":
            return create_threshold_policy("relative", ratio=self.relative_ratio, window=self.relative_window,
                                           percentile=self.relative_percentile, warmup=self.relative_warmup)
        return create_threshold_policy(self.threshold_policy)

    def make_deblurrer(self) -> Deblurrer:
        name = self.deblurrer.strip().lower()
        if name == "richardson_lucy":
            return create_deblurrer(name, iterations=self.deblur_iterations, tv_weight=self.tv_weight,
                                    device=self.device)
        if name == "wiener":
            return create_deblurrer(name, device=self.device)
        if name == "onnx":
            if not self.deblur_model:
                raise ConfigError("deblurrer onnx needs deblur_model (a .onnx path or a name in <weights>/deblur)")
            return create_deblurrer(name, path=self.deblur_model)
        return create_deblurrer(name)


@dataclass
class RouteDecision:
    """What the router decided for one frame.

    frame_class: ``"sharp"`` | ``"deblurred"`` | ``"failed"``; score: detector score in its own units (None when not
    scored: ``blur_handling`` off/all); sharpness: polarity-normalised score (higher = sharper); threshold /
    fail_threshold: blurry and severe levels on the sharpness scale; blurry: the detector's call (True for
    ``all``); laplacian_ratio: ``Var(∇²I_in)/Var(∇²I_deblurred)`` (None when not deblurred); deblurred: sRGB
    ``uint8 [H, W, 3]`` (None when not deblurred); deblurred_linear: the same in linear light float32; timings:
    seconds per stage (``score``, ``field``, ``deblur``, ``check``, ``total``).
    """

    frame_class: str
    score: float | None = None
    sharpness: float | None = None
    threshold: float | None = None
    fail_threshold: float | None = None
    blurry: bool = False
    laplacian_ratio: float | None = None
    deblurred: np.ndarray | None = None
    deblurred_linear: np.ndarray | None = None
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def tracked(self) -> bool:
        """Failed frames are not tracked (pose by :func:`constant_velocity_pose`)."""
        return self.frame_class != "failed"

    def tracking_image(self, rgb: np.ndarray) -> np.ndarray:
        """The image to track on: the deblurred one when there is one, else ``rgb``."""
        return self.deblurred if self.deblurred is not None else rgb

    def row(self) -> dict[str, Any]:
        """A flat record for ``frames.csv``."""
        return {"class": self.frame_class, "score": self.score, "sharpness": self.sharpness,
                "threshold": self.threshold, "laplacian_ratio": self.laplacian_ratio,
                **{f"time_{k}_s": v for k, v in self.timings.items()}}


class Router:
    """Scores, routes and deblurs frames (BRIEF §3). Stateful only through the threshold policy's history.

    detector: default :meth:`Detector.default` (not loaded for ``blur_handling="off"``/``"all"``); deblurrer:
    default from ``config``; policy: default from ``config``; mode: overrides ``config.blur_handling``.
    :meth:`state_dict` / :meth:`load_state_dict` carry the threshold history through a checkpoint.
    """

    def __init__(self, config: FrontendConfig | None = None, detector: Detector | None = None,
                 deblurrer: Deblurrer | None = None, policy: ThresholdPolicy | None = None, mode: str | None = None):
        self.config = config or FrontendConfig()
        if mode is not None:  # shorthand for config.blur_handling
            self.config = dataclasses.replace(self.config, blur_handling=mode)
        mode = self.config.blur_handling
        self.detector = detector if detector is not None or mode != "detector" else Detector.default()
        self.deblurrer = deblurrer if deblurrer is not None or mode == "off" else self.config.make_deblurrer()
        self.policy = policy or self.config.make_policy()

    def fail_threshold(self, blurry_threshold: float) -> float:
        """The severe level on the sharpness scale for a blurry threshold (``fail_score`` when set)."""
        if self.config.fail_score is not None and self.detector is not None:
            return self.detector.sharpness(self.config.fail_score)
        return scaled_toward_zero(blurry_threshold, self.config.fail_fraction)

    def blur_field(self, shape_hw: tuple[int, int], depth_m: np.ndarray | None, K: np.ndarray | None,
                   exposure: "ExposurePoses | None"):
        """The per-pixel blur field from the exposure poses (None when K or the exposure is unknown)."""
        if exposure is None or K is None:
            return None
        fallback = None
        if depth_m is None or not np.any(np.asarray(depth_m) > 0):
            fallback = 2.0  # no depth at all: a 2 m plane (exact for rotation, which dominates hand-held blur)
        return motion_blur_field(depth_m, K, exposure.T_c_start_c_mid, exposure.T_c_end_c_mid,
                                 self.config.blur_samples, fallback_depth_m=fallback, shape_hw=shape_hw,
                                 device=self.config.device, max_samples=self.config.max_blur_samples)

    def route(self, rgb: np.ndarray, field=None, depth_m: np.ndarray | None = None, *, K: np.ndarray | None = None,
              exposure: "ExposurePoses | None" = None, first: bool = False) -> RouteDecision:
        """Decide one frame: :meth:`classify`, then :meth:`restore` when it is blurry.

        rgb: sRGB ``uint8 [H, W, 3]``; field: the per-pixel blur field ``[S, H, W, 2]``
        (:func:`blurbench.slam.deblur.motion_blur_field`), or a zero-argument callable returning it (called only when
        the frame is deblurred), or None; depth_m: ``[H, W]`` float32 metres (0 = invalid) at the frame's
        mid-exposure pose; K and exposure: instead of ``field``, the ``[3, 3]`` intrinsics of this image size and the
        exposure's poses (:func:`exposure_poses`, from the tracker's velocity), from which the field is built when
        needed. first: the first frame of a run (no motion estimate: no field; never ``failed``, since there is no
        earlier pose to extrapolate from: it anchors the trajectory). A frame the detector's metric is undefined on
        (a constant image) is ``failed`` with no score: there is nothing to deblur or track on."""
        dec = self.classify(rgb)
        if dec.frame_class != PENDING:
            return dec
        return self.restore(rgb, dec, field, depth_m, K=K, exposure=exposure, first=first)

    def classify(self, rgb: np.ndarray) -> RouteDecision:
        """The detector's half of :meth:`route`: ``sharp``, ``failed`` (the metric is undefined on the frame), or
        :data:`PENDING` (blurry: :meth:`restore` decides between ``deblurred`` and ``failed``). Updates the threshold
        policy's history."""
        t0 = time.perf_counter()
        img = np.asarray(rgb)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ConfigError(f"route expects an sRGB uint8 [H, W, 3] frame, got {img.dtype} {img.shape}")
        mode = self.config.blur_handling
        timings: dict[str, float] = {}
        if mode == "off":
            timings["total"] = time.perf_counter() - t0
            return RouteDecision("sharp", timings=timings)
        score = sharp = thr = fail = None
        if mode == "detector":
            from ..metrics import MetricUndefined

            try:
                score = self.detector.score(img)
            except MetricUndefined:  # e.g. a constant (black, over-exposed) frame: nothing to track on either
                timings["score"] = timings["total"] = time.perf_counter() - t0
                return RouteDecision("failed", blurry=True, timings=timings)
            sharp = self.detector.sharpness(score)
            thr = self.policy.threshold(self.detector)
            fail = self.fail_threshold(thr)
            self.policy.update(sharp)
            timings["score"] = time.perf_counter() - t0
            if sharp >= thr:
                timings["total"] = time.perf_counter() - t0
                return RouteDecision("sharp", score, sharp, thr, fail, False, timings=timings)
        timings["total"] = time.perf_counter() - t0
        return RouteDecision(PENDING, score, sharp, thr, fail, True, timings=timings)

    def restore(self, rgb: np.ndarray, decision: RouteDecision, field=None, depth_m: np.ndarray | None = None, *,
                K: np.ndarray | None = None, exposure: "ExposurePoses | None" = None,
                first: bool = False) -> RouteDecision:
        """The deblurring half of :meth:`route` for a :data:`PENDING` decision: deblur with the blur field (given, or
        built from ``K``, ``depth_m`` and ``exposure``) and apply the success test (``deblurred`` or ``failed``)."""
        if decision.frame_class != PENDING:
            raise ConfigError(f"restore() takes a pending (blurry) decision, not {decision.frame_class!r}")
        img = np.asarray(rgb)
        t1 = time.perf_counter()
        timings = dict(decision.timings)
        if first:
            field = None
        elif callable(field):
            field = field()
        elif field is None:
            field = self.blur_field(img.shape[:2], depth_m, K, exposure)
        t2 = time.perf_counter()
        timings["field"] = t2 - t1
        lin = self.deblurrer.deblur(srgb8_to_linear(img), field, depth_m)
        out = linear_to_srgb8(lin)
        t3 = time.perf_counter()
        timings["deblur"] = t3 - t2
        robust = self.config.success_test == "robust"
        ratio = laplacian_ratio(img, out, self.config.success_sigma_px if robust else 0.0)
        failed = not first and deblur_failed(ratio, decision.sharpness, decision.fail_threshold,
                                             self.config.robust_max_ratio if robust
                                             else self.config.max_laplacian_ratio)
        timings["check"] = time.perf_counter() - t3
        timings["total"] = timings.get("total", 0.0) + time.perf_counter() - t1
        return dataclasses.replace(decision, frame_class="failed" if failed else "deblurred", laplacian_ratio=ratio,
                                   deblurred=out, deblurred_linear=lin, timings=timings)

    __call__ = route

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint must keep: the relative policy's recent sharpness values (empty for ``fixed``)."""
        hist = getattr(self.policy, "_history", None)
        return {"policy": getattr(self.policy, "name", None), "history": list(hist) if hist is not None else []}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        hist = getattr(self.policy, "_history", None)
        if hist is not None and state.get("policy") == getattr(self.policy, "name", None):
            hist.clear()
            hist.extend(float(v) for v in state.get("history", []))


def route(rgb: np.ndarray, router: Router | None = None, **kwargs: Any) -> RouteDecision:
    """One-shot routing with a fresh default :class:`Router` (no history: the fixed threshold), or ``router``."""
    return (router or Router()).route(rgb, **kwargs)


# ----------------------------------------------------------------------------------------------------------------
# motion models


def constant_velocity_pose(T_wc_prev2: np.ndarray, T_wc_prev1: np.ndarray, steps: float = 1.0) -> np.ndarray:
    """Constant-velocity prediction of the next camera-to-world pose (BRIEF §3, paper Algorithm 1).

    With ``T1 = T_wc_prev1``, ``T0 = T_wc_prev2`` the prediction is the constant body-frame twist continued,
    ``T1 · exp(steps · log(T0⁻¹ T1))``; for ``steps = 1`` that is ``T1 · T0⁻¹ · T1``, which reads the same as
    the world-frame velocity ``(T1 T0⁻¹) · T1``: screw motion (rotation along the SO(3) geodesic, as SLERP,
    translation coupled). Algorithm 1 typesets ``T_{t−1} · (T_{t−1} · T_{t−2}⁻¹)``; that product depends on
    where the world origin is and is not the constant-velocity model for ``T_wc`` poses in general, so the
    invariant form is used.
    ``steps``: frame intervals to predict ahead, ``(t − t₁)/(t₁ − t₀)`` for uneven timestamps.
    """
    return extrapolate_pose(np.asarray(T_wc_prev2, np.float64), np.asarray(T_wc_prev1, np.float64), 1.0 + steps)


class ExposurePoses(NamedTuple):
    """The exposure of one frame: ``T_wc_start``, ``T_wc_mid``, ``T_wc_end`` (camera-to-world ``[4, 4]``) and the
    relative poses the blur field takes, ``T_c_start_c_mid = T_wc_start⁻¹ T_wc_mid`` and ``T_c_end_c_mid``."""

    T_wc_start: np.ndarray
    T_wc_mid: np.ndarray
    T_wc_end: np.ndarray
    T_c_start_c_mid: np.ndarray
    T_c_end_c_mid: np.ndarray

    def subframe_poses(self, n: int) -> np.ndarray:
        """``[n, 4, 4]`` camera-to-world poses of ``n`` virtual sub-frames, ``u = linspace(0, 1, n)`` from start to
        end, SLERP on rotation and linear translation (BRIEF §4, failed frames)."""
        if n < 1:
            raise ConfigError(f"need at least 1 sub-frame, got {n}")
        u = np.linspace(0.0, 1.0, int(n)) if n > 1 else np.array([0.5])
        out = interpolate_pose(self.T_wc_start, self.T_wc_end, u)
        return out.reshape(-1, 4, 4)


def exposure_poses(T_wc_mid: np.ndarray, T_wc_prev: np.ndarray, exposure_fraction: float = 0.5,
                   frame_interval: float = 1.0, T_wc_next: np.ndarray | None = None,
                   next_interval: float = 1.0) -> ExposurePoses:
    """Exposure start/end poses around a frame from the estimated velocity.

    T_wc_mid: the frame's (mid-exposure) pose; T_wc_prev: the previous estimated pose, ``frame_interval`` frame
    intervals earlier (1 = the previous frame). The body-frame twist per frame interval ``ξ = log(T_prev⁻¹ T_mid) /
    frame_interval`` is taken as constant over the exposure, which lasts ``exposure_fraction`` of a frame interval
    (as ``SynthConfig.exposure``) and is centred on the frame: ``T_start = T_mid · exp(−f/2 · ξ)``, ``T_end =
    T_mid · exp(+f/2 · ξ)``. With ``T_wc_next`` (``next_interval`` intervals later; available when the front end
    runs one frame behind) the twist is the central difference ``(log(T_prev⁻¹ T_mid) + log(T_mid⁻¹ T_next)) /
    (frame_interval + next_interval)``, which follows a turning camera better than the backward one.
    """
    f = float(exposure_fraction)
    if not (0 <= f and math.isfinite(f)):
        raise ConfigError(f"exposure_fraction must be ≥ 0, got {exposure_fraction}")
    if not frame_interval > 0:
        raise ConfigError(f"frame_interval must be > 0, got {frame_interval}")
    Tm = np.asarray(T_wc_mid, np.float64)
    xi = twist_between(T_wc_prev, Tm)
    if T_wc_next is None:
        xi = xi / float(frame_interval)
    else:
        if not next_interval > 0:
            raise ConfigError(f"next_interval must be > 0, got {next_interval}")
        xi = (xi + twist_between(Tm, T_wc_next)) / (float(frame_interval) + float(next_interval))
    T_c_start_c_mid, T_c_end_c_mid = exposure_relative_poses(xi, f)
    return ExposurePoses(Tm @ invert_T(T_c_start_c_mid), Tm.copy(), Tm @ invert_T(T_c_end_c_mid), T_c_start_c_mid,
                         T_c_end_c_mid)

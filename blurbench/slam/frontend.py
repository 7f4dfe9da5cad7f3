"""The blur-aware front end (BRIEF §3, paper Sec. hybrid_bundle and Algorithm 1): score every frame with the blur
detector of our study, route it to **sharp**, **deblurred** or **failed**, and deblur with the per-pixel kernel of the
frame's exposure poses (the camera motion model, constant velocity and exposure poses, is :mod:`blurbench.motion`).

Detector: a ``detector.json`` written by ``blurbench rank-metrics`` (schema ``blurbench.detector.v1``, owned by
:mod:`blurbench.metrics.detector`: ``metric``, ``lower_better``, ``threshold`` in the metric's own units,
``blurry_when`` ``"below"``/``"above"``, calibration figures); by default the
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
import math
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Protocol

import cv2
import numpy as np

from ..color import linear_to_srgb8, srgb8_to_linear
from ..errors import ConfigError, DataFormatError, DataMissingError
from ..motion import ExposurePoses
from .config import (ARNIQA_BLURRY_THRESHOLD, ARNIQA_FAIL_SCORE, BLUR_HANDLING,  # noqa: F401 (re-exported)
                     DEFAULT_FAIL_FRACTION, MAX_LAPLACIAN_RATIO, SUCCESS_TESTS, FrontendConfig)
from .deblur import Deblurrer, motion_blur_field

DETECTOR_SCHEMA = "blurbench.detector.v1"
"""``blurbench.metrics.detector.SCHEMA``, the format of ``detector.json`` (spelled out here so that importing the
front end does not import the metric panel; a test keeps the two equal)."""
FRAME_CLASSES = ("sharp", "blurry", "deblurred", "failed")
"""The classes of a frame (``frames.csv`` ``class``): sharp; blurry — routed blurry and not deblurred (with
``restore_frames=keyframes``, a frame that became no keyframe); deblurred or failed — :meth:`Router.restore`'s
success test."""
PENDING = "blurry"
"""The class of a frame :meth:`Router.classify` found blurry, before :meth:`Router.restore` decides (and after, for
a frame never restored)."""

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
    def from_file(cls, spec: "DetectorFile", source: str | Path | None = None, device: str = "cpu") -> "Detector":
        """The detector of a validated :class:`~blurbench.metrics.detector.DetectorFile` (``source``: its file)."""
        try:
            return cls(spec.metric, spec.lower_better, spec.threshold, spec.blurry_when, source,
                       info=spec.to_dict(), device=device)
        except ConfigError as e:
            from ..metrics.detector import EXPECTED

            raise DataFormatError(source or "<detector>", str(e).removeprefix(f"{source}: "),
                                  expected=EXPECTED) from None

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str | Path | None = None, device: str = "cpu") -> "Detector":
        """The detector of a parsed ``detector.json`` (validated by :mod:`blurbench.metrics.detector`)."""
        from ..metrics.detector import DetectorFile

        return cls.from_file(DetectorFile.from_dict(d, source=source), source, device=device)

    @classmethod
    def from_json(cls, path: str | Path, device: str = "cpu") -> "Detector":
        """Load ``detector.json`` (from ``blurbench rank-metrics``; format :mod:`blurbench.metrics.detector`); clear
        errors for a missing or malformed file, an unknown metric, or one that cannot run here (e.g. pyiqa weights
        missing: which file, where)."""
        from ..metrics.detector import DetectorFile

        p = Path(path).expanduser()
        return cls.from_file(DetectorFile.load(p), source=p, device=device)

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

    @property
    def recommended_policy(self) -> dict[str, Any] | None:
        """The file's ``threshold_policy`` (the policy its study found to hold on unseen sources: ``name``, and for
        ``relative`` its ``ratio`` and ``percentile``), or None."""
        return self.info.get("threshold_policy")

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


def laplacian_ratio(img_in: np.ndarray, img_deblurred: np.ndarray, sigma_px: float = 0.0) -> float:
    """``Var(∇²I_in) / Var(∇²I_deblurred)`` (BRIEF §3): below 1 when deblurring sharpened the image. Two flat
    images give 1; a flat output of a textured input gives ``inf``. ``Var(∇²I)`` is the registered ``lapv`` operator
    (:func:`blurbench.metrics.focus.laplacian_variance`) over the whole image with mirrored borders
    (``border="reflect101"``), which is the authors' ``cv2.Laplacian(grey, CV_64F).var()``; grey: the luma of the
    sRGB values in [0, 1] (MATLAB ``rgb2gray`` weights), as the metric panel prepares it.

    ``sigma_px > 0``: both images are first smoothed by a Gaussian of that standard deviation (pixels), so the ratio
    compares the Laplacian of Gaussian, the edges at and above that scale: pixel noise, which a deblurrer amplifies
    most, no longer counts as sharpening (the LoG of white noise has ~1/200 of the 5-point Laplacian's variance at
    σ = 1 px, an edge keeps most of its response)."""
    from ..metrics.focus import laplacian_variance  # the registered lapv operator (imported on first use)

    a_img, b_img = _grey_srgb(img_in), _grey_srgb(img_deblurred)
    if sigma_px > 0:
        a_img = cv2.GaussianBlur(a_img, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT_101)
        b_img = cv2.GaussianBlur(b_img, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT_101)
    a, b = laplacian_variance(a_img, border="reflect101"), laplacian_variance(b_img, border="reflect101")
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
        """Failed frames are not tracked (pose by :func:`blurbench.motion.predict_pose`, the paper's rule)."""
        return self.frame_class != "failed"


class Router:
    """Scores, routes and deblurs frames (BRIEF §3). Stateful only through the threshold policy's history.

    detector: default ``config.detector`` (a ``detector.json``), else :meth:`Detector.default` (not loaded for
    ``blur_handling="off"``/``"all"``); deblurrer:
    default from ``config``; policy: default from ``config``; mode: overrides ``config.blur_handling``.
    :meth:`state_dict` / :meth:`load_state_dict` carry the threshold history through a checkpoint.
    """

    def __init__(self, config: FrontendConfig | None = None, detector: Detector | None = None,
                 deblurrer: Deblurrer | None = None, policy: ThresholdPolicy | None = None, mode: str | None = None):
        self.config = config or FrontendConfig()
        if mode is not None:  # shorthand for config.blur_handling
            self.config = dataclasses.replace(self.config, blur_handling=mode)
        mode = self.config.blur_handling
        if detector is None and mode == "detector":
            detector = Detector.from_json(self.config.detector) if self.config.detector else Detector.default()
        self.detector = detector
        self.deblurrer = deblurrer if deblurrer is not None or mode == "off" else self.config.make_deblurrer()
        self.policy = policy or self.config.make_policy(detector)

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
                                 device=self.config.device or "cpu", max_samples=self.config.max_blur_samples)

    def route(self, rgb: np.ndarray, field=None, depth_m: np.ndarray | None = None, *, K: np.ndarray | None = None,
              exposure: "ExposurePoses | None" = None, first: bool = False) -> RouteDecision:
        """Decide one frame: :meth:`classify`, then :meth:`restore` when it is blurry.

        rgb: sRGB ``uint8 [H, W, 3]``; field: the per-pixel blur field ``[S, H, W, 2]``
        (:func:`blurbench.slam.deblur.motion_blur_field`), or a zero-argument callable returning it (called only when
        the frame is deblurred), or None; depth_m: ``[H, W]`` float32 metres (0 = invalid) at the frame's
        mid-exposure pose; K and exposure: instead of ``field``, the ``[3, 3]`` intrinsics of this image size and the
        exposure's poses (:func:`blurbench.motion.exposure_poses`, from the tracker's velocity), from which the field
        is built when needed. first: the first frame of a run (no motion estimate: no field; never ``failed``, since
        there is no earlier pose to extrapolate from: it anchors the trajectory). A frame the detector's metric is
        undefined on (a constant image) is ``failed`` with no score: there is nothing to deblur or track on."""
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


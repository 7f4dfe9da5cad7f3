"""The metric registry: one table of specs (name, aliases, polarity, range, input, citation, implementation)
and ``create_metric``.

Inputs: every metric receives a prepared image — ``grey``: ``[H, W] float64`` in [0, 1], the luma of the
sRGB-encoded image with MATLAB ``rgb2gray`` weights (0.2989, 0.5870, 0.1140), as most published
implementations compute it; ``rgb``: ``[H, W, 3] float64`` in [0, 1]. ``colour="linear"`` decodes sRGB to
linear light first (IEC 61966-2-1). Metrics that work on 0–255 values scale internally.

Polarity: ``lower_better=True`` means a lower score is a better (sharper / higher-quality) image; the
detector study normalises every metric so that higher means sharper.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ..color import srgb_decode_reference
from ..errors import BlurbenchError, ConfigError

GREY_WEIGHTS = (0.2989, 0.5870, 0.1140)  # MATLAB rgb2gray (ITU-R BT.601 luma)


class MetricUnavailable(BlurbenchError):
    """A metric cannot run here (missing package or weights); the message says what and where it goes."""


class MetricUndefined(BlurbenchError, ValueError):
    """The metric is undefined for this image (too small, constant, ...); the message says why."""


def _always() -> tuple[bool, str]:
    return True, ""


@dataclass(frozen=True)
class MetricSpec:
    """One row of the registry.

    name: canonical lower-case name; aliases: other accepted names; lower_better: polarity; score_range:
    (min, max) with None for unbounded; input: ``grey`` or ``rgb``; colour: ``srgb`` or ``linear``; family:
    ``nr-iqa``, ``sharpness``, ``focus`` or ``deep``; backend: ``numpy``, ``torch``, ``pyiqa``, ``onnx``;
    citation: the paper; reference: the established implementation the tests compare with (or the property
    checked when there is none); min_size: smallest image side accepted (px); fn: ``prepared image -> float``;
    available: ``() -> (ok, reason)``; trained_on: the sources a learned metric was trained on.
    """

    name: str
    fn: Callable[..., float]
    lower_better: bool
    score_range: tuple[float | None, float | None]
    input: str
    colour: str
    family: str
    citation: str
    backend: str = "numpy"
    aliases: tuple[str, ...] = ()
    reference: str = ""
    min_size: int = 16
    available: Callable[[], tuple[bool, str]] = field(default=_always, compare=False)
    trained_on: tuple[str, ...] = ()
    """Data sources a learned metric's weights were trained on (its training manifest's ``source`` names; empty
    for a hand-made metric): a study on those sources does not judge it on unseen data."""

    def row(self) -> dict[str, Any]:
        ok, why = self.available()
        return {"name": self.name, "aliases": ",".join(self.aliases), "lower_better": self.lower_better,
                "range": list(self.score_range), "input": f"{self.input}/{self.colour}", "family": self.family,
                "backend": self.backend, "available": ok, "why_not": why, "citation": self.citation,
                "reference": self.reference}


REGISTRY: dict[str, MetricSpec] = {}
_ALIASES: dict[str, str] = {}


def register_metric(name: str, *, lower_better: bool, score_range: tuple[float | None, float | None], input: str,
                    colour: str = "srgb", family: str, citation: str, backend: str = "numpy",
                    aliases: tuple[str, ...] = (), reference: str = "", min_size: int = 16,
                    available: Callable[[], tuple[bool, str]] | None = None, trained_on: tuple[str, ...] = ()):
    """Decorator: register ``fn(prepared_image, **options) -> float`` under ``name``."""
    if input not in ("grey", "rgb") or colour not in ("srgb", "linear"):
        raise ValueError(f"{name}: input must be grey|rgb and colour srgb|linear")

    def deco(fn: Callable[..., float]) -> Callable[..., float]:
        key = name.lower()
        if key in REGISTRY or key in _ALIASES:
            raise ValueError(f"metric {key!r} registered twice")
        REGISTRY[key] = MetricSpec(key, fn, lower_better, score_range, input, colour, family, citation, backend,
                                   tuple(a.lower() for a in aliases), reference, min_size, available or _always,
                                   tuple(trained_on))
        for a in aliases:
            _ALIASES[a.lower()] = key
        return fn

    return deco


def resolve(name: str) -> MetricSpec:
    key = name.strip().lower()
    key = _ALIASES.get(key, key)
    if key not in REGISTRY:
        names = sorted(REGISTRY) + sorted(_ALIASES)
        close = difflib.get_close_matches(key, names, n=3)
        raise ConfigError(f"unknown metric {name!r}" + (f"; did you mean {', '.join(close)}?" if close else "")
                          + " (see `blurbench metrics list`)")
    return REGISTRY[key]


def to_float01(img: np.ndarray) -> np.ndarray:
    """``uint8`` / ``uint16`` / float image -> float64 in [0, 1] (floats are taken as already in [0, 1]);
    grey ``[H, W]``, RGB ``[H, W, 3]`` or RGBA (alpha dropped)."""
    a = np.asarray(img)
    if a.ndim == 3 and a.shape[2] == 4:
        a = a[:, :, :3]
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
        raise MetricUndefined(f"unsupported image shape {a.shape}; expected [H, W], [H, W, 3] or [H, W, 4]")
    if a.dtype == np.uint8:
        return a.astype(np.float64) / 255.0
    if a.dtype == np.uint16:
        return a.astype(np.float64) / 65535.0
    if np.issubdtype(a.dtype, np.floating):
        if not np.all(np.isfinite(a)):
            raise MetricUndefined("image has NaN or infinite values")
        return np.clip(a.astype(np.float64), 0.0, 1.0)
    if a.dtype == np.bool_:
        return a.astype(np.float64)
    raise MetricUndefined(f"unsupported pixel type {a.dtype}")


def prepare(img: np.ndarray, input: str, colour: str) -> np.ndarray:
    """The input a metric asks for (see the module docstring)."""
    x = to_float01(img)
    if colour == "linear":
        x = srgb_decode_reference(x)
    if input == "grey":
        if x.ndim == 3:
            w = np.asarray(GREY_WEIGHTS)
            x = x @ w
        return x
    if x.ndim == 2:
        x = np.repeat(x[:, :, None], 3, axis=2)
    return x


class Metric:
    """A callable metric: ``metric(image) -> float`` for uint8/uint16/float images (grey, RGB or RGBA)."""

    def __init__(self, spec: MetricSpec, device: str = "cpu", **options: Any):
        ok, why = spec.available()
        if not ok:
            raise MetricUnavailable(f"metric {spec.name} is unavailable: {why}")
        self.spec = spec
        self.device = device
        self.options = options

    @property
    def name(self) -> str:
        return self.spec.name

    def __call__(self, img: np.ndarray) -> float:
        x = prepare(img, self.spec.input, self.spec.colour)
        h, w = x.shape[:2]
        if min(h, w) < self.spec.min_size:
            raise MetricUndefined(f"{self.spec.name} needs images of at least {self.spec.min_size} px per side, "
                                  f"got {w}x{h}")
        v = float(self.spec.fn(x, **self.options))
        if not np.isfinite(v):
            raise MetricUndefined(f"{self.spec.name} is undefined for this image (result {v})")
        return v

    def sharpness(self, img: np.ndarray) -> float:
        """The score with polarity normalised so that higher means sharper / better."""
        v = self(img)
        return -v if self.spec.lower_better else v

    def __repr__(self) -> str:
        return f"Metric({self.spec.name!r})"


def create_metric(name: str, device: str = "cpu", **options: Any) -> Metric:
    """Build any registered metric by name or alias (``did you mean`` on a typo)."""
    return Metric(resolve(name), device=device, **options)


def list_metrics(family: str | None = None) -> list[MetricSpec]:
    return [s for k, s in sorted(REGISTRY.items()) if family is None or s.family == family]

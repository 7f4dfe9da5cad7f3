"""The blur-detector study (paper §"which IQA metric detects blur", BRIEF §2).

For metric q over M (sharp, blurry) pairs, with polarity normalised so that higher means sharper
(``s_i`` = sharp score, ``b_i`` = blurry score, ``δ_i = s_i − b_i``):

- accuracy ``a`` = 100 · (1/M) Σ [δ_i > 0] — % of pairs whose blurry image is ranked below its sharp one
  (ties count as wrong);
- improvement ``Δ̄ = (1/M) Σ |δ_i|`` and ``σ_Δ`` = standard deviation of the δ_i (population);
- effect size (Cohen's d) ``d = Δ̄ / σ_Δ``;
- **consistency = a · |d| / 100**; the metric with the highest one becomes the blur detector.

Confidence intervals: percentile bootstrap over pairs (``n_boot`` resamples, fixed seed). The detector's
threshold is calibrated on the pooled images (sharp = positive): the score threshold that maximises balanced
accuracy, with the ROC curve and its AUC.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np


def pair_statistics(sharp: np.ndarray, blur: np.ndarray) -> dict[str, float]:
    """The study's figures for one metric from polarity-normalised scores ``sharp [M]``, ``blur [M]``."""
    s = np.asarray(sharp, dtype=np.float64)
    b = np.asarray(blur, dtype=np.float64)
    delta = s - b
    m = len(delta)
    if m == 0:
        return {"n": 0, "accuracy": math.nan, "mean_improvement": math.nan, "sigma_delta": math.nan,
                "effect_size": math.nan, "consistency": math.nan, "mean_signed_improvement": math.nan}
    acc = 100.0 * float(np.mean(delta > 0))
    dbar = float(np.mean(np.abs(delta)))
    sig = float(np.std(delta))
    d = dbar / sig if sig > 0 else (math.inf if dbar > 0 else math.nan)
    cons = acc * abs(d) / 100.0 if np.isfinite(d) else (math.inf if acc > 0 else math.nan)
    return {"n": m, "accuracy": acc, "mean_improvement": dbar, "sigma_delta": sig, "effect_size": d,
            "consistency": cons, "mean_signed_improvement": float(np.mean(delta))}


def bootstrap_ci(sharp: np.ndarray, blur: np.ndarray, n_boot: int = 1000, seed: int = 0, level: float = 0.95
                 ) -> dict[str, tuple[float, float]]:
    """Percentile bootstrap intervals of accuracy, effect size and consistency (resampling pairs)."""
    s = np.asarray(sharp, dtype=np.float64)
    b = np.asarray(blur, dtype=np.float64)
    m = len(s)
    if m < 2:
        return {k: (math.nan, math.nan) for k in ("accuracy", "effect_size", "consistency")}
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, m, size=(n_boot, m))
    delta = (s - b)[idx]
    acc = 100.0 * np.mean(delta > 0, axis=1)
    dbar = np.mean(np.abs(delta), axis=1)
    sig = np.std(delta, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(sig > 0, dbar / sig, np.where(dbar > 0, np.inf, np.nan))
    cons = acc * np.abs(d) / 100.0
    lo, hi = (1 - level) / 2 * 100, (1 + level) / 2 * 100

    def ci(v):
        v = v[np.isfinite(v)]
        return (float(np.percentile(v, lo)), float(np.percentile(v, hi))) if len(v) else (math.nan, math.nan)

    return {"accuracy": ci(acc), "effect_size": ci(d), "consistency": ci(cons)}


@dataclass
class Threshold:
    """A calibrated detector threshold on the metric's native scale.

    ``blurry_when``: ``"below"`` (higher = sharper metrics) or ``"above"`` (lower = sharper): a frame is called
    blurry when its score is below / above ``threshold``."""

    threshold: float
    blurry_when: str
    balanced_accuracy: float
    tpr: float
    tnr: float
    auc: float
    roc_fpr: list[float]
    roc_tpr: list[float]


def calibrate_threshold(sharp_native: np.ndarray, blur_native: np.ndarray, lower_better: bool) -> Threshold:
    """Threshold maximising balanced accuracy ((TPR + TNR)/2, sharp = positive) over all cut points between
    distinct pooled scores; ROC curve and AUC (trapezoid) on the same cut points."""
    s = np.asarray(sharp_native, dtype=np.float64)
    b = np.asarray(blur_native, dtype=np.float64)
    sign = -1.0 if lower_better else 1.0  # work on "higher = sharper"
    ss, bb = sign * s, sign * b
    vals = np.unique(np.concatenate([ss, bb]))
    cuts = np.concatenate([[vals[0] - 1.0], (vals[:-1] + vals[1:]) / 2.0, [vals[-1] + 1.0]]) if len(vals) > 1 \
        else np.array([vals[0] - 1.0, vals[0] + 1.0])
    tpr = np.array([(ss > c).mean() for c in cuts])  # sharp called sharp
    fpr = np.array([(bb > c).mean() for c in cuts])  # blurry called sharp
    bal = (tpr + (1.0 - fpr)) / 2.0
    k = int(np.argmax(bal))
    order = np.lexsort((tpr, fpr))  # by FPR, then TPR: vertical ROC steps integrate correctly
    auc = float(np.trapezoid(tpr[order], fpr[order])) if hasattr(np, "trapezoid") else float(
        np.trapz(tpr[order], fpr[order]))
    return Threshold(threshold=float(sign * cuts[k]), blurry_when="above" if lower_better else "below",
                     balanced_accuracy=float(bal[k]), tpr=float(tpr[k]), tnr=float(1.0 - fpr[k]), auc=auc,
                     roc_fpr=fpr[order].tolist(), roc_tpr=tpr[order].tolist())


def rank(scores: dict[str, tuple[np.ndarray, np.ndarray]], n_boot: int = 1000, seed: int = 0) -> list[dict[str, Any]]:
    """Rows sorted by consistency (highest first): ``scores[metric] = (sharp [M], blur [M])`` polarity-normalised."""
    rows = []
    for name, (s, b) in scores.items():
        st = pair_statistics(s, b)
        ci = bootstrap_ci(s, b, n_boot=n_boot, seed=seed)
        rows.append({"metric": name, **st, **{f"{k}_ci_low": v[0] for k, v in ci.items()},
                     **{f"{k}_ci_high": v[1] for k, v in ci.items()}})
    rows.sort(key=lambda r: (-(r["consistency"] if np.isfinite(r["consistency"]) else -1e300), r["metric"]))
    return rows


# ----------------------------------------------------------------------------------------------------------
# what a detector user needs (issue 13): unpaired separation, threshold transfer, detection limit, robustness.
# Scores are polarity-normalised (higher = sharper); the sharp images are the positives, a threshold ``c`` calls an
# image sharp when its score is above ``c`` (the rule of :func:`calibrate_threshold`).

DETECTION_RATE = 0.9
"""The detection limit's operating point: the threshold keeps this fraction of the sharp images sharp, and an amount
counts as detected once this fraction of its blurred images is called blurry."""


def roc_auc(sharp: np.ndarray, blur: np.ndarray) -> float:
    """Area under the ROC curve of ``sharp [P]`` (positives) against ``blur [N]``: the Mann–Whitney probability
    ``P(s > b) + ½ P(s = b)`` over all (sharp, blurry) pairs, computed from average ranks
    ``(R_sharp − P(P+1)/2) / (P·N)``; NaN when a class is empty."""
    s = np.asarray(sharp, dtype=np.float64)
    b = np.asarray(blur, dtype=np.float64)
    if not len(s) or not len(b):
        return math.nan
    allv = np.concatenate([s, b])
    order = np.argsort(allv, kind="mergesort")
    sorted_v = allv[order]
    ranks = np.empty(len(allv))
    # average rank (1-based) of each run of equal values
    starts = np.flatnonzero(np.r_[True, sorted_v[1:] != sorted_v[:-1]])
    ends = np.r_[starts[1:], len(allv)]
    avg = (starts + ends + 1) / 2.0
    ranks[order] = np.repeat(avg, ends - starts)
    r_s = ranks[: len(s)].sum()
    return float((r_s - len(s) * (len(s) + 1) / 2.0) / (len(s) * len(b)))


@dataclass
class OperatingPoints:
    """Every distinct threshold of a score set: ``cuts [K]`` ascending (below the lowest score, midpoints between
    distinct scores, above the highest), ``tpr [K]`` (sharp called sharp: score > cut) and ``tnr [K]`` (blurry
    called blurry: score ≤ cut)."""

    cuts: np.ndarray
    tpr: np.ndarray
    tnr: np.ndarray

    @property
    def balanced_accuracy(self) -> np.ndarray:
        return (self.tpr + self.tnr) / 2.0


def operating_points(sharp: np.ndarray, blur: np.ndarray) -> OperatingPoints:
    """:class:`OperatingPoints` of polarity-normalised scores in O(n log n) (sorted counts)."""
    s = np.sort(np.asarray(sharp, dtype=np.float64))
    b = np.sort(np.asarray(blur, dtype=np.float64))
    vals = np.unique(np.concatenate([s, b]))
    if not len(vals):
        raise ValueError("operating_points needs at least one score")
    cuts = np.concatenate([[vals[0] - 1.0], (vals[:-1] + vals[1:]) / 2.0, [vals[-1] + 1.0]]) if len(vals) > 1 \
        else np.array([vals[0] - 1.0, vals[0] + 1.0])
    tpr = (len(s) - np.searchsorted(s, cuts, side="right")) / len(s) if len(s) else np.full(len(cuts), math.nan)
    tnr = np.searchsorted(b, cuts, side="right") / len(b) if len(b) else np.full(len(cuts), math.nan)
    return OperatingPoints(cuts, tpr, tnr)


def rates_at(sharp: np.ndarray, blur: np.ndarray, cut: float) -> dict[str, float]:
    """TPR, TNR and balanced accuracy of threshold ``cut`` (NaN for an empty class; balanced accuracy then NaN)."""
    s = np.asarray(sharp, dtype=np.float64)
    b = np.asarray(blur, dtype=np.float64)
    tpr = float(np.mean(s > cut)) if len(s) else math.nan
    tnr = float(np.mean(b <= cut)) if len(b) else math.nan
    return {"tpr": tpr, "tnr": tnr, "balanced_accuracy": (tpr + tnr) / 2.0, "sharp": len(s), "blurry": len(b)}


def max_balanced_accuracy(sharp: np.ndarray, blur: np.ndarray) -> dict[str, float]:
    """The threshold with the highest balanced accuracy ``(TPR + TNR)/2`` (the lowest such cut on ties, as
    :func:`calibrate_threshold`), its rates and the AUC. Needs both classes."""
    if not len(sharp) or not len(blur):
        raise ValueError("max_balanced_accuracy needs sharp and blurry scores")
    op = operating_points(sharp, blur)
    k = int(np.argmax(op.balanced_accuracy))
    return {"threshold": float(op.cuts[k]), "balanced_accuracy": float(op.balanced_accuracy[k]),
            "tpr": float(op.tpr[k]), "tnr": float(op.tnr[k]), "auc": roc_auc(sharp, blur)}


def threshold_keeping_sharp(sharp: np.ndarray, rate: float = DETECTION_RATE) -> float:
    """The highest threshold that still calls at least ``rate`` of ``sharp`` sharp (score > cut): the strictest
    blur detector at that true-negative rate for sharp frames."""
    s = np.sort(np.asarray(sharp, dtype=np.float64))
    if not len(s):
        raise ValueError("threshold_keeping_sharp needs sharp scores")
    op = operating_points(s, np.zeros(0))
    ok = op.tpr >= rate - 1e-12
    return float(op.cuts[np.flatnonzero(ok)[-1]])


def detection_limit(sharp: np.ndarray, blur_by_amount: dict[float, np.ndarray], rate: float = DETECTION_RATE
                    ) -> dict[str, Any]:
    """The detection limit of a metric: at the threshold that keeps ``rate`` of the sharp images sharp
    (:func:`threshold_keeping_sharp`), the smallest blur amount from which on (that amount and every larger one)
    at least ``rate`` of the blurred images are called blurry. Returns ``{"limit_px": amount | NaN (never
    reached), "threshold", "detected": {amount: fraction called blurry}}``."""
    cut = threshold_keeping_sharp(sharp, rate)
    detected = {float(a): float(np.mean(np.asarray(v, dtype=np.float64) <= cut))
                for a, v in sorted(blur_by_amount.items()) if len(v)}
    limit = math.nan
    for a in sorted(detected, reverse=True):
        if detected[a] >= rate - 1e-12:
            limit = a
        else:
            break
    return {"limit_px": limit, "threshold": cut, "detected": detected}


def threshold_transfer(by_source: dict[str, tuple[np.ndarray, np.ndarray]]) -> list[dict[str, Any]]:
    """Threshold transfer between sources (``by_source[name] = (sharp, blur)``, polarity-normalised).

    Rows ``{"calibrated_on", "tested_on", "threshold", "tpr", "tnr", "balanced_accuracy", "sharp", "blurry"}``:
    for every source with both classes, its max-balanced-accuracy threshold tested on every other source
    (``calibrated_on`` = the source); and, leave-one-source-out, for every source the threshold calibrated on all
    the others pooled, tested on it (``calibrated_on`` = ``"all but <name>"``). A test source with one class gives
    that class's rate (the balanced accuracy is then NaN)."""
    rows = []
    names = sorted(by_source)
    for c in names:
        s, b = by_source[c]
        if not len(s) or not len(b):
            continue
        th = max_balanced_accuracy(s, b)["threshold"]
        for t in names:
            if t != c:
                rows.append({"calibrated_on": c, "tested_on": t, "threshold": th, **rates_at(*by_source[t], th)})
    for t in names:
        rest = [n for n in names if n != t]
        s = np.concatenate([by_source[n][0] for n in rest]) if rest else np.zeros(0)
        b = np.concatenate([by_source[n][1] for n in rest]) if rest else np.zeros(0)
        if not len(s) or not len(b):
            continue
        th = max_balanced_accuracy(s, b)["threshold"]
        rows.append({"calibrated_on": f"all but {t}", "tested_on": t, "threshold": th, **rates_at(*by_source[t], th)})
    return rows


def false_blurry_rates(clean_sharp: np.ndarray, clean_blur: np.ndarray,
                       degraded_sharp: dict[str, np.ndarray]) -> dict[str, Any]:
    """Robustness: the threshold calibrated on clean images (max balanced accuracy) and, for each condition in
    ``degraded_sharp`` (e.g. noise, jpeg), the fraction of those sharp images it calls blurry (``clean``: the same
    on the clean sharp images)."""
    th = max_balanced_accuracy(clean_sharp, clean_blur)["threshold"]
    rates = {"clean": float(np.mean(np.asarray(clean_sharp) <= th))}
    for k, v in degraded_sharp.items():
        if len(v):
            rates[k] = float(np.mean(np.asarray(v, dtype=np.float64) <= th))
    return {"threshold": th, "false_blurry": rates}


RELATIVE_PERCENTILE = 90.0
"""The percentile of a context's sharpness taken as its sharp level (the SLAM's relative policy default)."""


def relative_sharpness(values: np.ndarray, context: np.ndarray, percentile: float = RELATIVE_PERCENTILE
                       ) -> np.ndarray:
    """Sharpness relative to its context, ``u = (h − ref) / |ref|`` with ``ref`` the ``percentile``-th percentile
    of ``context`` (polarity-normalised values, higher = sharper). The relative threshold policy of the SLAM front
    end (:class:`blurbench.slam.frontend.RelativeThreshold`) calls a frame blurry when ``h < ref − (1 − r)·|ref|``,
    that is ``u < r − 1``: a cut ``c`` on ``u`` is the ratio ``r = 1 + c``."""
    ref = float(np.percentile(np.asarray(context, dtype=np.float64), percentile))
    scale = abs(ref) if ref != 0 else 1.0
    return (np.asarray(values, dtype=np.float64) - ref) / scale


def ratio_of_cut(cut: float) -> float:
    """The relative policy's ratio of a cut on :func:`relative_sharpness` (``1 + cut``, clipped to (0, 1]: a
    ratio above 1 would call frames sharper than the sharp level blurry)."""
    return float(min(1.0, max(1e-6, 1.0 + cut)))


def policy_transfer(by_source: dict[str, tuple[np.ndarray, np.ndarray]],
                    context: dict[str, np.ndarray], percentile: float = RELATIVE_PERCENTILE) -> dict[str, Any]:
    """Leave-one-source-out transfer of the two threshold policies on the same held-out images.

    ``by_source[name] = (sharp, blurry)``: the images a policy is judged on (polarity-normalised, both classes
    present); ``context[name]``: every image of that source (the frames a sequence's running statistic sees, sharp
    and blurry alike). For each held-out source: **fixed** — the max-balanced-accuracy threshold of all the other
    sources' images, tested on it; **relative** — the max-balanced-accuracy cut on :func:`relative_sharpness`
    (each source against its own context) of the other sources, as a ratio (:func:`ratio_of_cut`), tested on it.
    Returns ``{"held_out": {name: {"fixed": rates + "threshold", "relative": rates + "ratio"}}, "pooled":
    {"relative": rates + "ratio" calibrated on every source}}``; rates as :func:`rates_at`."""
    names = sorted(by_source)
    rel = {n: tuple(relative_sharpness(x, context[n], percentile) for x in by_source[n]) for n in names}
    out: dict[str, Any] = {"held_out": {}, "percentile": float(percentile)}
    for t in names:
        rest = [n for n in names if n != t]
        if not rest:
            continue
        s = np.concatenate([by_source[n][0] for n in rest])
        b = np.concatenate([by_source[n][1] for n in rest])
        th = max_balanced_accuracy(s, b)["threshold"]
        rs = np.concatenate([rel[n][0] for n in rest])
        rb = np.concatenate([rel[n][1] for n in rest])
        ratio = ratio_of_cut(max_balanced_accuracy(rs, rb)["threshold"])
        out["held_out"][t] = {"fixed": {"threshold": th, **rates_at(*by_source[t], th)},
                              "relative": {"ratio": ratio, **rates_at(*rel[t], ratio - 1.0)}}
    if names:
        rs = np.concatenate([rel[n][0] for n in names])
        rb = np.concatenate([rel[n][1] for n in names])
        ratio = ratio_of_cut(max_balanced_accuracy(rs, rb)["threshold"])
        out["pooled"] = {"relative": {"ratio": ratio, **rates_at(rs, rb, ratio - 1.0)}}
    return out


"""``blurbench bench detectors``: the detector study's proxy (the paper's paired consistency) checked against the SLAM
outcome (issue 13, part 4) — a benchmark, not a test.

1. :func:`read_study` reads a folder ``blurbench rank-metrics`` wrote: ``ranking.csv`` (the study's order, by
   consistency), ``scores.csv`` (each pair's sharp and blurred score per metric), and when present ``detection.csv``
   (pooled unpaired AUC, maximum balanced accuracy, leave-one-source-out worst), ``transfer.csv`` and the study's
   ``detector.json`` (its ``created`` time).
2. :func:`study_detectors` takes the top ``top`` metrics of ``ranking.csv``, the study's own detector (the metric its
   rule chose, ``detector.json``) and, with ``learned``, the shipped learned
   detector ``learned_cnn`` (:mod:`blurbench.metrics.learned`), and builds one :class:`DetectorFile` each — the one
   owner of the ``detector.json`` format. Each carries the threshold policy the study chose (``threshold_policy``:
   for ``relative``, the metric's own calibrated ratio from ``detection.csv``), so every detector runs as the study
   would deploy it. A metric the study scored is calibrated exactly as ``rank-metrics``
   calibrates its detector (:func:`blurbench.metrics.study.calibrate_threshold` on the study's pair scores, the same
   fields, ``transfer`` from ``transfer.csv``; ``sources`` is left out: it needs the scores of the study's unpaired
   labelled images, which the study folder does not keep), so the study's top-1 file equals the study's own
   ``detector.json`` in metric, threshold and calibration. ``learned_cnn``, when the study did not score it (it is a
   ``deep`` metric, outside the default offline panel), takes the threshold its sidecar records: the maximum-
   balanced-accuracy cut on its validation pairs (the same rule), with no ``calibration`` block (the sidecar keeps
   the balanced accuracy and AUC, not the TPR / TNR the block needs) and no study figures — it then appears in the
   table but not in the rank correlation.
3. :func:`bench_detectors` runs :func:`blurbench.slam.bench.bench_slam` on one suite (default ``kitchen-fast``: real
   7-Scenes frames with bursts of synthesized blur where blur limits tracking) with one extra row per detector
   (``frontend.detector`` = its file) beside the suite's ``default`` and ``off`` rows: the same frames and seeds,
   finished runs reused from ``work``. Detector files are content-addressed (``work/detectors/<metric>-<sha8>.json``),
   so a recalibrated detector is a new run key and reruns, an unchanged one is reused.
4. Per detector: its study figures, the suite's ATE figure (``Suite.ate``) and held-out PSNR mean ± spread over seeds,
   the class counts; the Spearman rank correlation (:func:`spearman`, ties as average ranks) between consistency
   and each SLAM outcome with its exact permutation p-value (:func:`permutation_p_value`, every one of the n!
   orderings for n ≤ :data:`EXACT_MAX_N`) and the exact two-sided / one-sided 5 % critical values
   (:func:`critical_rho`). A proxy that works gives a *negative* ρ with ATE (lower is better) and a *positive* ρ
   with PSNR.

Artefacts: ``reports/bench/detectors-slam.json`` (``detectors-slam-<suite>.json`` for another suite; with the
environment, :mod:`blurbench.artifacts`), ``.md`` (the tables) and ``.png`` (consistency against ATE and against
PSNR, error bars = spread, points labelled).
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import ConfigError, DataFormatError, DataMissingError, MissingDependencyError

LEARNED = "learned_cnn"
"""The learned detector's registry name (:data:`blurbench.metrics.learned.METRIC_NAME`)."""
DEFAULT_SUITE = "kitchen-fast"
REFERENCE_ROWS = ("default", "off")
"""The suite rows run beside the detectors: the committed default detector and no blur handling."""
OUTCOMES = (("ate", "lower"), ("heldout_psnr_db", "higher"))
"""The SLAM outcomes correlated with consistency and which direction is better (``ate``: the suite's ATE figure)."""
ALPHA = 0.05
EXACT_MAX_N = 8
"""Up to this many detectors the permutation test enumerates all n! orderings (8! = 40,320); above it, a seeded
Monte Carlo of :data:`MC_DRAWS` orderings."""
MC_DRAWS = 100_000
QUICK = {"seeds": 1, "top": 2, "frames": {"kitchen": 30, "kitchen-fast": 12, "demo": 30}}
"""``--quick``: one seed, the study's top 2 (plus ``learned_cnn`` when asked), short inputs (``bench slam --quick``'s
lengths)."""


# ----------------------------------------------------------------------------------------------------------------
# statistics


def average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n of ``x [n]``, tied values sharing the mean of their ranks (``[1, 2, 2, 3] → [1, 2.5, 2.5, 4]``)."""
    a = np.asarray(x, dtype=np.float64)
    _, inverse, counts = np.unique(a, return_inverse=True, return_counts=True)
    start = np.cumsum(counts) - counts  # 0-based first position of each distinct value
    return (start + (counts + 1) / 2.0)[inverse.reshape(-1)]


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's ρ of ``x [n]`` and ``y [n]``: the Pearson correlation of their average ranks (exact with ties);
    NaN when n < 2 or either side is constant."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"spearman needs two 1-D arrays of one length, got shapes {x.shape} and {y.shape}")
    if len(x) < 2:
        return math.nan
    rx, ry = average_ranks(x) - (len(x) + 1) / 2.0, average_ranks(y) - (len(y) + 1) / 2.0
    den = math.sqrt(float(rx @ rx) * float(ry @ ry))
    return float(rx @ ry) / den if den > 0 else math.nan


def _permuted_rhos(rx: np.ndarray, ry: np.ndarray, seed: int) -> tuple[np.ndarray, str]:
    """ρ of ``rx`` against every ordering of ``ry`` (n ≤ EXACT_MAX_N) or MC_DRAWS seeded random ones."""
    n = len(rx)
    if n <= EXACT_MAX_N:
        perms = np.array(list(itertools.permutations(range(n))), dtype=np.int64)
        how = f"exact: all {math.factorial(n)} orderings"
    else:
        rng = np.random.default_rng(seed)
        perms = np.argsort(rng.random((MC_DRAWS, n)), axis=1)
        how = f"Monte Carlo: {MC_DRAWS} random orderings (seed {seed})"
    cx, cy = rx - rx.mean(), ry - ry.mean()
    den = math.sqrt(float(cx @ cx) * float(cy @ cy))
    return (cy[perms] @ cx) / den, how


def permutation_p_value(x: np.ndarray, y: np.ndarray, seed: int = 0) -> dict[str, Any]:
    """Two-sided p-value of Spearman's ρ under the null of no association: the fraction of orderings of ``y``'s
    ranks against ``x``'s whose |ρ| is at least the observed |ρ| (ties kept as they are: the test is exact
    conditional on them). ``{"rho", "p_value", "p_one_sided" (ρ this large in the observed direction), "n",
    "method"}``; p-values None when n < 3 or ρ is undefined."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    rho, n = spearman(x, y), len(x)
    if n < 3 or not math.isfinite(rho):
        return {"rho": None if not math.isfinite(rho) else rho, "p_value": None, "p_one_sided": None, "n": n,
                "method": "needs at least 3 detectors with distinct values"}
    rhos, how = _permuted_rhos(average_ranks(x), average_ranks(y), seed)
    eps = 1e-12
    two = float(np.mean(np.abs(rhos) >= abs(rho) - eps))
    one = float(np.mean(rhos >= rho - eps)) if rho >= 0 else float(np.mean(rhos <= rho + eps))
    if n > EXACT_MAX_N:  # the observed ordering counts as one draw
        two = (two * len(rhos) + 1) / (len(rhos) + 1)
        one = (one * len(rhos) + 1) / (len(rhos) + 1)
    return {"rho": rho, "p_value": two, "p_one_sided": one, "n": n, "method": how}


def critical_rho(n: int, alpha: float = ALPHA, seed: int = 0) -> dict[str, Any]:
    """The smallest |ρ| significant at ``alpha`` for ``n`` untied values, from the exact null distribution of
    Spearman's ρ (every ordering of 1..n, :func:`_permuted_rhos`): ``two_sided`` = the least c with
    P(|ρ| ≥ c) ≤ alpha, ``one_sided`` = the least c with P(ρ ≥ c) ≤ alpha; None where no attainable value is
    significant (n ≤ 3 two-sided). n = 6: 0.886 two-sided, 0.829 one-sided (the published tables' values)."""
    if n < 3:
        return {"n": n, "alpha": alpha, "two_sided": None, "one_sided": None, "method": "n < 3"}
    r = np.arange(1.0, n + 1.0)
    rhos, how = _permuted_rhos(r, r, seed)
    rhos = np.round(rhos, 12)
    out: dict[str, Any] = {"n": n, "alpha": alpha, "method": how + " of 1..n (no ties)"}
    for key, stat in (("two_sided", np.abs(rhos)), ("one_sided", rhos)):
        vals = np.unique(stat[stat > 0])
        tail = np.array([np.mean(stat >= v) for v in vals])
        ok = vals[tail <= alpha]
        out[key] = float(ok.min()) if len(ok) else None
    return out


def correlate(consistency: list[float], outcome: list[float], better: str, seed: int = 0) -> dict[str, Any]:
    """ρ between the detectors' consistency and one SLAM outcome (means over seeds), its exact p-value, the critical
    values for this n, and whether the sign is the one a working proxy gives (``better`` ``lower``: negative;
    ``higher``: positive)."""
    res = permutation_p_value(np.asarray(consistency), np.asarray(outcome), seed)
    crit = critical_rho(res["n"], seed=seed)
    rho = res["rho"]
    expected = "negative" if better == "lower" else "positive"
    agrees = None if rho is None else bool(rho < 0 if better == "lower" else rho > 0)
    return {**res, "better": better, "expected_sign": expected, "proxy_direction": agrees,
            "significant": None if res["p_value"] is None else bool(res["p_value"] < ALPHA),
            "critical_rho_two_sided": crit["two_sided"], "critical_rho_one_sided": crit["one_sided"],
            "critical_method": crit["method"]}


# ----------------------------------------------------------------------------------------------------------------
# the study


@dataclass(frozen=True)
class Study:
    """What :func:`read_study` reads from a ``rank-metrics`` output folder."""

    path: Path
    ranking: list[dict[str, Any]]
    """``ranking.csv`` rows in the study's order (by consistency), metrics with no defined pair left out."""
    scores: dict[str, tuple[np.ndarray, np.ndarray, list[str]]]
    """Per metric: ``(sharp [M], blur [M], source [M])`` of every pair both of whose scores are defined."""
    detection: dict[str, dict[str, Any]]
    """``detection.csv`` per metric (empty when the study has none)."""
    transfer: dict[str, dict[str, dict[str, Any]]]
    """Per metric, per held-out source: the leave-one-source-out rows of ``transfer.csv``."""
    created: str | None
    """The study's ``detector.json`` ``created`` time (None when absent)."""
    pairs: int
    chosen: str | None = None
    """The metric of the study's ``detector.json`` (chosen by the study's rule), None when absent."""
    policy: dict[str, Any] | None = None
    """The study's ``detector.json`` ``threshold_policy`` (the policy its rule chose), None when absent."""
    policy_held_out: dict[str, dict[str, dict[str, Any]]] | None = None
    """Per metric, per held-out source: the ``policy_transfer.csv`` rows of the study's policy."""


def _float(v: Any) -> float | None:
    if v is None or (isinstance(v, str) and not v.strip()):
        return None
    try:
        return float(v)
    except ValueError:
        return None


def _read_csv(path: Path, need: tuple[str, ...]) -> list[dict[str, str]]:
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in need if c not in (reader.fieldnames or [])]
            if missing:
                raise DataFormatError(path, f"missing column(s) {', '.join(missing)}",
                                      expected=f"the CSV `blurbench rank-metrics` writes (columns {', '.join(need)}, "
                                               "...)")
            return list(reader)
    except OSError as e:
        raise DataFormatError(path, f"cannot read it ({e})", expected="a CSV file") from None


def read_study(path: str | Path) -> Study:
    """Read a ``blurbench rank-metrics`` output folder (module docstring, step 1)."""
    root = Path(path).expanduser()
    for name in ("ranking.csv", "scores.csv"):
        if not (root / name).is_file():
            raise DataMissingError(f"no {name} in the study folder {root}",
                                   hint="give --study a folder written by `blurbench rank-metrics PAIRS --out DIR` "
                                        "(the committed one is reports/study)")
    ranking = []
    for r in _read_csv(root / "ranking.csv", ("metric", "consistency", "accuracy", "effect_size", "lower_better")):
        if _float(r["consistency"]) is None:  # "undefined on every pair"
            continue
        ranking.append({"metric": r["metric"], "consistency": _float(r["consistency"]),
                        "accuracy": _float(r["accuracy"]), "effect_size": _float(r["effect_size"]),
                        "lower_better": r["lower_better"].strip().lower() == "true", "n": _float(r.get("n"))})
    raw: dict[str, list[tuple[float, float, str]]] = {}
    pair_names = set()
    for r in _read_csv(root / "scores.csv", ("pair", "metric", "sharp_score", "blur_score")):
        pair_names.add(r["pair"])
        s, b = _float(r["sharp_score"]), _float(r["blur_score"])
        if s is not None and b is not None and math.isfinite(s) and math.isfinite(b):
            raw.setdefault(r["metric"], []).append((s, b, r.get("source") or ""))
    scores = {m: (np.array([v[0] for v in rows]), np.array([v[1] for v in rows]), [v[2] for v in rows])
              for m, rows in raw.items()}
    detection: dict[str, dict[str, Any]] = {}
    if (root / "detection.csv").is_file():
        for r in _read_csv(root / "detection.csv", ("metric", "auc")):
            detection[r["metric"]] = {k: _float(r.get(k)) for k in ("auc", "max_balanced_accuracy", "loso_worst",
                                                                     "relative_ratio")}
            detection[r["metric"]]["loso_worst_source"] = r.get("loso_worst_source") or None
    transfer: dict[str, dict[str, dict[str, Any]]] = {}
    if (root / "transfer.csv").is_file():
        cols = ("metric", "calibrated_on", "threshold", "tpr", "tnr", "balanced_accuracy", "sharp", "blurry")
        for r in _read_csv(root / "transfer.csv", cols):
            if not r["calibrated_on"].startswith("all but "):
                continue
            held = r["calibrated_on"][len("all but "):]
            transfer.setdefault(r["metric"], {})[held] = {
                "threshold": _float(r["threshold"]), "sharp": int(float(r["sharp"] or 0)),
                "blurry": int(float(r["blurry"] or 0)),
                **{k: _float(r[k]) for k in ("tpr", "tnr", "balanced_accuracy")}}
    created = chosen = policy = None
    if (root / "detector.json").is_file():
        from ..metrics.detector import DetectorFile

        own = DetectorFile.load(root / "detector.json", registry=False)
        created, chosen, policy = own.created, own.metric, own.threshold_policy
    held: dict[str, dict[str, dict[str, Any]]] = {}
    if policy is not None and (root / "policy_transfer.csv").is_file():
        level = "threshold" if policy["name"] == "fixed" else "ratio"
        for r in _read_csv(root / "policy_transfer.csv", ("metric", "tested_on", "policy", level, "tpr", "tnr",
                                                          "balanced_accuracy", "sharp", "blurry")):
            if r["policy"] == policy["name"]:
                held.setdefault(r["metric"], {})[r["tested_on"]] = {
                    "policy": r["policy"], level: _float(r[level]), "sharp": int(float(r["sharp"] or 0)),
                    "blurry": int(float(r["blurry"] or 0)), **{k: _float(r[k]) for k in ("tpr", "tnr",
                                                                                          "balanced_accuracy")}}
    return Study(root, ranking, scores, detection, transfer, created, len(pair_names), chosen, policy, held)


@dataclass(frozen=True)
class StudyDetector:
    """One detector of the benchmark: its file's content and where its figures come from."""

    metric: str
    file: Any
    """The :class:`blurbench.metrics.detector.DetectorFile`."""
    calibrated_on: str
    """``"study"`` (the study's pair scores) or ``"sidecar"`` (the learned model's validation pairs)."""
    study_rank: int | None
    """1 = the study's best by consistency; None: not in the study's ranking."""
    auc: float | None = None
    """The study's pooled unpaired AUC (``detection.csv``), or the sidecar's validation AUC for ``sidecar``."""
    max_balanced_accuracy: float | None = None
    loso_worst: float | None = None
    note: str = ""


def _check_runs_here(metric: str) -> None:
    from ..metrics import resolve

    ok, why = resolve(metric).available()
    if not ok:
        raise MissingDependencyError(f"detector metric {metric} cannot run here: {why}")


def _from_study(study: Study, metric: str, rank: int | None) -> StudyDetector:
    """``metric``'s detector calibrated on the study's pair scores exactly as ``rank-metrics`` calibrates its winner
    (:func:`blurbench.metrics.rank.rank_metrics`), ``sources`` left out (module docstring)."""
    from .. import __version__
    from ..metrics import resolve
    from ..metrics.detector import CALIBRATION_METHOD, TRANSFER_METHOD, Calibration, DetectorFile
    from ..metrics.study import calibrate_threshold

    spec = resolve(metric)
    row = next((r for r in study.ranking if r["metric"] == metric), None)
    if row is not None and row["lower_better"] != spec.lower_better:
        raise DataFormatError(study.path / "ranking.csv", f"metric {metric}: lower_better={row['lower_better']} but "
                              f"the registry has {spec.lower_better} (a study from another version?)")
    s, b, src = study.scores[metric]
    th = calibrate_threshold(s, b, spec.lower_better)
    held = study.transfer.get(metric)
    f = DetectorFile(
        metric=spec.name, lower_better=spec.lower_better, threshold=th.threshold, blurry_when=th.blurry_when,
        calibration=Calibration(CALIBRATION_METHOD, th.balanced_accuracy, th.tpr, th.tnr, th.auc, len(s)),
        consistency=None if row is None else row["consistency"], accuracy=None if row is None else row["accuracy"],
        effect_size=None if row is None else row["effect_size"], created=study.created, blurbench=__version__,
        data=tuple(sorted(set(src))),
        transfer={"method": TRANSFER_METHOD, "held_out": held} if held else None,
        threshold_policy=_study_policy(study, spec.name))
    det = study.detection.get(metric, {})
    return StudyDetector(spec.name, f, "study", rank, det.get("auc"), det.get("max_balanced_accuracy"),
                         det.get("loso_worst"))


def _study_policy(study: Study, metric: str) -> dict[str, Any] | None:
    """``metric``'s ``threshold_policy`` under the policy the study's rule chose: ``relative`` at the metric's own
    calibrated ratio (``detection.csv`` ``relative_ratio``) and the study's percentile, or ``fixed``; None when the
    study records no policy (the SLAM's defaults then apply)."""
    from ..metrics.detector import POLICY_METHOD

    pol = study.policy
    if pol is None:
        return None
    rec: dict[str, Any] = {"name": pol["name"], "method": pol.get("method", POLICY_METHOD)}
    if "min_blur_px" in pol:
        rec["min_blur_px"] = pol["min_blur_px"]
    if pol["name"] == "relative":
        ratio = (study.detection.get(metric) or {}).get("relative_ratio")
        if ratio is None:
            return None
        rec.update(ratio=ratio, percentile=pol["percentile"])
    rec["held_out"] = (study.policy_held_out or {}).get(metric, {})
    return rec


def _from_sidecar() -> StudyDetector:
    """``learned_cnn`` with the threshold its sidecar records (module docstring)."""
    from ..metrics.detector import DetectorFile
    from ..metrics.learned import MODEL_FILE, read_sidecar

    meta = read_sidecar(MODEL_FILE)
    best = (meta.get("validation") or {}).get("best") or {}
    th = best.get("threshold")
    if not isinstance(th, (int, float)) or not math.isfinite(th):
        raise DataFormatError(MODEL_FILE.with_suffix(".json"), "no validation.best.threshold to calibrate the learned "
                              "detector with", expected="the sidecar `blurbench train detector` writes")
    sets = ((meta.get("training") or {}).get("data") or {}).get("sets") or []
    val = tuple(sorted({s["source"] for s in sets if s.get("split") == "val" and s.get("source")})) or None
    f = DetectorFile(metric=LEARNED, lower_better=bool(meta["lower_better"]), threshold=float(th),
                     blurbench=meta.get("blurbench"), data=val)
    return StudyDetector(LEARNED, f, "sidecar", None, best.get("auc"), best.get("balanced_accuracy"), None,
                         note=f"not scored by the study: threshold of its validation pairs (step {best.get('step')}, "
                              f"{best.get('sharp')} sharp + {best.get('blurry')} blurry images; validation AUC "
                              f"{best.get('auc', math.nan):.3f})")


def study_detectors(study: Study, top: int = 5, learned: bool = True) -> list[StudyDetector]:
    """The study's top ``top`` metrics by consistency, the study's own detector (its ``detector.json`` metric, chosen
    by the study's rule) when it is not among them, plus ``learned_cnn`` with ``learned`` (module docstring)."""
    if top < 1 and not learned:
        raise ConfigError("nothing to benchmark: --top is below 1 and the learned detector is off")
    chosen = [r["metric"] for r in study.ranking if r["metric"] in study.scores][:max(0, top)]
    if len(chosen) < top:
        raise DataFormatError(study.path / "ranking.csv", f"asked for the top {top} metrics but the study ranks "
                              f"{len(chosen)} with scores in scores.csv", expected="a full rank-metrics output")
    ranks = [r["metric"] for r in study.ranking]
    if study.chosen and study.chosen not in chosen and study.chosen in study.scores:
        chosen.append(study.chosen)  # the study's own detector (its rule's choice), beside the top by consistency
    out = [_from_study(study, m, ranks.index(m) + 1 if m in ranks else None) for m in chosen]
    if learned and LEARNED not in chosen:
        if LEARNED in study.scores:
            out.append(_from_study(study, LEARNED, ranks.index(LEARNED) + 1 if LEARNED in ranks else None))
        else:
            from ..metrics import REGISTRY

            if LEARNED not in REGISTRY:
                raise DataMissingError("the learned detector learned_cnn is not registered (no shipped model)",
                                       hint="train and ship it: `blurbench train detector --ship`, or pass "
                                            "--no-learned")
            out.append(_from_sidecar())
    for d in out:
        _check_runs_here(d.metric)
        if "," in d.metric or "/" in d.metric:
            raise ConfigError(f"metric name {d.metric!r} cannot name a benchmark row (',' or '/')")
    return out


def write_detector(det: StudyDetector, folder: Path) -> Path:
    """``folder/<metric>-<sha8>.json`` (content-addressed: the run key follows the calibration); written once,
    atomically (:meth:`DetectorFile.write`)."""
    text = det.file.to_json()
    path = Path(folder) / f"{det.metric.replace(':', '_')}-{hashlib.sha256(text.encode()).hexdigest()[:8]}.json"
    if not path.is_file() or path.read_text(encoding="utf-8") != text:
        det.file.write(path)
    return path


def detector_rows(dets: list[StudyDetector], paths: list[Path], threshold_policy: str | None = None) -> tuple:
    """One :class:`blurbench.slam.bench.Row` per detector: ``frontend.detector`` = its file (and
    ``frontend.threshold_policy`` when given, which the row's name then carries)."""
    from .bench import Row

    rows = []
    for d, p in zip(dets, paths):
        opts: dict[str, Any] = {"frontend.detector": str(Path(p).resolve())}
        name = f"detector {d.metric}"
        if threshold_policy:
            opts["frontend.threshold_policy"] = threshold_policy
            name += f" {threshold_policy}"
        rows.append(Row(name, "ours", opts, "blurred", f"the study's detector {d.metric} "
                                                         f"(calibrated on the {d.calibrated_on})"))
    return tuple(rows)


# ----------------------------------------------------------------------------------------------------------------
# the benchmark


def _slam_figures(row: dict[str, Any] | None, ate: str) -> dict[str, Any]:
    row = row or {}
    return {"ate": row.get(ate), "heldout_psnr_db": row.get("heldout_psnr_db"), "classes": row.get("classes"),
            "seeds": row.get("seeds"), "failed_seeds": row.get("failed_seeds")}


def summarize_detectors(dets: list[StudyDetector], rows: tuple, slam: dict[str, Any], paths: list[Path] | None = None,
                        seed: int = 0) -> dict[str, Any]:
    """The artefact's body from ``bench_slam``'s payload of one suite: per detector its study and SLAM figures,
    the reference rows, and the correlations of consistency with each outcome (over the detectors with a study
    consistency and the outcome measured)."""
    ate = slam.get("ate", "ate_rmse_m")
    by_name = {r["name"]: r for r in slam["rows"]}
    out_dets = []
    for k, (d, row) in enumerate(zip(dets, rows)):
        f = d.file
        cal = f.calibration
        out_dets.append({
            "metric": d.metric, "row": row.name, "study_rank": d.study_rank, "calibrated_on": d.calibrated_on,
            "detector_file": str(paths[k]) if paths else None, "threshold": f.threshold, "rule": f.rule,
            "relative_ratio": (f.threshold_policy or {}).get("ratio"),
            "consistency": f.consistency, "accuracy": f.accuracy, "effect_size": f.effect_size,
            "calibration_balanced_accuracy": cal.balanced_accuracy if cal else d.max_balanced_accuracy,
            "auc": d.auc, "auc_of": "study pooled unpaired" if d.calibrated_on == "study" else "sidecar validation",
            "max_balanced_accuracy": d.max_balanced_accuracy, "loso_worst": d.loso_worst, "note": d.note,
            **_slam_figures(by_name.get(row.name), ate)})
    refs = [{"row": r, "description": by_name[r]["description"], **_slam_figures(by_name[r], ate)}
            for r in REFERENCE_ROWS if r in by_name]
    correlations = {}
    for fig, better in OUTCOMES:
        use = [d for d in out_dets if d["consistency"] is not None and d[fig] is not None]
        c = correlate([d["consistency"] for d in use], [d[fig]["mean"] for d in use], better, seed)
        correlations[ate if fig == "ate" else fig] = {**c, "detectors": [d["metric"] for d in use]}
    return {"detectors": out_dets, "reference": refs, "correlations": correlations}


def bench_detectors(study: str | Path, top: int = 5, learned: bool = True, suite: str = DEFAULT_SUITE,
                    seeds: int = 3, frames: int | None = None, threshold_policy: str | None = None,
                    shared_data: str | Path | None = None, work: str | Path | None = None, threads: int | None = 2,
                    width: int = 320, height: int = 240, out_dir: str | Path | None = None, write: bool = True,
                    progress: Callable[[str], None] | None = print) -> dict[str, Any]:
    """Route the study's detectors through ``blurbench slam`` on ``suite`` (module docstring); returns the payload
    and, with ``write``, writes ``detectors-slam[-<suite>].json`` + ``.md`` + ``.png`` into ``out_dir`` (default
    ``reports/bench``). ``work`` (default ``out/bench-slam``, shared with ``bench slam``): inputs, runs, detector
    files."""
    from . import bench as B

    if suite not in B.SUITES:
        raise ConfigError(f"unknown suite {suite!r} (known: {', '.join(B.SUITES)})")
    if threshold_policy is not None and threshold_policy not in ("relative", "fixed"):
        raise ConfigError(f"threshold policy {threshold_policy!r}: relative or fixed")
    work = Path(work) if work else Path("out") / "bench-slam"
    st = read_study(study)
    dets = study_detectors(st, top, learned)
    paths = [write_detector(d, work / "detectors") for d in dets]
    rows = detector_rows(dets, paths, threshold_policy)
    slam = B.bench_slam((suite,), seeds=seeds, rows=(*REFERENCE_ROWS, *(r.name for r in rows)),
                        frames={suite: frames} if frames else None, shared_data=shared_data, work=work,
                        threads=threads, width=width, height=height, write=False, progress=progress,
                        extra_rows=rows)[suite]
    payload = {"suite": suite, "data_kind": slam["data_kind"], "description": slam["description"], "ate": slam["ate"],
               "frames": slam["frames"], "seeds": seeds, "resolution": slam["resolution"],
               "study": {"path": str(st.path), "pairs": st.pairs, "created": st.created,
                         "top": top, "learned": learned},
               "threshold_policy": threshold_policy or ("each detector file's threshold_policy: the study's policy "
                                                        "at the metric's own calibrated ratio"),
               **summarize_detectors(dets, rows, slam, paths),
               "statistics": "mean ± spread over seeds (spread = sample standard deviation); Spearman's rho of the "
                             "study's consistency against each outcome's mean, ties as average ranks, p-value from "
                             "the exact permutation distribution (all n! orderings)",
               "runs": slam["runs"], "wall_s": slam["wall_s"]}
    if write:
        from ..artifacts import write_artifact
        from ..io import write_text_atomic

        name = "detectors-slam" if suite == DEFAULT_SUITE else f"detectors-slam-{suite}"
        path = write_artifact(name, payload, out_dir, threads)
        write_text_atomic(path.with_suffix(".md"), format_markdown(payload))
        plot_detectors(payload, path.with_suffix(".png"))
        if progress:
            progress(f"wrote {path} (+ .md, .png)")
    return payload


# ----------------------------------------------------------------------------------------------------------------
# tables and plot


def _ms(s: dict[str, Any] | None, scale: float = 1.0, d: int = 2) -> str:
    return "—" if not s else f"{s['mean'] * scale:.{d}f} ± {s['spread'] * scale:.{d}f}"


def _num(v: Any, d: int = 3) -> str:
    return "—" if v is None else ("∞" if isinstance(v, float) and math.isinf(v) else f"{v:.{d}f}")


def _classes(c: dict[str, int] | None) -> str:
    return "—" if not c else ", ".join(f"{k} {v}" for k, v in sorted(c.items()))


def format_markdown(p: dict[str, Any]) -> str:
    """The artefact as Markdown: the detector table, the reference rows, the correlations."""
    ate = p["ate"]
    ate_label = "ATE Sim(3) (cm)" if ate == "ate_sim3_rmse_m" else "ATE (cm)"
    lines = [f"# Detector proxy vs SLAM outcome — {p['suite']} ({p['data_kind']}, {p['seeds']} seed(s))", "",
             f"Study: `{p['study']['path']}` ({p['study']['pairs']} pairs). Threshold policy: {p['threshold_policy']}. "
             f"{p['frames']} frames per run at {p['resolution'][0]}x{p['resolution'][1]}; {p['statistics']}.", "",
             f"| detector | study rank | consistency | pair accuracy (%) | AUC | threshold | relative ratio | "
             f"{ate_label} | held-out PSNR (dB) | classes (all seeds) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for d in p["detectors"]:
        auc = _num(d["auc"]) + ("" if d["calibrated_on"] == "study" else " (validation)")
        lines.append(f"| {d['metric']} | {d['study_rank'] or '—'} | {_num(d['consistency'])} | "
                     f"{_num(d['accuracy'], 1)} | {auc} | {d['threshold']:.4g} ({d['calibrated_on']}) | "
                     f"{_num(d.get('relative_ratio'))} | {_ms(d['ate'], 100, 3)} | {_ms(d['heldout_psnr_db'])} | "
                     f"{_classes(d['classes'])} |")
    for r in p["reference"]:
        lines.append(f"| *{r['row']}* ({r['description']}) | | | | | | | {_ms(r['ate'], 100, 3)} | "
                     f"{_ms(r['heldout_psnr_db'])} | {_classes(r['classes'])} |")
    notes = [d for d in p["detectors"] if d["note"]]
    lines += [""] + [f"- {d['metric']}: {d['note']}." for d in notes] + ([""] if notes else [])
    lines += ["## Rank correlation of consistency with the SLAM outcome", "",
              "| outcome | better | n | Spearman ρ | p (two-sided) | p (one-sided) | critical \\|ρ\\| 5 % "
              "two-sided / one-sided | sign a working proxy gives | significant |",
              "|---|---|---|---|---|---|---|---|---|"]
    for fig, c in p["correlations"].items():
        lines.append(f"| {fig} | {c['better']} | {c['n']} | {_num(c['rho'])} | {_num(c['p_value'])} | "
                     f"{_num(c['p_one_sided'])} | {_num(c['critical_rho_two_sided'])} / "
                     f"{_num(c['critical_rho_one_sided'])} | {c['expected_sign']} "
                     f"({'yes' if c['proxy_direction'] else 'no' if c['proxy_direction'] is not None else '—'}) | "
                     f"{'yes' if c['significant'] else 'no' if c['significant'] is not None else '—'} |")
    c0 = next(iter(p["correlations"].values()), None)
    if c0:
        lines += ["", f"Critical values: {c0['critical_method']}, α = {ALPHA} (n = 6: 0.886 two-sided, 0.829 "
                      "one-sided). p-values: the same permutation distribution of the observed ranks (ties kept), "
                      f"{c0['method']}. The correlation uses the detectors the study gave a consistency: "
                      f"{', '.join(c0['detectors']) or 'none'}."]
    return "\n".join(lines) + "\n"


def plot_detectors(p: dict[str, Any], path: Path) -> Path:
    """Consistency (x) against ATE and against held-out PSNR (y, mean ± spread), points labelled by metric; the
    reference rows and detectors without a study consistency as horizontal lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    ate = p["ate"]
    for ax, (key, label, scale) in zip(axes, (("ate", "ATE RMSE (cm)" + (", Sim(3)" if ate == "ate_sim3_rmse_m"
                                                                          else ""), 100.0),
                                              ("heldout_psnr_db", "held-out PSNR (dB)", 1.0))):
        for d in p["detectors"]:
            s = d[key]
            c = d["consistency"]
            if not s:
                continue
            if c is None or not math.isfinite(c):
                ax.axhline(s["mean"] * scale, color="#55a868", ls=":", lw=1.2)
                ax.annotate(f"{d['metric']} (no study consistency)", (0.01, s["mean"] * scale),
                            xycoords=("axes fraction", "data"), fontsize=8, color="#55a868", va="bottom")
                continue
            ax.errorbar(c, s["mean"] * scale, yerr=s["spread"] * scale, fmt="o", color="#4c72b0", capsize=3)
            ax.annotate(d["metric"], (c, s["mean"] * scale), textcoords="offset points", xytext=(5, 4), fontsize=8)
        for r in p["reference"]:
            s = r[key]
            if s:
                ax.axhline(s["mean"] * scale, color="#999999", ls="--", lw=1)
                ax.annotate(r["row"], (0.99, s["mean"] * scale), xycoords=("axes fraction", "data"), ha="right",
                            va="bottom", fontsize=8, color="#666666")
        corr = p["correlations"].get(ate if key == "ate" else key) or {}
        rho = corr.get("rho")
        ax.set_title(f"{label}: Spearman ρ = {_num(rho, 2)}, p = {_num(corr.get('p_value'), 3)} "
                     f"(n = {corr.get('n', 0)})", fontsize=9)
        ax.set_xlabel("study consistency (accuracy · |d| / 100)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    fig.suptitle(f"bench detectors — {p['suite']} ({p['data_kind']}): {p['seeds']} seed(s), mean ± spread; "
                 "lower ATE and higher PSNR are better", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    from ..io import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
    return path

"""``blurbench rank-metrics``: score sharp/blurry pairs with the panel, rank the metrics by the paper's
consistency score, and write the detector a SLAM system will load.

Inputs (:func:`load_pairs`):
- a pair dataset: ``pairs.csv`` (columns ``sharp, blur`` and optionally ``blur_type, blur_amount_px, source``)
  beside the images, as written by ``blurbench synthesize --pairs``;
- a folder with ``sharp/`` and ``blur/`` (or ``blurry/``) sub-folders whose files share names;
- a sequence plus sharp-frame annotations (one 0-based frame index per line, like the I2-SLAM lists): every
  other frame is paired with the nearest annotated sharp frame in time (within ``max_gap_s``);
- the Levin et al. camera-shake benchmark layout (``gt/imX.png``, ``imX_kernelY_img.png``).

Unpaired labelled images (:func:`load_labels`: ``sharp=DIR``, ``blurry=DIR`` or a CSV; :func:`labels_from_frame_lists`
for published sharp-frame lists) join the detector-user statistics (:func:`detector_study`) only.

Outputs (``--out DIR``): ``scores.csv`` (pair, metric, sharp_score, blur_score), ``ranking.csv``,
``ranking_by_group.csv`` (by blur type, by blur-amount tercile, by source), ``ranking.md``,
``consistency.png``, ``distributions.png``, ``roc.png`` + ``roc.csv`` (the detector's ROC) and ``detector.json``
(the format: :mod:`blurbench.metrics.detector`; the metric and threshold policy chosen by :func:`select_detector`,
whose rule is :data:`SELECTION_RULE` — not simply the highest consistency, which is the paper's choice but whose
fixed threshold does not transfer to unseen sources); the detector-user study (:func:`write_detector_study`):
``detection.csv`` / ``.md``, ``by_source.csv``, ``by_amount.csv``, ``transfer.csv``, ``policy_transfer.csv``,
``selection_stability.csv`` (:func:`selection_stability`), ``robustness.csv``,
``timing.csv``, ``roc_by_source.png``, ``accuracy_vs_amount.png``, ``transfer.png``. ``ranking_by_group.csv`` also
groups by graded amount (pairs.csv ``amount_px``), by type × amount and by sensor condition.
"""

from __future__ import annotations

import csv
import io as _io
import logging
import math
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..errors import ConfigError, DataFormatError, DataMissingError
from ..io import IMAGE_EXTENSIONS, atomic_path, write_text_atomic
from .detector import CALIBRATION_METHOD, POLICY_METHOD, TRANSFER_METHOD, Calibration, DetectorFile
from .registry import resolve
from .scoring import default_cache_path, offline_panel, score_files
from .study import calibrate_threshold, pair_statistics, rank

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Pair:
    name: str
    sharp: Path
    blur: Path
    blur_type: str = "unknown"
    amount: float | None = None
    source: str = ""
    grade_px: float | None = None
    """The graded amount asked for (pairs.csv ``amount_px``; synthesize ``--pair-amounts``), pixels."""
    condition: str = ""
    """The sensor condition of both images (pairs.csv ``condition``: clean, noise, jpeg, noise+jpeg)."""


def _pairs_from_csv(root: Path) -> list[Pair]:
    path = root / "pairs.csv"
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        if not reader.fieldnames or not {"sharp", "blur"} <= set(reader.fieldnames):
            raise DataFormatError(path, f"header {reader.fieldnames}", line=1,
                                  expected="columns sharp, blur (and optionally blur_type, blur_amount_px, source)")
        pairs = []
        for lineno, r in enumerate(reader, start=2):
            amt = r.get("blur_amount_px") or None
            try:
                amount = float(amt) if amt not in (None, "") else None
            except ValueError:
                raise DataFormatError(path, f"blur_amount_px {amt!r} is not a number", line=lineno) from None
            g = r.get("amount_px") or None
            try:
                grade = float(g) if g not in (None, "") else None
            except ValueError:
                raise DataFormatError(path, f"amount_px {g!r} is not a number", line=lineno) from None
            pairs.append(Pair(Path(r["blur"]).stem, root / r["sharp"], root / r["blur"], r.get("blur_type") or
                              "unknown", amount, r.get("source") or root.name, grade, r.get("condition") or ""))
    return pairs


def _pairs_from_folders(root: Path) -> list[Pair]:
    sharp_dir = root / "sharp"
    blur_dir = next((root / n for n in ("blur", "blurry") if (root / n).is_dir()), None)
    assert blur_dir is not None
    sharp = {p.stem: p for p in sharp_dir.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS}
    blur = {p.stem: p for p in blur_dir.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS}
    names = sorted(set(sharp) & set(blur))
    lonely = sorted(set(sharp) ^ set(blur))
    if lonely:
        log.warning("%s: %d image(s) without a partner ignored: %s", root, len(lonely), ", ".join(lonely[:5]))
    return [Pair(n, sharp[n], blur[n], "unknown", None, root.name) for n in names]


LEVIN_BLURRED = re.compile(r"^(im\d+)_kernel(\d+)_img$")
"""Blurred images of the Levin et al. (CVPR 2009) camera-shake benchmark: ``imX_kernelY_img.png`` = ``gt/imX.png``
convolved with the recorded hand-shake kernel ``gt/kernelY.png``."""


def _is_levin(root: Path) -> bool:
    return (root / "gt").is_dir() and any(LEVIN_BLURRED.match(p.stem) for p in root.glob("*.png"))


def _pairs_from_levin(root: Path) -> list[Pair]:
    """Each blurred image of the Levin benchmark against its sharp ground truth (real camera-shake kernels)."""
    pairs = []
    for p in sorted(root.glob("*.png")):
        mt = LEVIN_BLURRED.match(p.stem)
        if mt:
            pairs.append(Pair(p.stem, root / "gt" / f"{mt.group(1)}.png", p, "camera_shake", None, root.name))
    return pairs


def _pairs_from_annotations(seq_arg: str, annotations: Path, max_gap_s: float) -> list[Pair]:
    from ..datasets import open_sequence

    seq = open_sequence(seq_arg)
    sharp_idx = []
    for lineno, line in enumerate(annotations.read_text().splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        try:
            k = int(s.split()[0])
        except ValueError:
            raise DataFormatError(annotations, f"not a frame index: {s!r}", line=lineno,
                                  expected="one 0-based frame index per line") from None
        if not 0 <= k < len(seq):
            raise DataFormatError(annotations, f"frame index {k} outside the sequence's {len(seq)} frames",
                                  line=lineno)
        sharp_idx.append(k)
    if not sharp_idx:
        raise DataFormatError(annotations, "no sharp frame listed", expected="one 0-based frame index per line")
    ts = seq.timestamps_s
    sharp_idx = np.array(sorted(set(sharp_idx)))
    pairs = []
    for i, f in enumerate(seq):
        if i in set(sharp_idx.tolist()) or f.rgb_path is None:
            continue
        j = int(sharp_idx[np.argmin(np.abs(ts[sharp_idx] - ts[i]))])
        if abs(ts[j] - ts[i]) <= max_gap_s:
            pairs.append(Pair(f.name, seq[j].rgb_path, f.rgb_path, "natural", None, seq.name))
    return pairs


ANNOTATION_MAX_GAP_S = 0.5
"""Default largest time between a frame and the annotated sharp frame it is paired with, seconds (15 frames at
30 Hz)."""
AMOUNT_GROUP_MIN_PAIRS = 6
"""Pairs with a blur amount needed before the study also groups them by amount tercile (at least two per
tercile)."""


def load_pairs(path: str | Path, annotations: str | Path | None = None,
               max_gap_s: float = ANNOTATION_MAX_GAP_S) -> list[Pair]:
    """Pairs from any of the three inputs (module docstring). Missing image files are listed in one error."""
    root = Path(path)
    if annotations is not None:
        pairs = _pairs_from_annotations(str(path), Path(annotations), max_gap_s)
    elif (root / "pairs.csv").is_file():
        pairs = _pairs_from_csv(root)
    elif _is_levin(root):
        pairs = _pairs_from_levin(root)
    elif (root / "sharp").is_dir() and any((root / n).is_dir() for n in ("blur", "blurry")):
        pairs = _pairs_from_folders(root)
    else:
        raise DataMissingError(f"{root}: not a pair dataset", hint="give a folder with pairs.csv, or sharp/ and blur/ "
                               "sub-folders, or the Levin camera-shake layout (gt/imX.png, imX_kernelY_img.png), or "
                               "a sequence with --sharp-frames FILE")
    missing = sorted({str(p) for pr in pairs for p in (pr.sharp, pr.blur) if not p.is_file()})
    if missing:
        raise DataMissingError(f"{len(missing)} image(s) of the pair dataset are missing:\n  " +
                               "\n  ".join(missing[:20]) + ("\n  ..." if len(missing) > 20 else ""))
    if not pairs:
        raise DataMissingError(f"{root}: no pairs found")
    _check_pair_sizes(pairs)
    return pairs


def _check_pair_sizes(pairs: list[Pair]) -> None:
    """Both images of a pair must have the same size (read from the file headers, no decoding)."""
    from PIL import Image

    bad: list[tuple[Pair, str]] = []
    for p in pairs:
        with Image.open(p.sharp) as a, Image.open(p.blur) as b:
            if a.size != b.size:
                bad.append((p, f"{p.name}: sharp {p.sharp} is {a.size[0]}x{a.size[1]}, blurry {p.blur} is "
                               f"{b.size[0]}x{b.size[1]}"))
    if bad:
        raise DataFormatError(bad[0][0].blur, f"{len(bad)} pair(s) of different sizes:\n  " +
                              "\n  ".join(msg for _, msg in bad[:20]),
                              expected="the sharp and blurry images of a pair have the same size")


def _groups(pairs: list[Pair]) -> dict[str, list[int]]:
    g: dict[str, list[int]] = {}
    for k, p in enumerate(pairs):
        g.setdefault(f"blur_type={p.blur_type}", []).append(k)
        g.setdefault(f"source={p.source}", []).append(k)
        if p.grade_px is not None:
            g.setdefault(f"amount_px={p.grade_px:g}", []).append(k)
            g.setdefault(f"blur_type={p.blur_type},amount_px={p.grade_px:g}", []).append(k)
        if p.condition:
            g.setdefault(f"condition={p.condition}", []).append(k)
    amounts = np.array([p.amount if p.amount is not None else np.nan for p in pairs])
    ok = np.isfinite(amounts)
    if ok.sum() >= AMOUNT_GROUP_MIN_PAIRS:
        q1, q2 = np.quantile(amounts[ok], [1 / 3, 2 / 3])
        for k, a in enumerate(amounts):
            if np.isfinite(a):
                label = "low" if a <= q1 else ("mid" if a <= q2 else "high")
                g.setdefault(f"amount={label} ({'≤' if label != 'high' else '>'}"
                             f"{q1 if label == 'low' else q2:.2f} px)", []).append(k)
    return g


def rank_metrics(pairs: list[Pair], out_dir: str | Path, metrics: list[str] | None = None, workers: int = 1,
                 n_boot: int = 1000, seed: int = 0, cache: Path | None | str = "default",
                 progress: bool = True, inputs: dict[str, Any] | None = None, executor: str | Any | None = None,
                 scheduler: str | None = None, labelled: list[LabelledImage] | None = None,
                 timing: bool = True) -> dict[str, Any]:
    """Run the study on ``pairs`` and write every output into ``out_dir``, ``config.yaml`` (these arguments)
    included; returns the summary. ``inputs``: where the pairs came from (e.g. the :func:`load_pairs` arguments),
    recorded at the top of ``config.yaml``. ``labelled``: unpaired labelled images (:func:`load_labels`) for the
    detector statistics (:func:`detector_study`); ``timing``: time every metric per frame (:func:`time_metrics`).
    ``workers``, ``executor``, ``scheduler``: where the images are scored
    (:func:`blurbench.metrics.scoring.score_files`); the outputs do not depend on them."""
    import yaml

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "config.yaml", yaml.safe_dump(
        {**(inputs or {}), "num_pairs": len(pairs), "labelled_images": len(labelled or []),
         "metrics": list(metrics) if metrics else "offline panel", "bootstrap": n_boot, "seed": seed,
         "workers": workers,
         "cache": str(cache) if cache not in (None, "default") else cache is not None}, sort_keys=False))
    names = [resolve(m).name for m in (metrics or offline_panel())]
    if not names:
        raise ConfigError("no metric to rank")
    files = sorted({p.sharp for p in pairs} | {p.blur for p in pairs} | {x.path for x in labelled or []})
    cache_path = default_cache_path() if cache == "default" else (Path(cache) if cache else None)
    rows = score_files(files, names, workers=workers, cache=cache_path, progress=progress, executor=executor,
                       scheduler=scheduler)
    by_file = {r["image"]: r for r in rows}

    scores_buf = _io.StringIO()
    sw = csv.writer(scores_buf, lineterminator="\n")
    sw.writerow(["pair", "metric", "sharp_score", "blur_score", "blur_type", "blur_amount_px", "source"])
    native: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    dropped: dict[str, int] = {}
    for m in names:
        s = np.array([by_file[str(p.sharp)][m] if by_file[str(p.sharp)][m] is not None else np.nan for p in pairs])
        b = np.array([by_file[str(p.blur)][m] if by_file[str(p.blur)][m] is not None else np.nan for p in pairs])
        ok = np.isfinite(s) & np.isfinite(b)
        dropped[m] = int((~ok).sum())
        native[m] = (s, b, ok)
        for p, sv, bv in zip(pairs, s, b):
            sw.writerow([p.name, m, "" if np.isnan(sv) else repr(float(sv)), "" if np.isnan(bv) else repr(float(bv)),
                         p.blur_type, "" if p.amount is None else p.amount, p.source])
    write_text_atomic(out / "scores.csv", scores_buf.getvalue())

    def normalised(m: str, sel: np.ndarray | None = None):
        s, b, ok = native[m]
        keep = ok if sel is None else ok & sel
        sign = -1.0 if resolve(m).lower_better else 1.0
        return sign * s[keep], sign * b[keep]

    ranking = rank({m: normalised(m) for m in names if native[m][2].any()}, n_boot=n_boot, seed=seed)
    for r in ranking:
        r["pairs_undefined"] = dropped[r["metric"]]
        r["lower_better"] = resolve(r["metric"]).lower_better
    for m in names:
        if not native[m][2].any():
            ranking.append({"metric": m, "n": 0, "pairs_undefined": dropped[m], "note": "undefined on every pair"})
    cols = ["metric", "accuracy", "mean_improvement", "sigma_delta", "effect_size", "consistency",
            "accuracy_ci_low", "accuracy_ci_high", "effect_size_ci_low", "effect_size_ci_high", "consistency_ci_low",
            "consistency_ci_high", "n", "pairs_undefined", "lower_better", "mean_signed_improvement"]
    _write_csv(out / "ranking.csv", ranking, cols)

    group_rows = []
    for g, idx in _groups(pairs).items():
        sel = np.zeros(len(pairs), dtype=bool)
        sel[idx] = True
        for m in names:
            s, b = normalised(m, sel)
            if len(s):
                group_rows.append({"group": g, "metric": m, **pair_statistics(s, b)})
    _write_csv(out / "ranking_by_group.csv", group_rows, ["group", "metric", "n", "accuracy", "mean_improvement",
                                                          "sigma_delta", "effect_size", "consistency"])

    images = labelled_images(pairs, labelled)
    values = {m: {k: (r[m] if r[m] is not None else math.nan) for k, r in by_file.items()} for m in names}
    study = detector_study(images, values, names, _graded_pair_accuracy(pairs, names, normalised))
    order = [r["metric"] for r in ranking]

    data_sources = sorted({p.source for p in pairs})
    choice = select_detector(study["summary"], ranking, data_sources)
    stability = selection_stability(study, ranking, data_sources, seed=seed) if choice else {}
    if stability:
        _write_csv(out / "selection_stability.csv",
                   [{"metric": k, "chosen_fraction": v["chosen"], "resamples": v["resamples"]}
                    for k, v in sorted(stability.items(), key=lambda kv: -kv[1]["chosen"])],
                   ["metric", "chosen_fraction", "resamples"])
    best = next((r for r in ranking if r["metric"] == choice["metric"]), None) if choice else None
    detector = None
    if best is not None:
        m = best["metric"]
        s, b, ok = native[m]
        pt = study["policy_transfer"].get(m)
        th = calibrate_threshold(s[ok], b[ok], resolve(m).lower_better)
        detector = DetectorFile(
            metric=m, lower_better=resolve(m).lower_better, threshold=th.threshold, blurry_when=th.blurry_when,
            calibration=Calibration(CALIBRATION_METHOD, th.balanced_accuracy, th.tpr, th.tnr, th.auc, int(ok.sum())),
            consistency=float(best["consistency"]), accuracy=float(best["accuracy"]),
            effect_size=float(best["effect_size"]), created=time.strftime("%Y-%m-%dT%H:%M:%S"), blurbench=__version__,
            data=tuple(data_sources), threshold_policy=_policy_record(choice["policy"], pt),
            selection={k: choice[k] for k in ("rule", "policy_reason", "candidates", "excluded")},
            sources=_source_rates(images, values[m], resolve(m).lower_better, th.threshold),
            transfer={"method": TRANSFER_METHOD, "held_out": {
                t["calibrated_on"][len("all but "):]: {k: t[k] for k in ("threshold", "sharp", "blurry", "tpr", "tnr",
                                                                        "balanced_accuracy")}
                for t in study["transfer"] if t["metric"] == m and t["calibrated_on"].startswith("all but ")}})
        detector.write(out / "detector.json")
        write_text_atomic(out / "roc.csv", "false_positive_rate,true_positive_rate\n" +
                          "".join(f"{a!r},{b!r}\n" for a, b in zip(th.roc_fpr, th.roc_tpr)))
        _plots(out, ranking, native, th, m)
    write_text_atomic(out / "ranking.md", ranking_markdown(ranking, len(pairs), detector, stability))
    timed = []
    if timing and files:
        timed = time_metrics(names, pairs[0].sharp if pairs else files[0], progress=progress)
    write_detector_study(out, study, timed, order)
    return {"pairs": len(pairs), "metrics": len(names), "ranking": ranking,
            "detector": detector.to_dict() if detector else None, "detection": study["summary"]}


POLICY_MIN_BLUR_PX = 2.0
"""The policy comparison (:func:`blurbench.metrics.study.policy_transfer`, ``policy_transfer.csv``) and the
detector selection judge blur of at least this graded amount (pixels; ungraded real blur always counts): below it a
frame is barely blurry, and no detector is asked to find it (issue 13's target: blur ≥ 2 px)."""
SELECTION_TARGET = 0.85
"""The worst held-out balanced accuracy at which a fixed threshold counts as transferring (issue 13's target)."""
SELECTION_TIE = 0.01
"""Worst held-out balanced accuracies within this of the best are a tie, broken by consistency."""
SELECTION_RULE = (
    "eligible: metrics defined on every labelled image and not trained on any of the study's sources (their "
    "figures here would not be held-out); policy: fixed when an eligible metric's fixed threshold keeps a worst "
    f"held-out balanced accuracy >= {SELECTION_TARGET} (leave one source out, blur >= {POLICY_MIN_BLUR_PX:g} px), "
    "relative otherwise; metric: the eligible metric with the highest worst held-out balanced accuracy under that "
    f"policy, metrics within {SELECTION_TIE} of it ranked by consistency")
"""The documented rule :func:`select_detector` applies (recorded in ``detector.json`` ``selection.rule``)."""
SELECTION_CANDIDATES = 10
"""Candidates recorded in ``detector.json`` ``selection.candidates`` (the best by the rule's key)."""


def select_detector(summary: list[dict[str, Any]], ranking: list[dict[str, Any]], data_sources: list[str]
                    ) -> dict[str, Any] | None:
    """The detector a study recommends, by :data:`SELECTION_RULE`, from :func:`detector_study`'s ``summary`` rows
    (``fixed_loso_worst``, ``relative_loso_worst``, ``images_undefined``) and the consistency ``ranking``.

    Returns ``{"metric", "policy": "fixed" | "relative", "policy_reason", "rule", "candidates": [{metric,
    fixed_loso_worst, relative_loso_worst, consistency}], "excluded": {metric: reason}}``; None when no metric is
    eligible. A study without the policy comparison (fewer than two sources with both classes) falls back to the
    paper's choice, the highest consistency, with the fixed policy."""
    cons = {r["metric"]: float(r["consistency"]) for r in ranking if r.get("n")}
    excluded: dict[str, str] = {}
    rows = []
    for r in summary:
        m = r["metric"]
        if m not in cons:
            excluded[m] = "not ranked (undefined on every pair)"
            continue
        trained = sorted(set(resolve(m).trained_on) & set(data_sources))
        if trained:
            excluded[m] = f"trained on the study's source(s) {', '.join(trained)}"
        elif r.get("images_undefined"):
            excluded[m] = f"undefined on {r['images_undefined']} labelled image(s)"
        else:
            rows.append(r)
    with_policy = [r for r in rows if "relative_loso_worst" in r and "fixed_loso_worst" in r]
    if not with_policy:
        if not rows:
            return None
        m = max(rows, key=lambda r: cons[r["metric"]])["metric"]
        return {"metric": m, "policy": "fixed", "rule": SELECTION_RULE, "excluded": excluded, "candidates": [],
                "policy_reason": "no policy comparison (fewer than two held-out sources with both classes): the "
                                 "paper's choice, the highest consistency, at its fixed threshold"}
    best_fixed = max(float(r["fixed_loso_worst"]) for r in with_policy)
    policy = "fixed" if best_fixed >= SELECTION_TARGET else "relative"
    key = f"{policy}_loso_worst"
    top = max(float(r[key]) for r in with_policy)
    tied = [r for r in with_policy if float(r[key]) >= top - SELECTION_TIE]
    m = max(tied, key=lambda r: (cons[r["metric"]], -with_policy.index(r)))["metric"]
    best_rel = max(float(r["relative_loso_worst"]) for r in with_policy)
    reason = (f"the best fixed threshold's worst held-out balanced accuracy is {best_fixed:.3f} "
              f"({'>=' if policy == 'fixed' else '<'} {SELECTION_TARGET}); the best relative policy's is "
              f"{best_rel:.3f}")
    ordered = sorted(with_policy, key=lambda r: (-float(r[key]), -cons[r["metric"]]))[:SELECTION_CANDIDATES]
    candidates = [{"metric": r["metric"], "fixed_loso_worst": float(r["fixed_loso_worst"]),
                   "relative_loso_worst": float(r["relative_loso_worst"]), "consistency": cons[r["metric"]]}
                  for r in ordered]
    return {"metric": m, "policy": policy, "policy_reason": reason, "rule": SELECTION_RULE, "candidates": candidates,
            "excluded": excluded}


SELECTION_BOOTSTRAP = 200
"""Bootstrap resamples of :func:`selection_stability`."""


def selection_stability(study: dict[str, Any], ranking: list[dict[str, Any]], data_sources: list[str],
                        n_boot: int = SELECTION_BOOTSTRAP, seed: int = 0) -> dict[str, dict[str, Any]]:
    """How often :func:`select_detector` picks each metric when each held-out source's judged images are resampled
    with replacement (sharp and blurry separately, the same draw for every metric; each source's context, the
    reference of the relative policy, kept): ``{metric: {"chosen": fraction, "resamples": n}}`` over the metrics
    picked at least once. A choice picked in most resamples is the study's; one that changes with the draw is not."""
    from .study import policy_transfer

    inputs = study.get("policy_inputs") or {}
    if not inputs:
        return {}
    base = {r["metric"]: r for r in study["summary"]}
    lengths = {m: {k: (len(v[0]), len(v[1])) for k, v in src.items()} for m, (src, _) in inputs.items()}
    shape = max(lengths.values(), key=lambda d: sum(a + b for a, b in d.values()))
    same = [m for m in inputs if lengths[m] == shape]  # metrics defined on the same images share the draw
    rng = np.random.default_rng(seed)
    counts: dict[str, int] = {}
    for _ in range(n_boot):
        draw = {k: (rng.integers(0, a, a), rng.integers(0, b, b)) for k, (a, b) in shape.items()}
        summary = []
        for r in study["summary"]:
            m = r["metric"]
            if m not in same:
                summary.append({k: v for k, v in r.items() if k not in ("fixed_loso_worst", "relative_loso_worst")})
                continue
            src, ctx = inputs[m]
            pt = policy_transfer({k: (v[0][draw[k][0]], v[1][draw[k][1]]) for k, v in src.items()}, ctx)
            row = dict(base[m])
            for pol in ("fixed", "relative"):
                row[f"{pol}_loso_worst"] = min(v[pol]["balanced_accuracy"] for v in pt["held_out"].values())
            summary.append(row)
        c = select_detector(summary, ranking, data_sources)
        if c is not None:
            counts[c["metric"]] = counts.get(c["metric"], 0) + 1
    return {m: {"chosen": n / n_boot, "resamples": n_boot} for m, n in counts.items()}


def _policy_record(policy: str, pt: dict[str, Any] | None) -> dict[str, Any] | None:
    """``detector.json`` ``threshold_policy`` for the chosen metric's policy transfer ``pt``."""
    if pt is None:
        return {"name": "fixed", "method": "no policy comparison in this study", "min_blur_px": POLICY_MIN_BLUR_PX,
                "held_out": {}}
    rec: dict[str, Any] = {"name": policy, "method": POLICY_METHOD, "min_blur_px": POLICY_MIN_BLUR_PX}
    if policy == "relative":
        pooled = pt["pooled"]["relative"]
        rec.update(ratio=pooled["ratio"], percentile=pt["percentile"], balanced_accuracy=pooled["balanced_accuracy"])
    level = "threshold" if policy == "fixed" else "ratio"
    rec["held_out"] = {src: {"policy": policy, **{k: v[policy][k] for k in ("sharp", "blurry", "tpr", "tnr",
                                                                          "balanced_accuracy", level)}}
                       for src, v in pt["held_out"].items()}
    return rec


def _graded_pair_accuracy(pairs: list[Pair], names: list[str], normalised) -> dict[str, dict[tuple[str, float], float]]:
    """The paper's pair accuracy (%) per metric at every (blur type or ``"all"``, graded amount)."""
    out: dict[str, dict[tuple[str, float], float]] = {}
    grades = np.array([p.grade_px if p.grade_px is not None else np.nan for p in pairs])
    types = np.array([p.blur_type for p in pairs])
    if not np.isfinite(grades).any():
        return out
    for m in names:
        out[m] = {}
        for a in sorted(set(grades[np.isfinite(grades)].tolist())):
            for typ in ("all", "motion", "defocus", "mixed"):
                sel = (grades == a) & ((types == typ) if typ != "all" else True)
                s, b = normalised(m, sel)
                if len(s):
                    out[m][(typ, a)] = pair_statistics(s, b)["accuracy"]
    return out


def _source_rates(images: list[LabelledImage], values: dict[str, float], lower_better: bool, threshold: float
                  ) -> dict[str, dict[str, Any]]:
    """Per source: the counts and rates of a native-unit ``threshold`` (the ``sources`` field of detector.json)."""
    from .study import rates_at

    sign = -1.0 if lower_better else 1.0
    out = {}
    for src in sorted({x.source for x in images}):
        h = {lab: np.array([sign * values.get(str(x.path), math.nan) for x in images
                            if x.source == src and x.label == lab]) for lab in LABELS}
        s, b = (h[k][np.isfinite(h[k])] for k in LABELS)
        r = rates_at(s, b, sign * threshold)
        out[src] = {"sharp": len(s), "blurry": len(b), "tpr": r["tpr"], "tnr": r["tnr"],
                    "balanced_accuracy": r["balanced_accuracy"] if len(s) and len(b) else math.nan}
    return out


def _write_csv(path: Path, rows: list[dict[str, Any]], cols: list[str]) -> None:
    buf = _io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None or (isinstance(r.get(k), float) and math.isnan(r[k])) else r.get(k))
                    for k in cols})
    write_text_atomic(path, buf.getvalue())


def ranking_markdown(ranking: list[dict[str, Any]], n_pairs: int, detector: DetectorFile | None,
                     stability: dict[str, dict[str, Any]] | None = None) -> str:
    def f(v, d=2):
        return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{d}f}"

    lines = [f"# Blur-detector ranking ({n_pairs} pairs)", "",
             "Sorted like the paper's Table iqa_metrics: consistency = accuracy · |d| / 100 (95 % bootstrap CIs).", "",
             "| # | metric | accuracy (%) | Δ̄ | σ_Δ | Cohen's d | consistency | consistency 95 % CI | undefined |",
             "|---:|---|---:|---:|---:|---:|---:|---|---:|"]
    for k, r in enumerate(ranking, start=1):
        if not r.get("n"):
            lines.append(f"| {k} | {r['metric']} | — | — | — | — | — | — | {r['pairs_undefined']} |")
            continue
        lines.append(f"| {k} | {r['metric']} | {f(r['accuracy'])} | {f(r['mean_improvement'], 4)} | "
                     f"{f(r['sigma_delta'], 4)} | {f(r['effect_size'])} | {f(r['consistency'])} | "
                     f"[{f(r['consistency_ci_low'])}, {f(r['consistency_ci_high'])}] | {r['pairs_undefined']} |")
    lines += ["", "Paper (Table iqa_metrics, real + semi-synthetic pairs): ARNIQA-CSIQ 92.93 % / d 37.01 / consistency "
              "34.39; MANIQA-KADID 96.55 / 6.35 / 6.13; CLIPIQA+ 96.58 / 2.26 / 2.18; MUSIQ 95.13 / 2.14 / 2.03; "
              "BRISQUE 79.78 / 1.33 / 1.06 — reported by the authors on their data, not measured here."]
    if detector is not None:
        lines += ["", f"Detector: **{detector.metric}** — {detector.rule} (balanced accuracy "
                      f"{detector.calibration.balanced_accuracy:.3f}, AUC {detector.calibration.auc:.3f})."]
        pol, sel = detector.threshold_policy, detector.selection
        if pol is not None and pol["name"] == "relative":
            lines += ["", f"Threshold policy: **relative** — a frame is blurry when its sharpness falls below "
                          f"{pol['ratio']:.3f} × the {pol['percentile']:g}th percentile of its context (the SLAM "
                          "front end's running window)."]
        elif pol is not None:
            lines += ["", "Threshold policy: **fixed** (the threshold above, as in the paper)."]
        if sel is not None:
            lines += ["", f"Chosen by the rule: {sel['rule']}. Why this policy: {sel['policy_reason']}."]
            if sel["candidates"]:
                lines += ["", "| candidate | worst held-out BA, fixed | worst held-out BA, relative | consistency |",
                          "|---|---:|---:|---:|"]
                lines += [f"| {c['metric']} | {f(c['fixed_loso_worst'], 3)} | {f(c['relative_loso_worst'], 3)} | "
                          f"{f(c['consistency'])} |" for c in sel["candidates"]]
            if sel["excluded"]:
                lines += ["", "Not eligible: " + "; ".join(f"{k} ({v})" for k, v in sel["excluded"].items()) + "."]
        if stability:
            top = sorted(stability.items(), key=lambda kv: -kv[1]["chosen"])[:5]
            n = next(iter(stability.values()))["resamples"]
            lines += ["", f"Stability of the choice ({n} bootstrap resamples of each source's images, "
                          "`selection_stability.csv`): " + ", ".join(f"{k} {100 * v['chosen']:.0f} %" for k, v in top)
                      + "."]
    return "\n".join(lines) + "\n"


def _plots(out: Path, ranking, native, th, best: str) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    rows = [r for r in ranking if r.get("n") and math.isfinite(r["consistency"])]
    fig, ax = plt.subplots(figsize=(7.5, max(3.0, 0.22 * len(rows) + 1)), dpi=110)
    y = np.arange(len(rows))[::-1]
    c = np.array([r["consistency"] for r in rows])
    lo = np.array([r["consistency_ci_low"] for r in rows])
    hi = np.array([r["consistency_ci_high"] for r in rows])
    ax.barh(y, c, color="tab:blue", alpha=0.8)
    ax.errorbar(c, y, xerr=[np.clip(c - lo, 0, None), np.clip(hi - c, 0, None)], fmt="none", ecolor="k", lw=0.8)
    ax.set_yticks(y, [r["metric"] for r in rows], fontsize=7)
    ax.set_xlabel("consistency = accuracy · |d| / 100 (95 % bootstrap CI)")
    fig.tight_layout()
    _save(fig, out / "consistency.png")
    plt.close(fig)

    top = [r["metric"] for r in rows[:4]]
    fig, axes = plt.subplots(1, max(len(top), 1), figsize=(3.2 * max(len(top), 1), 2.8), dpi=110, squeeze=False)
    for ax, m in zip(axes[0], top):
        s, b, ok = native[m]
        ax.hist(s[ok], bins=20, alpha=0.6, label="sharp", color="tab:green")
        ax.hist(b[ok], bins=20, alpha=0.6, label="blurry", color="tab:red")
        if m == best:
            ax.axvline(th.threshold, color="k", ls="--", lw=1, label="threshold")
        ax.set_title(m, fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    _save(fig, out / "distributions.png")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(4, 4), dpi=110)
    ax.plot(th.roc_fpr, th.roc_tpr, color="tab:blue")
    ax.plot([0, 1], [0, 1], color="0.7", ls=":")
    ax.plot(1 - th.tnr, th.tpr, "o", color="tab:red", label=f"threshold {th.threshold:.4g}")
    ax.set_xlabel("blurry called sharp (FPR)")
    ax.set_ylabel("sharp called sharp (TPR)")
    ax.set_title(f"{best}: AUC {th.auc:.3f}", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    _save(fig, out / "roc.png")
    plt.close(fig)


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp)


# ----------------------------------------------------------------------------------------------------------
# the detector study (issue 13): unpaired labels, per source / per amount, transfer, detection limit, robustness,
# time per frame. Every image of a pair is also a labelled image (sharp / blurry); unpaired labelled images (real
# frames with published sharp lists, real blurry photographs without a sharp partner) join those statistics only.

LABELS = ("sharp", "blurry")
TIMING_SIZES = ((320, 240), (640, 480))
"""Frame sizes (width, height) at which the study times every metric."""
TIMING_CALLS = 3
"""Timed calls per metric and size (after one untimed warm-up call); the study reports their median."""
TOP_PLOTTED = 4
"""Metrics (the ranking's first) drawn in the per-source ROC and accuracy-vs-amount plots."""
LOSO_MIN_IMAGES = 5
"""Held-out sources with fewer labelled images are tested (transfer.csv) but left out of ``loso_worst``."""


@dataclass(frozen=True)
class LabelledImage:
    """One image with a blur label (``"sharp"`` or ``"blurry"``) and where it came from; ``amount`` is the graded
    blur amount in pixels when known."""

    path: Path
    label: str
    source: str
    blur_type: str = "unknown"
    amount: float | None = None
    condition: str = ""


def load_labels(spec: str | Path) -> list[LabelledImage]:
    """Unpaired labelled images from ``LABEL=DIR`` (every image of the folder has that label, ``sharp`` or
    ``blurry``; source = the folder's path below the data root, e.g. ``gopro_blurry_examples/blur_lin``) or from a
    CSV file with columns ``image, label`` and optionally ``source, blur_type`` (paths relative to the file)."""
    text = str(spec)
    head, sep, tail = text.partition("=")
    if sep and head in LABELS and not Path(text).is_file():
        folder = Path(tail)
        if not folder.is_dir():
            raise DataMissingError(f"--labels {text}: folder {folder} not found")
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
        if not files:
            raise DataMissingError(f"--labels {text}: no images in {folder}")
        source = folder.name if folder.parent.name in ("", ".") else f"{folder.parent.name}/{folder.name}"
        return [LabelledImage(p, head, source, "natural" if head == "blurry" else "none") for p in files]
    path = Path(text)
    if not path.is_file():
        raise DataMissingError(f"labels not found: {path}", hint="give LABEL=DIR (sharp=DIR or blurry=DIR) or a CSV "
                               "file with columns image,label[,source,blur_type]")
    out = []
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        if not reader.fieldnames or not {"image", "label"} <= set(reader.fieldnames):
            raise DataFormatError(path, f"header {reader.fieldnames}", line=1,
                                  expected="columns image, label (sharp|blurry) and optionally source, blur_type")
        for lineno, r in enumerate(reader, start=2):
            if r["label"] not in LABELS:
                raise DataFormatError(path, f"label {r['label']!r}", line=lineno, expected="sharp or blurry")
            img = path.parent / r["image"]
            if not img.is_file():
                raise DataMissingError(f"{path}, line {lineno}: image {img} not found")
            out.append(LabelledImage(img, r["label"], r.get("source") or path.stem,
                                     r.get("blur_type") or ("none" if r["label"] == "sharp" else "natural")))
    if not out:
        raise DataMissingError(f"{path}: no labelled image")
    return out


def labels_from_frame_lists(images: list[str | Path], positions: list[int], sharp_list: str | Path,
                            keyframe_list: str | Path, source: str) -> list[LabelledImage]:
    """Labels of real frames from published frame lists (the I2-SLAM lists): frame ``positions[k]`` (its 0-based
    index in the sequence the lists count) is sharp when it is in ``sharp_list``, blurry when it is in
    ``keyframe_list`` but not in ``sharp_list`` (a keyframe whose image was judged not clear), unlabelled
    otherwise (left out)."""
    def ints(p):
        return {int(t) for t in Path(p).read_text().split() if t.strip().lstrip("-").isdigit()}

    sharp, keys = ints(sharp_list), ints(keyframe_list)
    out = []
    for img, pos in zip(images, positions):
        if pos in sharp:
            out.append(LabelledImage(Path(img), "sharp", source, "none"))
        elif pos in keys:
            out.append(LabelledImage(Path(img), "blurry", source, "natural"))
    return out


def association_positions(images: list[str | Path], associations: str | Path) -> list[int]:
    """0-based positions of image files named ``<timestamp>.png`` (TUM rgb names) in a TUM association or
    ``rgb.txt`` list (first column: the rgb timestamp); a missing timestamp is a :class:`DataFormatError`."""
    assoc = Path(associations)
    stamps = [ln.split()[0] for ln in assoc.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    pos = {t: k for k, t in enumerate(stamps)}
    out = []
    for img in images:
        stem = Path(img).stem
        if stem not in pos:
            raise DataFormatError(assoc, f"timestamp {stem} of {img} not listed", expected="one line per rgb frame, "
                                  "its timestamp first")
        out.append(pos[stem])
    return out


def write_labels(path: str | Path, labels: list[LabelledImage]) -> Path:
    """A labels CSV (:func:`load_labels` reads it back); image paths written absolute."""
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["image", "label", "source", "blur_type"])
    for x in labels:
        w.writerow([str(Path(x.path).resolve()), x.label, x.source, x.blur_type])
    write_text_atomic(path, buf.getvalue())
    return Path(path)


def labelled_images(pairs: list[Pair], extra: list[LabelledImage] | None = None) -> list[LabelledImage]:
    """Every image of ``pairs`` (sharp / blurry, with its pair's source, type, graded amount and condition) and
    the ``extra`` ones, each file once; a file given two different labels is a :class:`DataFormatError`."""
    seen: dict[str, LabelledImage] = {}
    items = [LabelledImage(p.sharp, "sharp", p.source, "none", None, p.condition) for p in pairs] + \
            [LabelledImage(p.blur, "blurry", p.source, p.blur_type, p.grade_px, p.condition) for p in pairs] + \
            list(extra or [])
    for x in items:
        k = str(x.path)
        if k in seen and seen[k].label != x.label:
            raise DataFormatError(x.path, f"labelled both {seen[k].label} and {x.label}",
                                  expected="one label per image")
        seen.setdefault(k, x)
    return list(seen.values())


def time_metrics(names: list[str], image: Path, sizes=TIMING_SIZES, calls: int = TIMING_CALLS,
                 progress: bool = True) -> list[dict[str, Any]]:
    """Time per frame of every metric: ``image`` resized (area / cubic) to each ``(width, height)``, one untimed
    warm-up call, then the median of ``calls`` timed calls (``time.perf_counter``, milliseconds, this process's
    threads). Rows ``{"metric", "width", "height", "ms", "calls"}``; ``ms`` NaN when the metric fails there."""
    import cv2

    from ..io import read_rgb
    from ..progress import progress_bar
    from .registry import create_metric

    src = read_rgb(image)
    frames = {(w, h): cv2.resize(src, (w, h), interpolation=cv2.INTER_AREA if w < src.shape[1] else cv2.INTER_CUBIC)
              for w, h in sizes}
    rows = []
    for m in progress_bar(names, desc="time per frame", unit="metric", enabled=progress):
        metric = create_metric(m)
        for (w, h), img in frames.items():
            try:
                metric(img)
                ts = []
                for _ in range(calls):
                    t0 = time.perf_counter()
                    metric(img)
                    ts.append(time.perf_counter() - t0)
                ms = 1000.0 * float(np.median(ts))
            except Exception as e:  # a metric undefined at this size
                log.info("timing %s at %dx%d failed: %s", m, w, h, e)
                ms = math.nan
            rows.append({"metric": m, "width": w, "height": h, "ms": ms, "calls": calls})
    return rows


def detector_study(images: list[LabelledImage], values: dict[str, dict[str, float]], names: list[str],
                   pair_accuracy: dict[str, dict[tuple[str, float], float]] | None = None) -> dict[str, Any]:
    """The detector-user statistics of every metric in ``names`` (:mod:`blurbench.metrics.study`):
    ``values[metric][str(path)]`` = native score (missing / NaN: undefined, left out).

    Returns ``{"summary": [row per metric], "by_source": rows, "by_amount": rows, "transfer": rows,
    "robustness": rows, "roc": {metric: {source: (fpr, tpr)}}, "policy_transfer": {metric:
    :func:`~blurbench.metrics.study.policy_transfer`}}``; thresholds in the metric's own units. Policy transfer:
    the fixed and the relative threshold policy left-one-source-out on the sources with both classes and ≥
    ``LOSO_MIN_IMAGES`` images, blur ≥ :data:`POLICY_MIN_BLUR_PX` (summary ``fixed_loso_worst``,
    ``relative_loso_worst`` and their sources; ``relative_ratio`` calibrated on all of them). Pooled:
    every labelled image. Detection limit: the sharp images of graded pairs against their blurred images per
    graded amount (all types; and per type). Robustness: the threshold calibrated on the ``clean`` graded
    pairs, tested on the sharp images of every other condition."""
    from .study import (detection_limit, false_blurry_rates, max_balanced_accuracy, operating_points,
                        policy_transfer, rates_at, roc_auc, threshold_transfer)

    pair_accuracy = pair_accuracy or {}
    out: dict[str, Any] = {"summary": [], "by_source": [], "by_amount": [], "transfer": [], "robustness": [],
                           "roc": {}, "policy_transfer": {}, "policy_inputs": {}}
    labels = np.array([x.label for x in images])
    sources = np.array([x.source for x in images])
    types = np.array([x.blur_type for x in images])
    conds = np.array([x.condition for x in images])
    grades = np.array([x.amount if x.amount is not None else np.nan for x in images])
    # the graded sources: sharp images of pairs whose blurry partner carries a graded amount
    graded_src = {x.source for x in images if x.amount is not None}
    is_graded = np.isin(sources, sorted(graded_src)) if graded_src else np.zeros(len(images), dtype=bool)
    for m in names:
        sign = -1.0 if resolve(m).lower_better else 1.0
        v = np.array([values[m].get(str(x.path), math.nan) for x in images], dtype=np.float64)
        h = sign * v
        ok = np.isfinite(h)
        S, B = ok & (labels == "sharp"), ok & (labels == "blurry")
        row: dict[str, Any] = {"metric": m, "images_sharp": int(S.sum()), "images_blurry": int(B.sum()),
                               "images_undefined": int((~ok).sum())}
        if S.any() and B.any():
            best = max_balanced_accuracy(h[S], h[B])
            row.update(auc=best["auc"], max_balanced_accuracy=best["balanced_accuracy"],
                       threshold=sign * best["threshold"], tpr=best["tpr"], tnr=best["tnr"])
        by_src: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        out["roc"][m] = {}
        for src in sorted(set(sources.tolist())):
            sel = sources == src
            s_, b_ = h[S & sel], h[B & sel]
            if not len(s_) and not len(b_):
                continue
            by_src[src] = (s_, b_)
            r = {"metric": m, "source": src, "sharp": len(s_), "blurry": len(b_), "auc": roc_auc(s_, b_)}
            if "threshold" in row:  # the pooled threshold on this source
                pooled = rates_at(s_, b_, sign * row["threshold"])
                r.update(tpr_at_pooled=pooled["tpr"], tnr_at_pooled=pooled["tnr"],
                         balanced_accuracy_at_pooled=pooled["balanced_accuracy"] if len(s_) and len(b_) else math.nan)
            if len(s_) and len(b_):
                r["max_balanced_accuracy"] = max_balanced_accuracy(s_, b_)["balanced_accuracy"]
                op = operating_points(s_, b_)
                out["roc"][m][src] = ((1.0 - op.tnr)[::-1].tolist(), op.tpr[::-1].tolist())
            out["by_source"].append(r)
        for t in threshold_transfer(by_src):
            out["transfer"].append({"metric": m, **t, "threshold": sign * t["threshold"]})
        loso = [t for t in out["transfer"] if t["metric"] == m and t["calibrated_on"].startswith("all but ")
                and t["sharp"] + t["blurry"] >= LOSO_MIN_IMAGES]
        if loso:
            worst = [t["balanced_accuracy"] if np.isfinite(t["balanced_accuracy"]) else
                     (t["tpr"] if t["blurry"] == 0 else t["tnr"]) for t in loso]
            row["loso_worst"] = float(np.nanmin(worst))
            row["loso_worst_source"] = loso[int(np.nanargmin(worst))]["tested_on"]
        # the two threshold policies on the same held-out images (blur >= POLICY_MIN_BLUR_PX or ungraded)
        judged = ok & ((labels == "sharp") | ((labels == "blurry") & ~(grades < POLICY_MIN_BLUR_PX)))
        pt_src = {src: (h[S & judged & (sources == src)], h[B & judged & (sources == src)])
                  for src in sorted(set(sources.tolist()))}
        pt_src = {k: v for k, v in pt_src.items()
                  if len(v[0]) and len(v[1]) and len(v[0]) + len(v[1]) >= LOSO_MIN_IMAGES}
        if len(pt_src) >= 2:
            pt_ctx = {k: h[ok & (sources == k)] for k in pt_src}
            pt = policy_transfer(pt_src, pt_ctx)
            out["policy_transfer"][m] = pt
            out["policy_inputs"][m] = (pt_src, pt_ctx)
            for pol in ("fixed", "relative"):
                ba = {k: v[pol]["balanced_accuracy"] for k, v in pt["held_out"].items()}
                worst = min(ba, key=ba.get)
                row[f"{pol}_loso_worst"] = ba[worst]
                row[f"{pol}_loso_worst_source"] = worst
            row["relative_ratio"] = pt["pooled"]["relative"]["ratio"]
        # detection limit per graded amount (all types, then each type)
        gs = S & is_graded
        if gs.any():
            for typ in ("all", "motion", "defocus", "mixed"):
                tsel = B & np.isfinite(grades) & ((types == typ) if typ != "all" else True)
                if not tsel.any():
                    continue
                amounts = sorted(set(grades[tsel].tolist()))
                lim = detection_limit(h[gs], {a: h[tsel & (grades == a)] for a in amounts})
                row["detection_limit_px" if typ == "all" else f"detection_limit_{typ}_px"] = lim["limit_px"]
                if typ == "all":
                    row["detection_threshold"] = sign * lim["threshold"]
                for a, frac in lim["detected"].items():
                    out["by_amount"].append({"metric": m, "blur_type": typ, "amount_px": a,
                                             "blurry": int((tsel & (grades == a)).sum()), "detected": frac,
                                             "auc": roc_auc(h[gs], h[tsel & (grades == a)]),
                                             "pair_accuracy": pair_accuracy.get(m, {}).get((typ, a), math.nan)})
        # robustness: clean-calibrated threshold, sharp images of the other conditions
        clean = (conds == "clean") & is_graded
        if (clean & S).any() and (clean & B).any():
            degraded = {c: h[S & is_graded & (conds == c)] for c in sorted(set(conds[is_graded].tolist()))
                        if c not in ("", "clean")}
            rb = false_blurry_rates(h[clean & S], h[clean & B], degraded)
            for c, rate in rb["false_blurry"].items():
                row[f"false_blurry_{c}"] = rate
                out["robustness"].append({"metric": m, "condition": c, "threshold": sign * rb["threshold"],
                                          "sharp": int((S & is_graded & (conds == c)).sum()), "false_blurry": rate})
        out["summary"].append(row)
    return out


SUMMARY_COLUMNS = ["metric", "images_sharp", "images_blurry", "images_undefined", "auc", "max_balanced_accuracy",
                   "threshold", "tpr", "tnr", "loso_worst", "loso_worst_source", "fixed_loso_worst",
                   "fixed_loso_worst_source", "relative_loso_worst", "relative_loso_worst_source", "relative_ratio",
                   "detection_limit_px",
                   "detection_limit_motion_px", "detection_limit_defocus_px", "detection_limit_mixed_px",
                   "detection_threshold", "false_blurry_clean", "false_blurry_noise", "false_blurry_jpeg",
                   "false_blurry_noise+jpeg", "ms_320x240", "ms_640x480"]


def write_detector_study(out: Path, study: dict[str, Any], timing: list[dict[str, Any]], order: list[str]) -> None:
    """``detection.csv`` / ``.md`` (one row per metric, in ``order``), ``by_source.csv``, ``by_amount.csv``,
    ``transfer.csv``, ``policy_transfer.csv``, ``robustness.csv``, ``timing.csv`` and the plots ``roc_by_source.png``,
    ``accuracy_vs_amount.png``, ``transfer.png``."""
    rows = {r["metric"]: dict(r) for r in study["summary"]}
    for t in timing:
        if t["metric"] in rows:
            rows[t["metric"]][f"ms_{t['width']}x{t['height']}"] = t["ms"]
    summary = [rows[m] for m in order if m in rows]
    _write_csv(out / "detection.csv", summary, SUMMARY_COLUMNS)
    _write_csv(out / "by_source.csv", study["by_source"], ["metric", "source", "sharp", "blurry", "auc",
                                                            "max_balanced_accuracy", "tpr_at_pooled",
                                                            "tnr_at_pooled", "balanced_accuracy_at_pooled"])
    _write_csv(out / "by_amount.csv", study["by_amount"], ["metric", "blur_type", "amount_px", "blurry", "detected",
                                                            "auc", "pair_accuracy"])
    _write_csv(out / "transfer.csv", study["transfer"], ["metric", "calibrated_on", "tested_on", "threshold", "tpr",
                                                          "tnr", "balanced_accuracy", "sharp", "blurry"])
    _write_csv(out / "robustness.csv", study["robustness"], ["metric", "condition", "threshold", "sharp",
                                                              "false_blurry"])
    _write_csv(out / "timing.csv", timing, ["metric", "width", "height", "ms", "calls"])
    pt_rows = [{"metric": m, "tested_on": src, "policy": pol, "threshold": v[pol].get("threshold", ""),
                "ratio": v[pol].get("ratio", ""), **{k: v[pol][k] for k in ("tpr", "tnr", "balanced_accuracy",
                                                                            "sharp", "blurry")}}
               for m in order if m in study["policy_transfer"]
               for src, v in study["policy_transfer"][m]["held_out"].items() for pol in ("fixed", "relative")]
    _write_csv(out / "policy_transfer.csv", pt_rows, ["metric", "tested_on", "policy", "threshold", "ratio", "tpr",
                                                       "tnr", "balanced_accuracy", "sharp", "blurry"])
    write_text_atomic(out / "detection.md", detection_markdown(summary, study, order))
    _study_plots(out, study, order)


def detection_markdown(summary: list[dict[str, Any]], study: dict[str, Any], order: list[str]) -> str:
    def f(v, d=3):
        return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else (
            f"{v:.{d}f}" if isinstance(v, float) else str(v))

    lines = ["# What a detector user needs", "",
             "Unpaired: every image is a sample (sharp = positive); AUC = P(sharp scores sharper than blurry) "
             "(Mann–Whitney), max BA = the best balanced accuracy of one threshold over the pooled images. "
             "LOSO worst: the lowest balanced accuracy (one-class sources: that class's rate) on a source held out "
             f"while the threshold is calibrated on all the others (sources of ≥ {LOSO_MIN_IMAGES} images). "
             "Detection limit: the smallest graded blur amount (px) from which on ≥ 90 % of blurred images are "
             "called blurry at the threshold that keeps 90 % of the graded sharp images sharp. False blurry: sharp "
             "images called blurry at the threshold calibrated on clean pairs. Time: median per frame, milliseconds. "
             f"Held-out worst, fixed / relative: the two threshold policies left-one-source-out on the same images "
             f"(sources with both classes, blur ≥ {POLICY_MIN_BLUR_PX:g} px; relative: each image against the "
             "percentile of its own source, the ratio calibrated on the others; `policy_transfer.csv`) — what the "
             "detector selection (`ranking.md`) reads.", "",
             "| metric | AUC | max BA | LOSO worst (source) | held-out worst, fixed / relative | limit px (motion / "
             "defocus / mixed) | false blurry clean / noise / jpeg / noise+jpeg | ms 320×240 | ms 640×480 |",
             "|---|---:|---:|---|---|---|---|---:|---:|"]
    for r in summary:
        lines.append(
            f"| {r['metric']} | {f(r.get('auc'))} | {f(r.get('max_balanced_accuracy'))} | "
            f"{f(r.get('loso_worst'))} ({r.get('loso_worst_source', '—')}) | {f(r.get('fixed_loso_worst'))} / "
            f"{f(r.get('relative_loso_worst'))} | {f(r.get('detection_limit_px'), 1)} "
            f"({f(r.get('detection_limit_motion_px'), 1)} / {f(r.get('detection_limit_defocus_px'), 1)} / "
            f"{f(r.get('detection_limit_mixed_px'), 1)}) | {f(r.get('false_blurry_clean'), 2)} / "
            f"{f(r.get('false_blurry_noise'), 2)} / {f(r.get('false_blurry_jpeg'), 2)} / "
            f"{f(r.get('false_blurry_noise+jpeg'), 2)} | {f(r.get('ms_320x240'), 1)} | {f(r.get('ms_640x480'), 1)} |")
    best = next((m for m in order if any(t["metric"] == m for t in study["transfer"])), None)
    if best is not None:
        lines += ["", f"## Threshold transfer of {best} (balanced accuracy; one-class sources: TPR or TNR)", "",
                  "| calibrated on | tested on | sharp | blurry | TPR | TNR | balanced accuracy |",
                  "|---|---|---:|---:|---:|---:|---:|"]
        for t in study["transfer"]:
            if t["metric"] == best:
                lines.append(f"| {t['calibrated_on']} | {t['tested_on']} | {t['sharp']} | {t['blurry']} | "
                             f"{f(t['tpr'])} | {f(t['tnr'])} | {f(t['balanced_accuracy'])} |")
    lines += ["", "Tables: detection.csv, by_source.csv, by_amount.csv, transfer.csv, policy_transfer.csv, "
                  "robustness.csv, timing.csv; "
                  "plots: roc_by_source.png, accuracy_vs_amount.png, transfer.png."]
    return "\n".join(lines) + "\n"


def _study_plots(out: Path, study: dict[str, Any], order: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    top = [m for m in order if study["roc"].get(m)][:TOP_PLOTTED]
    if top:
        fig, axes = plt.subplots(1, len(top), figsize=(3.3 * len(top), 3.3), dpi=110, squeeze=False)
        for ax, m in zip(axes[0], top):
            for src, (fpr, tpr) in sorted(study["roc"][m].items()):
                auc = next((r["auc"] for r in study["by_source"] if r["metric"] == m and r["source"] == src), math.nan)
                ax.plot(fpr, tpr, lw=1.2, label=f"{src} ({auc:.2f})")
            ax.plot([0, 1], [0, 1], color="0.7", ls=":")
            ax.set_title(m, fontsize=9)
            ax.set_xlabel("blurry called sharp", fontsize=8)
            ax.set_ylabel("sharp called sharp", fontsize=8)
            ax.legend(fontsize=6, loc="lower right", title="source (AUC)", title_fontsize=6)
        fig.tight_layout()
        _save(fig, out / "roc_by_source.png")
        plt.close(fig)
    amt = [r for r in study["by_amount"] if r["blur_type"] == "all"]
    top = [m for m in order if any(r["metric"] == m for r in amt)][:TOP_PLOTTED + 2]
    if top:
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), dpi=110)
        for m in top:
            rr = sorted((r for r in amt if r["metric"] == m), key=lambda r: r["amount_px"])
            x = [r["amount_px"] for r in rr]
            axes[0].plot(x, [r["detected"] for r in rr], "o-", ms=3, label=m)
            axes[1].plot(x, [r["pair_accuracy"] for r in rr], "o-", ms=3, label=m)
        axes[0].axhline(0.9, color="0.5", ls="--", lw=0.8)
        axes[0].set_ylabel("blurred called blurry\n(threshold keeping 90 % of sharp)", fontsize=8)
        axes[1].set_ylabel("pair accuracy (%)", fontsize=8)
        for ax in axes:
            ax.set_xscale("log", base=2)
            ax.set_xlabel("graded blur amount (px)", fontsize=8)
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        _save(fig, out / "accuracy_vs_amount.png")
        plt.close(fig)
    best = next((m for m in order if any(t["metric"] == m for t in study["transfer"])), None)
    if best is not None:  # rows: one calibration source each, then all the others (leave one out); diagonal: within
        tr = [t for t in study["transfer"] if t["metric"] == best]
        loo = "all others (leave one out)"
        cal = sorted({t["calibrated_on"] for t in tr if not t["calibrated_on"].startswith("all but ")}) + [loo]
        tst = sorted({t["tested_on"] for t in tr})
        grid = np.full((len(cal), len(tst)), np.nan)
        for t in tr:
            v = t["balanced_accuracy"] if np.isfinite(t["balanced_accuracy"]) else (
                t["tpr"] if t["blurry"] == 0 else t["tnr"])
            row = loo if t["calibrated_on"].startswith("all but ") else t["calibrated_on"]
            grid[cal.index(row), tst.index(t["tested_on"])] = v
        for r in study["by_source"]:
            if r["metric"] == best and r["source"] in cal and r["source"] in tst and "max_balanced_accuracy" in r:
                grid[cal.index(r["source"]), tst.index(r["source"])] = r["max_balanced_accuracy"]
        fig, ax = plt.subplots(figsize=(0.8 * len(tst) + 3.5, 0.4 * len(cal) + 2.6), dpi=110)
        im = ax.imshow(grid, vmin=0, vmax=1, cmap="RdYlGn", aspect="auto")
        for (a, b), v in np.ndenumerate(grid):
            if np.isfinite(v):
                ax.text(b, a, f"{v:.2f}", ha="center", va="center", fontsize=7)
        ax.set_xticks(range(len(tst)), tst, rotation=35, ha="right", fontsize=7)
        ax.set_yticks(range(len(cal)), cal, fontsize=7)
        ax.set_xlabel("tested on", fontsize=8)
        ax.set_ylabel("threshold calibrated on", fontsize=8)
        ax.set_title(f"{best}: balanced accuracy (one-class sources: their rate; diagonal: within the source)",
                     fontsize=8)
        fig.colorbar(im, ax=ax, fraction=0.04)
        fig.tight_layout()
        _save(fig, out / "transfer.png")
        plt.close(fig)

"""``blurbench rank-metrics``: score sharp/blurry pairs with the panel, rank the metrics by the paper's
consistency score, and write the detector a SLAM system will load.

Inputs (:func:`load_pairs`):
- a pair dataset: ``pairs.csv`` (columns ``sharp, blur`` and optionally ``blur_type, blur_amount_px, source``)
  beside the images, as written by ``blurbench synthesize --pairs``;
- a folder with ``sharp/`` and ``blur/`` (or ``blurry/``) sub-folders whose files share names;
- a sequence plus sharp-frame annotations (one 0-based frame index per line, like the I2-SLAM lists): every
  other frame is paired with the nearest annotated sharp frame in time (within ``max_gap_s``).

Outputs (``--out DIR``): ``scores.csv`` (pair, metric, sharp_score, blur_score), ``ranking.csv``,
``ranking_by_group.csv`` (by blur type, by blur-amount tercile, by source), ``ranking.md``,
``consistency.png``, ``distributions.png``, ``roc.png`` + ``roc.csv`` (the winner's ROC) and ``detector.json``
(the format: :mod:`blurbench.metrics.detector`).
"""

from __future__ import annotations

import csv
import io as _io
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..errors import ConfigError, DataFormatError, DataMissingError
from ..io import IMAGE_EXTENSIONS, atomic_path, write_text_atomic
from .detector import CALIBRATION_METHOD, Calibration, DetectorFile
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
            pairs.append(Pair(Path(r["blur"]).stem, root / r["sharp"], root / r["blur"], r.get("blur_type") or
                              "unknown", amount, r.get("source") or root.name))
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
    elif (root / "sharp").is_dir() and any((root / n).is_dir() for n in ("blur", "blurry")):
        pairs = _pairs_from_folders(root)
    else:
        raise DataMissingError(f"{root}: not a pair dataset", hint="give a folder with pairs.csv, or sharp/ and blur/ "
                               "sub-folders, or a sequence with --sharp-frames FILE")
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
                 progress: bool = True, inputs: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run the study on ``pairs`` and write every output into ``out_dir``, ``config.yaml`` (these arguments)
    included; returns the summary. ``inputs``: where the pairs came from (e.g. the :func:`load_pairs` arguments),
    recorded at the top of ``config.yaml``."""
    import yaml

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "config.yaml", yaml.safe_dump(
        {**(inputs or {}), "num_pairs": len(pairs), "metrics": list(metrics) if metrics else "offline panel",
         "bootstrap": n_boot, "seed": seed, "workers": workers,
         "cache": str(cache) if cache not in (None, "default") else cache is not None}, sort_keys=False))
    names = [resolve(m).name for m in (metrics or offline_panel())]
    if not names:
        raise ConfigError("no metric to rank")
    files = sorted({p.sharp for p in pairs} | {p.blur for p in pairs})
    cache_path = default_cache_path() if cache == "default" else (Path(cache) if cache else None)
    rows = score_files(files, names, workers=workers, cache=cache_path, progress=progress)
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

    best = next((r for r in ranking if r.get("n")), None)
    detector = None
    if best is not None:
        m = best["metric"]
        s, b, ok = native[m]
        th = calibrate_threshold(s[ok], b[ok], resolve(m).lower_better)
        detector = DetectorFile(
            metric=m, lower_better=resolve(m).lower_better, threshold=th.threshold, blurry_when=th.blurry_when,
            calibration=Calibration(CALIBRATION_METHOD, th.balanced_accuracy, th.tpr, th.tnr, th.auc, int(ok.sum())),
            consistency=float(best["consistency"]), accuracy=float(best["accuracy"]),
            effect_size=float(best["effect_size"]), created=time.strftime("%Y-%m-%dT%H:%M:%S"), blurbench=__version__,
            data=tuple(sorted({p.source for p in pairs})))
        detector.write(out / "detector.json")
        write_text_atomic(out / "roc.csv", "false_positive_rate,true_positive_rate\n" +
                          "".join(f"{a!r},{b!r}\n" for a, b in zip(th.roc_fpr, th.roc_tpr)))
        _plots(out, ranking, native, th, m)
    write_text_atomic(out / "ranking.md", ranking_markdown(ranking, len(pairs), detector))
    return {"pairs": len(pairs), "metrics": len(names), "ranking": ranking,
            "detector": detector.to_dict() if detector else None}


def _write_csv(path: Path, rows: list[dict[str, Any]], cols: list[str]) -> None:
    buf = _io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None or (isinstance(r.get(k), float) and math.isnan(r[k])) else r.get(k))
                    for k in cols})
    write_text_atomic(path, buf.getvalue())


def ranking_markdown(ranking: list[dict[str, Any]], n_pairs: int, detector: DetectorFile | None) -> str:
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

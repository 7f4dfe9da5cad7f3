"""``blurbench report``: result files -> leaderboard (Markdown + a self-contained HTML page) and a regression
check against a committed baseline.

Inputs: ``metrics.json`` files written by ``blurbench eval`` and ``blurbench slam``, found recursively under the
given folders, and ``ranking.csv`` files of ``blurbench rank-metrics``. This module only reads results: the jobs of a
*suite* (``reports/suite.yaml``) that produce them from data at hand, so CI can rebuild the leaderboard from
scratch, run in :mod:`blurbench.suite` (above SLAM, synthesis and this harness: ARCHITECTURE.md, Layers).

Baseline (``reports/baseline.json``): ``{entry: {metric: {"value": v, "tol": t, "rel": r, "better": "lower" |
"higher" | "equal"}}}``. A figure regresses when it is worse than its baseline value by more than
``max(tol, rel · |value|)``; an ``equal`` figure (the study's winning metric) regresses when it changes. For entries
made by running a system (``slam/...``) ``rel`` comes from the measured run-to-run spread: ``blurbench report
--suite ... --measure-spread N`` reruns those jobs with N seeds (:func:`blurbench.suite.measure_spread`) and writes
the per-figure standard deviation (``reports/spread.json``), and ``--update-baseline`` sets ``rel = max(REL_FLOOR, K_SPREAD · spread / |value|)``.

Data kinds: every entry is ``synthetic`` (a rendered scene), ``semi-synthetic`` (real frames, synthesized blur),
``real`` or ``unspecified`` (from the suite job's ``data_kind``, else the result's contract); the leaderboard has one
table per kind and never ranks one kind against another.

Both outputs are made from :func:`leaderboard_tables` (:class:`Table` / :class:`Cell`: text and sort key): the
Markdown here, the HTML page (sortable and kind-filtered tables, a view of every run with its files, bounded in size)
in :mod:`blurbench.evaluation.page`.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import ConfigError, DataFormatError
from ..io import write_text_atomic

# BRIEF §5 / the paper's tables: reference figures, shown beside ours and labelled as the paper's.
PAPER_REFERENCE: list[dict[str, Any]] = [
    {"benchmark": "TUM RGB-D (mean over 19 sequences, Table ate_mean)", "metric": "ATE RMSE (m)",
     "unblur_slam": 0.336, "other": "Droid-SLAM 0.380, Real_J 0.400, Ours* 0.352"},
    {"benchmark": "MCD (mean over 57 sequences, Table ate_mean)", "metric": "ATE RMSE (m)", "unblur_slam": 0.128,
     "other": "Droid-SLAM 0.138"},
    {"benchmark": "TUM fr1_desk", "metric": "PSNR (dB)", "unblur_slam": 28.03, "other": "I2-SLAM 27.23"},
    {"benchmark": "TUM fr2_xyz", "metric": "PSNR (dB)", "unblur_slam": 31.14, "other": "I2-SLAM 32.06"},
    {"benchmark": "TUM fr3_office", "metric": "PSNR (dB)", "unblur_slam": 29.22, "other": "I2-SLAM 28.91"},
    {"benchmark": "Deblur-NeRF (motion blur)", "metric": "PSNR / SSIM / LPIPS", "unblur_slam": "29.49 / 0.9213 / 0.0728",
     "other": ""},
    {"benchmark": "Deblur-NeRF (defocus blur)", "metric": "PSNR (dB)", "unblur_slam": 27.45, "other": ""},
    {"benchmark": "ArchViz", "metric": "ATE avg (m)", "unblur_slam": 0.0056, "other": ""},
    {"benchmark": "runtime (RTX A6000)", "metric": "FPS", "unblur_slam": 0.74, "other": "Splat-SLAM 1.24, I2-SLAM 0.095"},
    {"benchmark": "ReplicaBlurry fallback ablation", "metric": "PSNR (dB)", "unblur_slam": 29.94, "other": "without: 29.38"},
    {"benchmark": "blur-detector study", "metric": "consistency (ARNIQA-CSIQ)", "unblur_slam": 34.39,
     "other": "MANIQA 6.13, CLIPIQA+ 2.18, MUSIQ 2.03, BRISQUE 1.06"},
]

TRACKED = {"ate_rmse_m": "lower", "rpe_trans_rmse_m": "lower", "rpe_rot_rmse_deg": "lower", "psnr_db": "higher",
           "ssim": "higher", "num_associated": "higher", "heldout_psnr_db": "higher", "heldout_ssim": "higher"}
DEFAULT_TOL = {"ate_rmse_m": 1e-6, "rpe_trans_rmse_m": 1e-6, "rpe_rot_rmse_deg": 1e-4, "psnr_db": 0.05,
               "ssim": 1e-3, "num_associated": 0, "heldout_psnr_db": 0.05, "heldout_ssim": 1e-3}
"""Absolute tolerances of exact evaluations (the same inputs give the same figures to rounding)."""
RUN_TOL = {"ate_rmse_m": 1e-4, "rpe_trans_rmse_m": 1e-4, "rpe_rot_rmse_deg": 0.01, "psnr_db": 0.1, "ssim": 2e-3,
           "num_associated": 0, "heldout_psnr_db": 0.1, "heldout_ssim": 2e-3}
"""Absolute floors of entries produced by running a system (``slam/...``); the relative part comes from the measured
spread (:data:`K_SPREAD`, :data:`REL_FLOOR`), else :data:`RUN_REL`."""
RUN_REL = {"ate_rmse_m": 0.25, "rpe_trans_rmse_m": 0.25, "rpe_rot_rmse_deg": 0.25, "psnr_db": 0.02, "ssim": 0.02,
           "num_associated": 0.0, "heldout_psnr_db": 0.02, "heldout_ssim": 0.02}
"""Relative tolerances of run entries when no spread has been measured."""
K_SPREAD = 3.0
"""A run figure may move by this many run-to-run standard deviations."""
REL_FLOOR = 0.01
"""The smallest relative tolerance of a run figure (1 %): optimisation results move with thread counts and summation
order even for one seed."""
RANKING_TOP = 5
"""The study gate tracks the top-5 metrics' consistency and accuracy, the winner and the chosen detector."""
RANKING_TOL = {"consistency": (0.01, 0.02), "accuracy": (0.5, 0.0)}
"""(absolute, relative) tolerances of the ranking figures: consistency within 1 % (deterministic scoring), accuracy
within half a pair-percent."""


@dataclass
class Entry:
    name: str
    path: Path
    metrics: dict[str, Any]
    plots: list[Path] = field(default_factory=list)


def collect(folders: list[str | Path]) -> list[Entry]:
    """Every ``metrics.json`` below ``folders`` (entry name: its folder relative to the root it was found in)."""
    entries: list[Entry] = []
    for root in map(Path, folders):
        if not root.exists():
            raise ConfigError(f"results folder not found: {root}")
        for mj in sorted(root.rglob("metrics.json")):
            try:
                m = json.loads(mj.read_text())
            except json.JSONDecodeError as e:
                raise DataFormatError(mj, f"not valid JSON ({e.msg})", line=e.lineno) from None
            rel = mj.parent.relative_to(root)
            name = str(rel) if str(rel) != "." else mj.parent.name
            plots = [mj.parent / p for p in m.get("plots", []) if (mj.parent / p).is_file()]
            entries.append(Entry(name, mj.parent, m, plots))
        for rc in sorted(root.rglob("ranking.csv")):
            with open(rc, newline="") as f:
                rows = list(csv.DictReader(f))
            rel = str(rc.parent.relative_to(root))
            plots = [rc.parent / n for n in ("consistency.png", "roc.png") if (rc.parent / n).is_file()]
            det = rc.parent / "detector.json"
            detector = None
            if det.is_file():
                try:
                    detector = json.loads(det.read_text()).get("metric")
                except json.JSONDecodeError as e:
                    raise DataFormatError(det, f"not valid JSON ({e.msg})", line=e.lineno) from None
            entries.append(Entry(rel if rel != "." else rc.parent.name, rc.parent, ranking_metrics(rows, detector),
                                 plots))
    return entries


def ranking_metrics(rows: list[dict[str, str]], detector: str | None = None) -> dict[str, Any]:
    """A ``ranking.csv`` as an entry: the rows, the winner (highest consistency), the metric of the study's
    ``detector.json`` when it has one (``detector``: chosen by the study's rule, not always the winner), and per
    metric ``consistency:<name>`` and ``accuracy:<name>`` (what the study gate tracks)."""
    m: dict[str, Any] = {"kind": "ranking", "ranking": rows}
    if detector:
        m["detector"] = detector
    scored = [r for r in rows if r.get("consistency") not in (None, "")]
    if scored:
        m["winner"] = max(scored, key=lambda r: float(r["consistency"]))["metric"]
    for r in scored:
        m[f"consistency:{r['metric']}"] = float(r["consistency"])
        m[f"accuracy:{r['metric']}"] = float(r["accuracy"])
    m["_order"] = [r["metric"] for r in sorted(scored, key=lambda r: -float(r["consistency"]))]
    return m


def entry_data_kind(e: Entry) -> str:
    """The entry's data kind (module docstring)."""
    k = (e.metrics.get("contract") or {}).get("data_kind") or e.metrics.get("data_kind")
    return k if k in ("synthetic", "semi-synthetic", "real") else "unspecified"


def entry_source(e: Entry) -> str:
    """Who produced the figures: ``blurbench slam``, the synthesis floor (blurred input scored against its sharp
    ground truth), or an external estimate evaluated here."""
    c = e.metrics.get("contract") or {}
    if c.get("system"):
        return str(c["system"])
    if e.metrics.get("kind") == "renders" and c.get("source") == "synthesis":
        return "synthesis floor (no deblurring)"
    return c.get("source") or "external estimate"


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


DATA_KIND_TITLES = {"real": "real data", "semi-synthetic": "semi-synthetic data (real frames, synthesized blur)",
                    "synthetic": "synthetic data (rendered scenes)", "unspecified": "data of unspecified kind"}


KINDS_ORDER = ("real", "semi-synthetic", "synthetic", "unspecified")


@dataclass
class Cell:
    """One table cell: its text and the key a page sorts it by (a number; None: missing, sorted last; a string: sort
    by text)."""

    text: str
    sort: float | str | None


@dataclass
class Table:
    """One leaderboard table (the Markdown and the HTML page are both made from these). ``section``:
    ``trajectories``, ``renderings``, ``ranking`` or ``paper``; ``kind``: the data kind of every row (None for the
    study and the paper's figures); ``align``: per column ``l`` or ``r``; ``row_entries``: the entry name of each row
    (None for the paper's rows)."""

    section: str
    kind: str | None
    title: str
    columns: list[str]
    align: list[str]
    rows: list[list[Cell]] = field(default_factory=list)
    row_entries: list[str | None] = field(default_factory=list)


def _num(v: Any, digits: int, scale: float = 1.0) -> Cell:
    if v is None or not isinstance(v, (int, float)) or isinstance(v, bool):
        return Cell(_fmt(v, digits), None)
    x = scale * float(v)
    return Cell(_fmt(x, digits) if isinstance(x, float) else str(x), x)


def _txt(v: Any) -> Cell:
    t = _fmt(v)
    return Cell(t, t.lower())


def _heldout_or_keyframe_psnr(e: Entry) -> float | None:
    h = e.metrics.get("heldout") or {}
    return h.get("psnr_db") if h.get("psnr_db") is not None else e.metrics.get("psnr_db")


def leaderboard_tables(entries: list[Entry]) -> list[Table]:
    """Every table of the leaderboard, in page order: trajectories and renderings one table per data kind (best
    first: lowest ATE, highest PSNR), the detector rankings, the paper's reference figures."""
    tables: list[Table] = []
    traj = [e for e in entries if e.metrics.get("ate_rmse_m") is not None]
    imgs = [e for e in entries if e.metrics.get("psnr_db") is not None or
            (e.metrics.get("heldout") or {}).get("psnr_db") is not None]
    for kind in KINDS_ORDER:
        rows = [e for e in traj if entry_data_kind(e) == kind]
        if not rows:
            continue
        t = Table("trajectories", kind, f"Trajectories — {DATA_KIND_TITLES[kind]}",
                  ["entry", "source", "alignment", "poses", "ATE RMSE (mm)", "ATE mean (mm)", "ATE max (mm)",
                   "RPE trans RMSE (mm)", "RPE rot RMSE (°)"], list("lllrrrrrr"))
        for e in sorted(rows, key=lambda e: (e.metrics["ate_rmse_m"], e.name)):
            m = e.metrics
            t.rows.append([_txt(e.name), _txt(entry_source(e)), _txt(m.get("alignment")),
                           _num(m.get("num_associated"), 0)]
                          + [_num(m.get(k), 3, 1000.0) for k in ("ate_rmse_m", "ate_mean_m", "ate_max_m",
                                                                  "rpe_trans_rmse_m")]
                          + [_num(m.get("rpe_rot_rmse_deg"), 3)])
            t.row_entries.append(e.name)
        tables.append(t)
    for kind in KINDS_ORDER:
        rows = [e for e in imgs if entry_data_kind(e) == kind]
        if not rows:
            continue
        t = Table("renderings", kind, f"Renderings — {DATA_KIND_TITLES[kind]}",
                  ["entry", "source", "views", "images", "PSNR (dB)", "SSIM", "LPIPS", "ST-LPIPS",
                   "exposure compensation"], list("lllrrrrrl"))
        for e in sorted(rows, key=lambda e: (-(_heldout_or_keyframe_psnr(e) or 0.0), e.name)):
            m = e.metrics
            c = m.get("contract", {}).get("images", {})
            h = m.get("heldout") or {}
            if h.get("psnr_db") is not None:
                t.rows.append([_txt(e.name), _txt(entry_source(e)), _txt("held-out"), _num(h.get("count", "—"), 0),
                               _num(h["psnr_db"], 2), _num(h.get("ssim"), 4), _num(h.get("lpips"), 4),
                               _num(h.get("st_lpips"), 4),
                               _txt(f"per-image affine (raw: {_fmt(h.get('psnr_raw_db'), 2)} dB)")])
                t.row_entries.append(e.name)
            if m.get("psnr_db") is not None:
                views = "keyframes (trained on)" if entry_source(e) == "blurbench slam" else "all frames"
                t.rows.append([_txt(e.name), _txt(entry_source(e)), _txt(views), _num(c.get("count", "—"), 0),
                               _num(m["psnr_db"], 2), _num(m.get("ssim"), 4), _num(m.get("lpips"), 4),
                               _num(m.get("st_lpips"), 4), _txt(c.get("exposure_compensation", "—"))])
                t.row_entries.append(e.name)
        tables.append(t)
    for e in (e for e in entries if e.metrics.get("kind") == "ranking"):
        rows = [r for r in e.metrics["ranking"][:10] if r.get("consistency")]  # ranking.csv is sorted by consistency
        if not e.metrics["ranking"][:10]:
            continue
        t = Table("ranking", None, f"Blur-detector ranking: {e.name} (top 10 by consistency)",
                  ["metric", "accuracy (%)", "Cohen's d", "consistency", "95 % CI"], list("lrrrl"))
        for r in rows:
            lo, hi = float(r["consistency_ci_low"]), float(r["consistency_ci_high"])
            t.rows.append([_txt(r["metric"]), _num(float(r["accuracy"]), 2), _num(float(r["effect_size"]), 2),
                           _num(float(r["consistency"]), 2), Cell(f"[{lo:.2f}, {hi:.2f}]", lo)])
            t.row_entries.append(e.name)
        tables.append(t)
    t = Table("paper", None, "Paper reference (Unblur-SLAM, CVPR 2026) — reported by the authors, not measured here",
              ["benchmark", "metric", "Unblur-SLAM", "others"], list("llrl"))
    for r in PAPER_REFERENCE:
        u = r["unblur_slam"]
        t.rows.append([_txt(r["benchmark"]), _txt(r["metric"]),
                       Cell(str(u), float(u) if isinstance(u, (int, float)) else str(u)), _txt(r["other"])])
        t.row_entries.append(None)
    tables.append(t)
    return tables


LEADERBOARD_INTRO = ("Figures measured here are ours; the paper's are in the last table, labelled as such. Each table "
                     "holds one kind of data: results on rendered scenes are never ranked against real footage.")


def table_markdown(t: Table) -> list[str]:
    """A table's Markdown lines (heading, header, rows, blank line)."""
    lines = [f"## {t.title}", "", "| " + " | ".join(t.columns) + " |",
             "|" + "|".join("---:" if a == "r" else "---" for a in t.align) + "|"]
    lines += ["| " + " | ".join(c.text for c in row) + " |" for row in t.rows]
    return lines + [""]


def leaderboard_markdown(entries: list[Entry], title: str = "blurbench leaderboard") -> str:
    lines = [f"# {title}", "", f"Generated {time.strftime('%Y-%m-%d %H:%M:%S')} by `blurbench report`. "
             + LEADERBOARD_INTRO, ""]
    for t in leaderboard_tables(entries):
        lines += table_markdown(t)
    return "\n".join(lines[:-1]) + "\n"


def leaderboard_html(entries: list[Entry], title: str = "blurbench leaderboard", budget=None) -> str:
    """The self-contained page (:func:`blurbench.evaluation.page.leaderboard_page`): the tables, sortable and
    filterable by data kind, and a view of every run that has its files, within ``budget`` (a
    :class:`~blurbench.evaluation.page.PageBudget`; default sizes when None)."""
    from .page import leaderboard_page

    return leaderboard_page(entries, leaderboard_tables(entries), title=title, budget=budget)


def write_leaderboard(entries: list[Entry], out_dir: str | Path, budget=None, progress: bool = True
                      ) -> tuple[Path, Path]:
    """``leaderboard.md`` and ``index.html`` in ``out_dir``."""
    from .page import leaderboard_page

    out = Path(out_dir)
    md = leaderboard_markdown(entries)
    write_text_atomic(out / "leaderboard.md", md)
    write_text_atomic(out / "index.html", leaderboard_page(entries, leaderboard_tables(entries), budget=budget,
                                                           progress=progress))
    return out / "leaderboard.md", out / "index.html"


# ----------------------------------------------------------------------------------------------------------
# baseline


def trackable(m: dict[str, Any]) -> dict[str, Any]:
    """An entry's trackable figures: the top-level ones and the held-out block as ``heldout_*``."""
    out = dict(m)
    h = m.get("heldout") or {}
    out["heldout_psnr_db"], out["heldout_ssim"] = h.get("psnr_db"), h.get("ssim")
    return out


def make_baseline(entries: list[Entry], spread: dict[str, dict[str, dict[str, float]]] | None = None
                  ) -> dict[str, dict[str, dict[str, Any]]]:
    """The tracked figures of ``entries`` with their tolerances (module docstring). ``spread``: the output of
    :func:`blurbench.suite.measure_spread` (per entry and figure ``{"spread": std, "n": seeds}``) for run
    entries."""
    base: dict[str, dict[str, dict[str, Any]]] = {}
    for e in entries:
        if e.metrics.get("kind") == "ranking":
            figs = _ranking_baseline(e.metrics)
            if figs:
                base[e.name] = figs
            continue
        run = e.name.startswith("slam/")
        m = trackable(e.metrics)
        figs = {}
        for k, better in TRACKED.items():
            v = m.get(k)
            if not isinstance(v, (int, float)) or isinstance(v, bool):
                continue
            spec: dict[str, Any] = {"value": v, "tol": (RUN_TOL if run else DEFAULT_TOL)[k], "rel": 0.0,
                                    "better": better}
            if run:
                sp = ((spread or {}).get(e.name) or {}).get(k)
                if sp and v:
                    spec["rel"] = round(max(REL_FLOOR, K_SPREAD * sp["spread"] / abs(v)), 4)
                    spec["spread"] = sp["spread"]
                    spec["spread_seeds"] = sp["n"]
                else:
                    spec["rel"] = RUN_REL[k]
            figs[k] = spec
        if figs:
            base[e.name] = figs
    return base


def _ranking_baseline(m: dict[str, Any]) -> dict[str, dict[str, Any]]:
    figs: dict[str, dict[str, Any]] = {}
    for key in ("winner", "detector"):
        if m.get(key):
            figs[key] = {"value": m[key], "better": "equal"}
    for name in m.get("_order", [])[:RANKING_TOP]:
        for fig, better in (("consistency", "higher"), ("accuracy", "higher")):
            a, r = RANKING_TOL[fig]
            figs[f"{fig}:{name}"] = {"value": m[f"{fig}:{name}"], "tol": a, "rel": r, "better": better}
    return figs


def tolerance(spec: dict[str, Any]) -> float:
    """``max(tol, rel · |value|)`` of a baseline figure."""
    return max(float(spec.get("tol", 0.0)), float(spec.get("rel", 0.0)) * abs(float(spec["value"])))


def check_baseline(entries: list[Entry], baseline: dict[str, dict[str, dict[str, Any]]]) -> list[str]:
    """Regressions (one line each): figures worse than the baseline beyond their tolerance, an ``equal`` figure that
    changed, and baseline entries or figures that are missing now."""
    by_name = {e.name: e for e in entries}
    problems = []
    for name, figs in baseline.items():
        e = by_name.get(name)
        if e is None:
            problems.append(f"{name}: missing (in the baseline, not in the results)")
            continue
        m = trackable(e.metrics)
        for k, spec in figs.items():
            v = m.get(k)
            if spec.get("better") == "equal":
                if v != spec["value"]:
                    problems.append(f"{name}: {k} = {v!r}, baseline {spec['value']!r} (must not change)")
                continue
            if not isinstance(v, (int, float)):
                problems.append(f"{name}: {k} missing")
                continue
            worse = (v - spec["value"]) if spec["better"] == "lower" else (spec["value"] - v)
            tol = tolerance(spec)
            if worse > tol:
                problems.append(f"{name}: {k} = {v:.6g}, baseline {spec['value']:.6g} ({spec['better']} is better, "
                                f"tolerance {tol:.3g} = max({spec.get('tol', 0):g}, {spec.get('rel', 0):g} x value))")
    return problems

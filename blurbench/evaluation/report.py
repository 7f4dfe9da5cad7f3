"""``blurbench report``: result files -> leaderboard (Markdown + a self-contained HTML page) and a regression
check against a committed baseline.

Inputs: ``metrics.json`` files written by ``blurbench eval`` (and later by ``blurbench slam``), found
recursively under the given folders, and ``ranking.csv`` files of ``blurbench rank-metrics``. A *suite*
(``reports/suite.yaml``) lists jobs that produce such results from data at hand — evaluations of trajectory
files and blur synthesis on the embedded demo scene — so CI can rebuild the leaderboard from scratch.

Baseline (``reports/baseline.json``): ``{entry: {metric: {"value": v, "tol": t, "better": "lower"|"higher"}}}``.
A figure regresses when it is worse than its baseline value by more than ``tol`` (absolute).
"""

from __future__ import annotations

import base64
import csv
import html
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ..errors import ConfigError, DataFormatError
from ..io import write_text_atomic

log = logging.getLogger(__name__)

# BRIEF §5 / the paper's tables: reference figures, shown beside ours and labelled as the paper's.
PAPER_REFERENCE: list[dict[str, Any]] = [
    {"benchmark": "TUM RGB-D (avg of fr1_desk, fr2_xyz, fr3_office)", "metric": "ATE RMSE (m)", "unblur_slam": 0.336,
     "other": "Droid-SLAM 0.380"},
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
           "ssim": "higher", "num_associated": "higher"}
DEFAULT_TOL = {"ate_rmse_m": 1e-6, "rpe_trans_rmse_m": 1e-6, "rpe_rot_rmse_deg": 1e-4, "psnr_db": 0.05,
               "ssim": 1e-3, "num_associated": 0}
RUN_TOL = {"ate_rmse_m": 3e-3, "rpe_trans_rmse_m": 3e-3, "rpe_rot_rmse_deg": 0.3, "psnr_db": 0.5, "ssim": 0.01,
           "num_associated": 0}
"""Tolerances of entries produced by running a system (``slam/...``): optimisation results move slightly with
thread counts and floating-point summation order, unlike the exact evaluations above."""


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
            entries.append(Entry(rel if rel != "." else rc.parent.name, rc.parent, {"kind": "ranking", "ranking": rows},
                                 plots))
    return entries


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def leaderboard_markdown(entries: list[Entry], title: str = "blurbench leaderboard") -> str:
    traj = [e for e in entries if e.metrics.get("ate_rmse_m") is not None]
    imgs = [e for e in entries if e.metrics.get("psnr_db") is not None]
    lines = [f"# {title}", "", f"Generated {time.strftime('%Y-%m-%d %H:%M:%S')} by `blurbench report`. Figures "
             "measured here are ours; the paper's are in the last table, labelled as such.", ""]
    if traj:
        lines += ["## Trajectories", "",
                  "| entry | alignment | poses | ATE RMSE (mm) | ATE mean (mm) | ATE max (mm) | RPE trans RMSE (mm) | "
                  "RPE rot RMSE (°) |",
                  "|---|---|---:|---:|---:|---:|---:|---:|"]
        for e in sorted(traj, key=lambda e: (e.metrics["ate_rmse_m"], e.name)):
            m = e.metrics
            mm = [_fmt(None if m.get(k) is None else 1000.0 * m[k], 3)
                  for k in ("ate_rmse_m", "ate_mean_m", "ate_max_m", "rpe_trans_rmse_m")]
            lines.append(f"| {e.name} | {m.get('alignment')} | {m.get('num_associated')} | {' | '.join(mm)} | "
                         f"{_fmt(m.get('rpe_rot_rmse_deg'), 3)} |")
        lines.append("")
    if imgs:
        lines += ["## Renderings", "", "| entry | images | PSNR (dB) | SSIM | LPIPS | exposure compensation |",
                  "|---|---:|---:|---:|---:|---|"]
        for e in sorted(imgs, key=lambda e: (-e.metrics["psnr_db"], e.name)):
            m = e.metrics
            c = m.get("contract", {}).get("images", {})
            lines.append(f"| {e.name} | {c.get('count', '—')} | {_fmt(m['psnr_db'], 2)} | {_fmt(m.get('ssim'))} | "
                         f"{_fmt(m.get('lpips'))} | {c.get('exposure_compensation', '—')} |")
        lines.append("")
    rankings = [e for e in entries if e.metrics.get("kind") == "ranking"]
    for e in rankings:
        rows = e.metrics["ranking"][:10]  # ranking.csv is sorted by consistency
        if rows:
            lines += [f"## Blur-detector ranking: {e.name} (top 10 by consistency)", "",
                      "| metric | accuracy (%) | Cohen's d | consistency | 95 % CI |", "|---|---:|---:|---:|---|"]
            for r in rows:
                if not r.get("consistency"):
                    continue
                lines.append(f"| {r['metric']} | {float(r['accuracy']):.2f} | {float(r['effect_size']):.2f} | "
                             f"{float(r['consistency']):.2f} | [{float(r['consistency_ci_low']):.2f}, "
                             f"{float(r['consistency_ci_high']):.2f}] |")
            lines.append("")
    lines += ["## Paper reference (Unblur-SLAM, CVPR 2026) — reported by the authors, not measured here", "",
              "| benchmark | metric | Unblur-SLAM | others |", "|---|---|---:|---|"]
    lines += [f"| {r['benchmark']} | {r['metric']} | {r['unblur_slam']} | {r['other']} |" for r in PAPER_REFERENCE]
    return "\n".join(lines) + "\n"


def leaderboard_html(entries: list[Entry], markdown_text: str, title: str = "blurbench leaderboard") -> str:
    """A self-contained page: the tables (from the Markdown) and every entry's plots embedded as data URIs."""
    body: list[str] = []
    table: list[str] = []

    def flush():
        if table:
            rows = [r.strip().strip("|").split("|") for r in table if not set(r.replace("|", "").strip()) <= set("-:")]
            head, rest = rows[0], rows[1:]
            body.append("<table><thead><tr>" + "".join(f"<th>{html.escape(c.strip())}</th>" for c in head) +
                        "</tr></thead><tbody>" + "".join("<tr>" + "".join(f"<td>{html.escape(c.strip())}</td>"
                                                                         for c in r) + "</tr>" for r in rest) +
                        "</tbody></table>")
            table.clear()

    for line in markdown_text.splitlines():
        if line.startswith("|"):
            table.append(line)
            continue
        flush()
        if line.startswith("## "):
            body.append(f"<h2>{html.escape(line[3:])}</h2>")
        elif line.startswith("# "):
            body.append(f"<h1>{html.escape(line[2:])}</h1>")
        elif line.strip():
            body.append(f"<p>{html.escape(line)}</p>")
    flush()
    figs = [e for e in entries if e.plots]
    if figs:
        body.append("<h2>Plots</h2>")
        for e in figs:
            body.append(f"<h3>{html.escape(e.name)}</h3><div class='figs'>")
            for p in e.plots:
                data = base64.b64encode(p.read_bytes()).decode("ascii")
                body.append(f"<figure><img alt='{html.escape(p.name)}' src='data:image/png;base64,{data}'>"
                            f"<figcaption>{html.escape(p.name)}</figcaption></figure>")
            body.append("</div>")
    style = ("body{font-family:system-ui,sans-serif;margin:2em;max-width:1200px}table{border-collapse:collapse;"
             "margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}td:first-child,"
             "th:first-child{text-align:left}th{background:#f3f3f3}.figs{display:flex;flex-wrap:wrap;gap:12px}"
             "figure{margin:0}img{max-width:380px;border:1px solid #ddd}")
    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{style}</style></head><body>{''.join(body)}</body></html>\n")


def write_leaderboard(entries: list[Entry], out_dir: str | Path) -> tuple[Path, Path]:
    out = Path(out_dir)
    md = leaderboard_markdown(entries)
    write_text_atomic(out / "leaderboard.md", md)
    write_text_atomic(out / "index.html", leaderboard_html(entries, md))
    return out / "leaderboard.md", out / "index.html"


# ----------------------------------------------------------------------------------------------------------
# baseline


def make_baseline(entries: list[Entry]) -> dict[str, dict[str, dict[str, Any]]]:
    base: dict[str, dict[str, dict[str, Any]]] = {}
    for e in entries:
        tol = RUN_TOL if e.name.startswith("slam/") else DEFAULT_TOL
        figs = {k: {"value": e.metrics[k], "tol": tol[k], "better": better} for k, better in TRACKED.items()
                if isinstance(e.metrics.get(k), (int, float))}
        if figs:
            base[e.name] = figs
    return base


def check_baseline(entries: list[Entry], baseline: dict[str, dict[str, dict[str, Any]]]) -> list[str]:
    """Regressions (one line each): figures worse than the baseline beyond their tolerance, and baseline
    entries or figures that are missing now."""
    by_name = {e.name: e for e in entries}
    problems = []
    for name, figs in baseline.items():
        e = by_name.get(name)
        if e is None:
            problems.append(f"{name}: missing (in the baseline, not in the results)")
            continue
        for k, spec in figs.items():
            v = e.metrics.get(k)
            if not isinstance(v, (int, float)):
                problems.append(f"{name}: {k} missing")
                continue
            worse = (v - spec["value"]) if spec["better"] == "lower" else (spec["value"] - v)
            if worse > spec["tol"]:
                problems.append(f"{name}: {k} = {v:.6g}, baseline {spec['value']:.6g} ({spec['better']} is better, "
                                f"tolerance {spec['tol']:g})")
    return problems


# ----------------------------------------------------------------------------------------------------------
# suites


def run_suite(suite_path: str | Path, work_dir: str | Path, shared_data: str | Path | None = None,
              progress: bool = True) -> list[str]:
    """Run the jobs of a suite file into ``work_dir``; returns the result folders written.

    Job kinds: ``eval`` (``est``, ``gt`` and any EvalConfig option, or ``renders``/``gt_images``), ``slam``
    (``seq``, optional ``demo: {frames, blur, ...}`` and any SlamConfig option; its ``metrics.json`` is the result),
    ``synthesize`` (``seq`` + SynthConfig options, then the blurry frames are scored against the sharp ground
    truth: the "no deblurring" floor) and ``rank`` (``pairs``: pair datasets, ``metrics``: names; the detector
    study, written as ``ranking.csv`` and friends). Paths may use ``{shared}`` for the shared data folder and ``{work}``;
    a job whose inputs are missing is skipped with a warning (the baseline check then reports it).
    """
    from ..config import build_config
    from ..datasets import open_sequence
    from ..synth import SynthConfig, synthesize
    from .run import EvalConfig, evaluate, write_results

    suite_path = Path(suite_path)
    spec = yaml.safe_load(suite_path.read_text()) or {}
    shared = Path(shared_data) if shared_data else (suite_path.resolve().parents[2] / "shared" / "data")
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    done = []

    def sub(v):
        return v.format(shared=shared, work=work) if isinstance(v, str) else v

    for job in spec.get("jobs", []):
        job = {k: sub(v) for k, v in job.items()}
        name, kind = job.pop("name"), job.pop("kind")
        out = work / name
        missing = [job[k] for k in ("est", "gt", "seq", "renders", "gt_images") if k in job and
                   not str(job[k]).startswith("demo") and not Path(job[k]).exists()]
        if missing:
            log.warning("suite job %s skipped: missing %s", name, ", ".join(map(str, missing)))
            continue
        if kind == "eval":
            args = {k: job.pop(k, None) for k in ("est", "gt", "renders", "gt_images", "keyframes")}
            res = evaluate(args["est"], args["gt"], build_config(EvalConfig, job), renders=args["renders"],
                           gt_images=args["gt_images"], keyframes=args["keyframes"])
            write_results(res, out)
        elif kind == "synthesize":
            seq_opts = job.pop("seq_options", {}) or {}
            seq = open_sequence(job.pop("seq"), **seq_opts)
            syn = work / f"{name}-data"
            cfg = build_config(SynthConfig, job)
            synthesize(seq, cfg, syn, resume=True, progress=progress)
            if cfg.pairs:
                renders, gts = syn / "blur", syn / "sharp"
            else:
                renders, gts = syn / "rgb", syn / "sharp"
            write_results(evaluate(None, None, EvalConfig(), renders=renders, gt_images=gts), out)
        elif kind == "rank":
            from ..metrics.rank import load_pairs, rank_metrics

            pairs = [p for src in job.pop("pairs") for p in load_pairs(sub(src))]
            rank_metrics(pairs, out, metrics=job.pop("metrics", None), n_boot=int(job.pop("bootstrap", 200)),
                         cache=None, progress=progress)
        elif kind == "slam":
            from ..slam import DemoInput, SlamConfig, open_slam_input, run_slam

            demo = DemoInput(**(job.pop("demo", None) or {}))
            spec_seq = job.pop("seq")
            cfg = build_config(SlamConfig, job)
            seq = open_slam_input(spec_seq, out, cfg.width, cfg.height, demo, progress=progress)
            run_slam(seq, cfg, out, progress=progress)
        else:
            raise ConfigError(f"{suite_path}: job {name}: unknown kind {kind!r} (eval, synthesize, rank or slam)")
        done.append(str(out))
    return done

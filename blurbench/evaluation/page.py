"""The leaderboard as one self-contained HTML page (``index.html`` of ``blurbench report``).

What it holds: the tables of :func:`blurbench.evaluation.report.leaderboard_tables` (one per data kind, never ranked
against each other), sortable by a click on a column header (numbers numerically, missing values last in either
direction) and filterable by data kind with buttons; then one view per run with the files for it:

- the trajectory from above against the ground truth, aligned as its ``metrics.json`` says it was evaluated
  (:func:`blurbench.evaluation.trajectory_metrics.evaluate_trajectory` with the recorded alignment, association
  tolerance, offset and alignment poses), each pose coloured by its position error;
- the detector score of every frame over time, coloured by the frame's class (sharp / blurry / deblurred / failed),
  with the threshold (``frames.csv`` of ``blurbench slam``);
- the position error of every frame over time, coloured by class;
- a strip of renders beside their ground truth (held-out views first, else keyframe renders, else the images an
  ``eval --renders`` scored), a few, downscaled, as JPEG.

A run whose files are absent shows its table rows only; one whose files cannot be read gets a note naming the file
and the problem (and a warning in the log) instead of its figures.

Size: every image obeys :class:`PageBudget` (renders per run, longest side, JPEG quality, plot resolution), tables
show at most ``max_table_rows`` rows each (``leaderboard.md`` keeps them all), and the page never exceeds
``max_total_bytes``: run views are added in table order until the next would pass the cap; the runs left out are
named in a note at the top of the runs section. Everything is inline (figures as base64 PNG / JPEG data URIs, one
small script and style sheet): the page opens from disk with no network.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import logging
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import BlurbenchError, ConfigError, DataFormatError
from ..progress import progress_bar
from .report import DATA_KIND_TITLES, KINDS_ORDER, LEADERBOARD_INTRO, Entry, Table, entry_data_kind, entry_source

log = logging.getLogger(__name__)


@dataclass
class PageBudget:
    """Size limits of the page (module docstring)."""

    max_renders: int = 4
    """render / ground-truth pairs shown per run"""
    max_render_px: int = 200
    """longest side of an embedded render, pixels (downscaled, never upscaled)"""
    jpeg_quality: int = 70
    """JPEG quality of the embedded renders (1–95)"""
    plot_dpi: int = 72
    """resolution of the figures (5.6 in wide: about 400 px at 72 dpi)"""
    max_table_rows: int = 200
    """rows shown per table (the paper's reference table always whole); the rest are counted in a note
    (leaderboard.md has them all)"""
    max_total_bytes: int = 4 * 2 ** 20
    """the whole page, bytes (UTF-8); run views past it are summarised to their table rows"""

    def __post_init__(self):
        for k in ("max_renders", "max_render_px", "plot_dpi", "max_table_rows", "max_total_bytes"):
            if int(getattr(self, k)) < (0 if k == "max_renders" else 1):
                raise ConfigError(f"page budget: {k} must be positive, got {getattr(self, k)}")
        if not 1 <= int(self.jpeg_quality) <= 95:
            raise ConfigError(f"page budget: jpeg_quality must lie in [1, 95], got {self.jpeg_quality}")


@dataclass
class Figure:
    caption: str
    mime: str
    data: bytes


@dataclass
class RenderPair:
    label: str
    render: bytes  # JPEG
    gt: bytes  # JPEG


@dataclass
class RunView:
    """The figures of one run (:func:`run_view`)."""

    name: str
    kind: str
    facts: list[str] = field(default_factory=list)
    figures: list[Figure] = field(default_factory=list)
    renders: list[RenderPair] = field(default_factory=list)
    renders_from: str = ""
    notes: list[str] = field(default_factory=list)

    def empty(self) -> bool:
        return not (self.figures or self.renders or self.notes)


# ----------------------------------------------------------------------------------------------------------
# a run's files


def _resolve(entry: Entry, recorded: str | None, *fallbacks: str) -> Path | None:
    """The file ``metrics.json`` recorded (absolute, or relative to where the run was made: tried from the working
    folder), else the first of ``fallbacks`` (relative to the entry's folder) that exists; None when none does."""
    cands: list[Path] = []
    if recorded:
        cands.append(Path(recorded))
    if entry.path is not None:
        cands += [entry.path / f for f in fallbacks]
    return next((c for c in cands if c.is_file()), None)


def entry_evaluation(entry: Entry):
    """The entry's trajectory evaluation redone from its files, as ``metrics.json`` records it was done (alignment,
    association tolerance and offset, alignment poses, RPE spacing); None when the entry has no trajectory or its
    files are gone. Raises :class:`~blurbench.errors.BlurbenchError` when a file cannot be read."""
    from .formats import read_trajectory
    from .trajectory_metrics import evaluate_trajectory

    m = entry.metrics
    if m.get("ate_rmse_m") is None:
        return None
    est = _resolve(entry, m.get("estimate"), "trajectory.txt")
    gt = _resolve(entry, m.get("ground_truth"), "eval/groundtruth.txt")
    if est is None or gt is None:
        return None
    c = m.get("contract") or {}
    assoc = c.get("association") or {}
    rpe = c.get("rpe") or {}
    n = m.get("num_associated")
    n_align = c.get("alignment_poses")
    alignment = m.get("alignment") or c.get("alignment", "se3")
    return evaluate_trajectory(read_trajectory(gt), read_trajectory(est), alignment,
                               float(assoc.get("max_diff_s", 0.01)), float(assoc.get("offset_s", 0.0)),
                               None if n_align in (None, n) else int(n_align), float(rpe.get("delta", 1.0)),
                               "m" if rpe.get("unit") == "metres" else "f")


FRAMES_COLUMNS = ("timestamp_s", "detector_score", "threshold", "class")


def read_frames_csv(path: Path) -> dict[str, Any]:
    """``frames.csv`` of a SLAM run: ``timestamp_s``, ``detector_score``, ``threshold`` (``[N]`` float64, NaN where
    empty), ``class`` (``N`` strings) and ``keyframe`` (``[N]`` bool; False when the column is absent)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise DataFormatError(path, "no frames", expected="a header and one row per frame (blurbench slam)")
    missing = [c for c in FRAMES_COLUMNS if c not in rows[0]]
    if missing:
        raise DataFormatError(path, f"missing column(s) {', '.join(missing)}",
                              expected="the frames.csv columns of blurbench slam (" + ", ".join(FRAMES_COLUMNS) +
                              ", keyframe, ...)")

    def num(col: str) -> np.ndarray:
        out = np.full(len(rows), np.nan)
        for i, r in enumerate(rows):
            v = (r.get(col) or "").strip()
            if v:
                try:
                    out[i] = float(v)
                except ValueError:
                    raise DataFormatError(path, f"column {col}: not a number: {v!r}", line=i + 2) from None
        return out

    ts = num("timestamp_s")
    if np.isnan(ts).any():
        raise DataFormatError(path, "a frame without timestamp_s", line=int(np.argmax(np.isnan(ts))) + 2)
    return {"timestamp_s": ts, "detector_score": num("detector_score"), "threshold": num("threshold"),
            "class": [(r.get("class") or "").strip() or "unknown" for r in rows],
            "keyframe": np.array([(r.get("keyframe") or "0").strip() == "1" for r in rows])}


def _classes_at(frames: dict[str, Any], t_s: np.ndarray, max_diff_s: float) -> list[str] | None:
    """The class of the frame nearest each of ``t_s`` (within ``max_diff_s``); None when some have none."""
    ft = frames["timestamp_s"]
    order = np.argsort(ft)
    fts = ft[order]
    j = np.clip(np.searchsorted(fts, t_s), 1, len(fts) - 1) if len(fts) > 1 else np.zeros(len(t_s), int)
    if len(fts) > 1:
        j = np.where(np.abs(fts[j - 1] - t_s) <= np.abs(fts[j] - t_s), j - 1, j)
    if np.any(np.abs(fts[j] - t_s) > max_diff_s + 1e-9):
        return None
    return [frames["class"][int(order[k])] for k in j]


def _image_files(folder: Path) -> dict[str, Path]:
    if not folder.is_dir():
        return {}
    return {p.stem: p for p in sorted(folder.iterdir()) if p.suffix.lower() in (".png", ".jpg", ".jpeg")}


def render_pairs(entry: Entry) -> tuple[str, list[tuple[str, Path, Path]]]:
    """``(what, [(label, render, ground truth), ...])``: the held-out views of a SLAM run (``renders_heldout/`` beside
    ``renders_heldout_gt/``), else its keyframe renders (``renders/`` beside ``renders_gt/``), else the images an
    ``eval --renders`` scored (``metrics.json`` rows whose files still exist); labels carry the view's PSNR."""
    m = entry.metrics
    if entry.path is not None:
        for sub, what, scores in (("renders_heldout", "held-out views (never trained on): the map at the estimated "
                                   "pose (left) beside the sharp ground truth (right)",
                                   (m.get("heldout") or {}).get("per_image") or []),
                                  ("renders", "keyframe renders (trained on): the map (left) beside the ground truth "
                                   "(right)", (m.get("renders") or {}).get("rows") or [])):
            r, g = _image_files(entry.path / sub), _image_files(entry.path / f"{sub}_gt")
            names = [n for n in r if n in g]
            if names:
                psnr = {str(s.get("name")): s.get("psnr_db") for s in scores}
                return what, [(_label(n, psnr.get(n)), r[n], g[n]) for n in names]
    rows = (m.get("renders") or {}).get("rows") or []
    pairs = [(_label(str(row.get("name", "")), row.get("psnr_db")), Path(row["render"]), Path(row["gt"]))
             for row in rows if row.get("render") and row.get("gt")]
    pairs = [p for p in pairs if p[1].is_file() and p[2].is_file()]
    left = ("the blurred input (left)" if (m.get("contract") or {}).get("source") == "synthesis" else
            "the scored image (left)")
    return (f"{left} beside its ground truth (right)", pairs) if pairs else ("", [])


def _label(name: str, psnr_db: Any) -> str:
    return name + (f" · {psnr_db:.2f} dB" if isinstance(psnr_db, (int, float)) else "")


def _spread(items: list, k: int) -> list:
    """``k`` items evenly spread over ``items`` (first and last included)."""
    if k <= 0:
        return []
    if len(items) <= k:
        return list(items)
    idx = sorted({round(i * (len(items) - 1) / (k - 1)) for i in range(k)}) if k > 1 else [len(items) // 2]
    return [items[i] for i in idx]


def jpeg_thumbnail(path: Path, max_px: int, quality: int) -> bytes:
    """``path`` as an sRGB JPEG whose longest side is at most ``max_px``."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            im = im.convert("RGB")
            im.thumbnail((max_px, max_px), Image.Resampling.LANCZOS)
            buf = io.BytesIO()
            im.save(buf, format="JPEG", quality=int(quality), optimize=True)
    except OSError as e:
        raise DataFormatError(path, f"not a readable image ({e})") from None
    return buf.getvalue()


def run_view(entry: Entry, budget: PageBudget | None = None) -> RunView:
    """Every figure :mod:`this page <blurbench.evaluation.page>` shows for ``entry`` (possibly none)."""
    from .plots import ate_timeline_png, detector_timeline_png, trajectory_top_png

    budget = budget or PageBudget()
    m = entry.metrics
    v = RunView(entry.name, "all" if m.get("kind") == "ranking" else entry_data_kind(entry))
    frames = None
    fpath = entry.path / "frames.csv" if entry.path is not None else None
    if fpath is not None and fpath.is_file():
        try:
            frames = read_frames_csv(fpath)
        except (BlurbenchError, OSError) as e:
            v.notes.append(f"{fpath.name}: {e}")
    res = None
    try:
        res = entry_evaluation(entry)
    except (BlurbenchError, OSError, ValueError) as e:
        v.notes.append(f"trajectory not shown: {e}")
    if res is not None:
        recorded = float(m["ate_rmse_m"])
        if not math.isclose(res.ate["rmse"], recorded, rel_tol=1e-6, abs_tol=1e-12):
            v.notes.append(f"the trajectory files changed after metrics.json was written: ATE RMSE now "
                           f"{1000 * res.ate['rmse']:.3f} mm, recorded {1000 * recorded:.3f} mm")
        v.figures.append(Figure(f"top view against the ground truth, {res.alignment} aligned as evaluated, colour: "
                                "position error", "image/png", trajectory_top_png(res, budget.plot_dpi)))
    if frames is not None and np.isfinite(frames["detector_score"]).any():
        t0 = frames["timestamp_s"].min()
        v.figures.append(Figure("detector score per frame, coloured by class; dashed: the threshold", "image/png",
                                detector_timeline_png(frames["timestamp_s"] - t0, frames["detector_score"],
                                                      frames["threshold"], frames["class"], frames["keyframe"],
                                                      budget.plot_dpi)))
        counts: dict[str, int] = {}
        for c in frames["class"]:
            counts[c] = counts.get(c, 0) + 1
        v.facts.append(f"{len(frames['class'])} frames: " + ", ".join(f"{n} {c}" for c, n in counts.items()) +
                       f"; {int(frames['keyframe'].sum())} keyframes")
    if res is not None:
        classes = None if frames is None else _classes_at(frames, res.timestamps_s, res.max_diff_s + abs(res.offset_s))
        v.figures.append(Figure("position error per frame" + (", coloured by class" if classes else ""), "image/png",
                                ate_timeline_png(res, classes, budget.plot_dpi)))
        v.facts.insert(0, f"ATE RMSE {1000 * res.ate['rmse']:.3f} mm over {res.num_associated} poses "
                          f"({res.alignment})")
    h = m.get("heldout") or {}
    kf = "keyframe PSNR" if entry_source(entry) == "blurbench slam" else "PSNR"
    for label, val in (("held-out PSNR", h.get("psnr_db")), (kf, m.get("psnr_db"))):
        if isinstance(val, (int, float)):
            v.facts.append(f"{label} {val:.2f} dB")
    what, pairs = render_pairs(entry)
    if pairs and budget.max_renders:
        try:
            for label, r, g in _spread(pairs, budget.max_renders):
                v.renders.append(RenderPair(label, jpeg_thumbnail(r, budget.max_render_px, budget.jpeg_quality),
                                            jpeg_thumbnail(g, budget.max_render_px, budget.jpeg_quality)))
            v.renders_from = f"{len(v.renders)} of {len(pairs)} {what}"
        except BlurbenchError as e:
            v.renders = []
            v.notes.append(f"renders not shown: {e}")
    if not v.figures and entry.plots:  # e.g. the detector study's plots, or an eval whose inputs moved away
        for p in entry.plots:
            v.figures.append(Figure(p.name, "image/png", p.read_bytes()))
    for note in v.notes:
        log.warning("report page, %s: %s", entry.name, note)
    return v


# ----------------------------------------------------------------------------------------------------------
# HTML


def _slug(name: str) -> str:
    return "run-" + re.sub(r"[^A-Za-z0-9_-]+", "-", name).strip("-")


def _b64(mime: str, data: bytes) -> str:
    return f"data:{mime};base64," + base64.b64encode(data).decode("ascii")


def _table_html(t: Table, linked: set[str], max_rows: int) -> str:
    kind = t.kind or "all"
    if t.section == "paper":  # a fixed list, never cut
        max_rows = len(t.rows)
    head = "".join(f"<th scope='col' data-col='{i}' class='{a}' title='sort by {html.escape(c)}'>"
                   f"{html.escape(c)}<span class='arrow'></span></th>"
                   for i, (c, a) in enumerate(zip(t.columns, t.align)))
    body = []
    for row, name in list(zip(t.rows, t.row_entries))[:max_rows]:
        tds = []
        for i, (cell, a) in enumerate(zip(row, t.align)):
            text = html.escape(cell.text)
            if i == 0 and name is not None and name in linked and t.section in ("trajectories", "renderings"):
                text = f"<a href='#{_slug(name)}'>{text}</a>"
            key = cell.sort
            attr = ("" if isinstance(key, str) else f" data-sort='{key!r}'" if key is not None and math.isfinite(key)
                    else " data-sort=''")
            tds.append(f"<td class='{a}'{attr}>{text}</td>")
        body.append(f"<tr data-kind='{kind}'>{''.join(tds)}</tr>")
    more = len(t.rows) - max_rows
    note = (f"<p class='note'>{more} more row(s) not shown (the page shows {max_rows} per table); leaderboard.md "
            "has them all.</p>" if more > 0 else "")
    return (f"<section class='tbl' data-kind='{kind}'><h2>{html.escape(t.title)}</h2>"
            f"<table class='lb' data-section='{t.section}' data-kind='{kind}'><thead><tr>{head}</tr></thead>"
            f"<tbody>{''.join(body)}</tbody></table>{note}</section>")


def _view_html(v: RunView) -> str:
    parts = [f"<section class='run' id='{_slug(v.name)}' data-kind='{v.kind}'><h3>{html.escape(v.name)} "
             f"<span class='kind'>{'detector study' if v.kind == 'all' else html.escape(v.kind)}</span></h3>"]
    if v.facts:
        parts.append("<p class='facts'>" + " · ".join(html.escape(f) for f in v.facts) + "</p>")
    for n in v.notes:
        parts.append(f"<p class='note'>{html.escape(n)}</p>")
    if v.figures:
        parts.append("<div class='figs'>" + "".join(
            f"<figure class='plot'><img alt='{html.escape(f.caption)}' src='{_b64(f.mime, f.data)}'>"
            f"<figcaption>{html.escape(f.caption)}</figcaption></figure>" for f in v.figures) + "</div>")
    if v.renders:
        parts.append(f"<p class='cap'>{html.escape(v.renders_from)}</p>"
                     "<div class='strip'>" + "".join(
                         f"<figure class='pair'><div><img alt='render {html.escape(p.label)}' "
                         f"src='{_b64('image/jpeg', p.render)}'><img alt='ground truth {html.escape(p.label)}' "
                         f"src='{_b64('image/jpeg', p.gt)}'></div><figcaption>{html.escape(p.label)}</figcaption>"
                         "</figure>" for p in v.renders) + "</div>")
    return "".join(parts) + "</section>"


STYLE = (
    "body{font-family:system-ui,sans-serif;margin:1.5em auto;max-width:1280px;padding:0 1em;color:#222}"
    "table{border-collapse:collapse;margin:.5em 0 1em}td,th{border:1px solid #ccc;padding:3px 8px}"
    "th{background:#f3f3f3;cursor:pointer;user-select:none;white-space:nowrap}th:hover{background:#e6e6e6}"
    ".r{text-align:right}.l{text-align:left}.arrow{color:#888;font-size:80%;padding-left:3px}"
    "nav{position:sticky;top:0;background:#fff;padding:.5em 0;border-bottom:1px solid #ddd;z-index:1}"
    "nav button{margin-right:.4em;padding:3px 10px;border:1px solid #999;background:#f7f7f7;border-radius:4px;"
    "cursor:pointer}nav button.on{background:#2a6ebb;color:#fff;border-color:#2a6ebb}"
    ".note{color:#8a4b00;background:#fff6e5;padding:4px 8px;border-left:3px solid #e0a040}"
    ".run{border-top:1px solid #ddd;margin-top:1.2em}.kind{font-size:70%;color:#fff;background:#777;"
    "border-radius:3px;padding:1px 6px;vertical-align:middle}.facts,.cap{color:#444;font-size:90%}"
    ".figs,.strip{display:flex;flex-wrap:wrap;gap:10px}figure{margin:0}figcaption{font-size:80%;color:#555;"
    "max-width:400px}.plot img{width:400px;max-width:100%;border:1px solid #ddd}"
    ".pair div{display:flex;gap:2px}.pair img{height:120px;width:auto;border:1px solid #ddd}"
    "[hidden]{display:none!important}")

SCRIPT = r"""
(function(){
  function key(td){
    var s=td.getAttribute('data-sort');
    if(s===null){return {missing:false,num:false,v:td.textContent.trim().toLowerCase()};}
    if(s===''){return {missing:true};}
    return {missing:false,num:true,v:parseFloat(s)};
  }
  document.querySelectorAll('table.lb').forEach(function(tb){
    tb.querySelectorAll('th').forEach(function(th){
      th.addEventListener('click',function(){
        var col=+th.getAttribute('data-col');
        var asc=th.getAttribute('aria-sort')!=='ascending';
        tb.querySelectorAll('th').forEach(function(o){o.removeAttribute('aria-sort');
          o.querySelector('.arrow').textContent='';});
        th.setAttribute('aria-sort',asc?'ascending':'descending');
        th.querySelector('.arrow').textContent=asc?'\u25b2':'\u25bc';
        var body=tb.tBodies[0];
        var rows=Array.prototype.slice.call(body.rows).map(function(r,i){return {r:r,i:i,k:key(r.cells[col])};});
        rows.sort(function(a,b){
          if(a.k.missing||b.k.missing){return (a.k.missing-b.k.missing)||(a.i-b.i);}
          var c=(a.k.num&&b.k.num)?a.k.v-b.k.v:String(a.k.v).localeCompare(String(b.k.v));
          return (asc?c:-c)||(a.i-b.i);
        });
        rows.forEach(function(x){body.appendChild(x.r);});
      });
    });
  });
  var buttons=document.querySelectorAll('nav button[data-filter]');
  buttons.forEach(function(b){
    b.addEventListener('click',function(){
      var k=b.getAttribute('data-filter');
      buttons.forEach(function(o){o.classList.toggle('on',o===b);});
      document.querySelectorAll('tr[data-kind],section[data-kind]').forEach(function(el){
        var ek=el.getAttribute('data-kind');
        el.hidden=!(k==='all'||ek==='all'||ek===k);
      });
    });
  });
})();
"""


def leaderboard_page(entries: list[Entry], tables: list[Table], title: str = "blurbench leaderboard",
                     budget: PageBudget | None = None, progress: bool = True) -> str:
    """The page (module docstring) for ``entries`` and their ``tables``, within ``budget``."""
    budget = budget or PageBudget()
    kinds = [k for k in KINDS_ORDER if any(t.kind == k for t in tables)]
    by_name = {e.name: e for e in entries}
    order: list[str] = []  # run views in table order: each kind's trajectories, then renderings, then the rest
    for t in tables:
        for n in t.row_entries:
            if n is not None and n not in order:
                order.append(n)
    order += [e.name for e in entries if e.name not in order]

    filt = "".join(f"<button type='button' data-filter='{k}'>{html.escape(k)}</button>" for k in kinds)
    nav = ("<nav><strong>data kind:</strong> <button type='button' class='on' data-filter='all'>all</button>" + filt +
           " <a href='#runs'>runs</a></nav>")

    def page(linked: set[str], views_html: str, summary: str) -> str:
        head = (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
                f"<meta name='viewport' content='width=device-width'><style>{STYLE}</style></head><body>")
        intro = (f"<h1>{html.escape(title)}</h1><p>Generated {time.strftime('%Y-%m-%d %H:%M:%S')} by "
                 f"<code>blurbench report</code>. {html.escape(LEADERBOARD_INTRO)} Click a column header to sort; "
                 "the buttons show one kind of data.</p>")
        kinds_p = "".join(f"<li><b>{html.escape(k)}</b>: {html.escape(DATA_KIND_TITLES[k])}</li>" for k in kinds)
        tabs = "".join(_table_html(t, linked, budget.max_table_rows) for t in tables)
        runs = (f"<section id='runs' data-kind='all'><h2>Runs</h2><p>One view per run with the files for it: "
                "trajectory against the ground truth, detector score and position error per frame, renders beside "
                f"the ground truth. Entries without them appear in the tables only.</p>{summary}</section>{views_html}")
        return (head + intro + nav + (f"<ul>{kinds_p}</ul>" if kinds_p else "") + tabs + runs +
                f"<script>{SCRIPT}</script></body></html>\n")

    def summary_note(left: list[str]) -> str:
        if not left:
            return ""
        shown = ", ".join(html.escape(n) for n in left[:40]) + (f" and {len(left) - 40} more" if len(left) > 40 else "")
        return (f"<p class='note' id='summarised'>{len(left)} run(s) summarised to their table rows: the page is "
                f"capped at {budget.max_total_bytes / 2 ** 20:.1f} MiB ({shown}).</p>")

    reserve = len(summary_note(order).encode())  # the longest note the page can need
    used = len(page(set(order), "", "").encode()) + reserve
    if used > budget.max_total_bytes:
        raise ConfigError(f"page budget: the tables alone take {used} bytes, over max_total_bytes "
                          f"{budget.max_total_bytes}; lower max_table_rows or raise the cap")
    views: list[str] = []
    linked: set[str] = set()
    left: list[str] = []
    for name in progress_bar(order, desc="page views", unit="run", enabled=progress):
        if left:  # the cap is reached: no more views are made
            if _has_files(by_name[name]):
                left.append(name)
            continue
        v = run_view(by_name[name], budget)
        if v.empty():
            continue
        h = _view_html(v)
        if used + len(h.encode()) > budget.max_total_bytes:
            left.append(name)
            continue
        used += len(h.encode())
        views.append(h)
        linked.add(name)
    return page(linked, "".join(views), summary_note(left))


def _has_files(e: Entry) -> bool:
    """Whether ``e`` could have a view (cheap: no file is read)."""
    if e.plots:
        return True
    if e.path is None:
        return False
    return any((e.path / f).exists() for f in ("frames.csv", "trajectory.txt", "renders", "renders_heldout")) or bool(
        e.metrics.get("estimate") or (e.metrics.get("renders") or {}).get("rows"))

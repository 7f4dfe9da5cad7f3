"""``blurbench sweep SPEC.yaml --out DIR``: a grid of ``slam`` / ``synthesize`` / ``eval`` configurations ×
sequences × seeds, each job in its own folder, resumable, on any executor, with a summary table and plot at the end.

A top-floor module beside :mod:`blurbench.suite`: a sweep job *is* a suite job (:class:`blurbench.suite.Job`) with
resolved options, run by the suite's runner of its kind (:data:`blurbench.suite.RUNNERS`).

Spec (YAML; :func:`load_sweep` checks it before anything runs)::

    kind: slam                       # slam | synthesize | eval (every job of a sweep is of one kind)
    sequences:                       # a list of sequence names / paths, or named option sets
      kitchen:
        seq: "{shared}/7scenes_redkitchen"
        synthesize: {start: 130, max_frames: 103, stride: 3, ...}   # slam only: the input is synthesized first
    seeds: [0, 1]                    # or N (seeds 0 .. N-1); default [0]
    base: {width: 160, height: 120}  # options of every job
    configurations:                  # named option sets (default: one, "default", with no options)
      default: {}
      off: {blur_handling: "off"}
    grid:                            # optional: option -> values; every combination, crossed with configurations
      mapping.iterations: [20, 40]
    shared: ../shared/data           # optional: the folder for {shared} (default: ../shared/data beside the checkout)

A job's options are ``base``, then the sequence's, then the configuration's, then the grid point's (later wins);
string options may use ``{shared}`` and ``{work}`` (the sweep's output folder). The seed seeds the SLAM run and its
demo or ``synthesize`` input (``slam``), the synthesis (``synthesize``); ``eval`` jobs have none to seed.

Jobs: the content key of a job is the SHA-256 of the canonical JSON of its kind, resolved options (as written, before
``{shared}`` is filled in), seed, sequence and the blurbench version; its folder is
``DIR/jobs/<config>-<seq>-s<seed>-<key8>/``. A job is finished when its ``job.json`` says ``status: ok`` (with its
outputs, figures and wall time); a rerun skips finished jobs, retries failed and interrupted ones (a failure is
recorded in ``job.json`` with ``status: failed`` and the error; the other jobs finish). Synthesized and demo inputs
of ``slam`` jobs are made first, once per sequence and seed, shared by the configurations (``DIR/inputs/``, the
demo's in the user cache); an input is finished when its ``manifest.json`` (written last) exists.

Outputs: ``sweep.json`` (the resolved jobs), ``summary.csv`` and ``summary.md`` (per configuration × sequence: mean
± sample std over seeds of each figure, counts of finished and failed jobs) and ``summary.png``.
"""

from __future__ import annotations

import csv
import hashlib
import io as _io
import itertools
import json
import logging
import math
import re
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from . import __version__
from .errors import ConfigError
from .io import atomic_path, write_json_atomic, write_text_atomic

log = logging.getLogger(__name__)

SWEEP_KINDS = ("slam", "synthesize", "eval")
SPEC_KEYS = ("kind", "sequences", "seeds", "base", "configurations", "grid", "shared", "data_kind")
FIGURES = {
    "ate_rmse_m": "ATE RMSE (m)",
    "rpe_trans_rmse_m": "RPE trans. RMSE (m)",
    "rpe_rot_rmse_deg": "RPE rot. RMSE (deg)",
    "heldout_psnr_db": "held-out PSNR (dB)",
    "heldout_ssim": "held-out SSIM",
    "psnr_db": "PSNR (dB; slam: keyframes)",
    "ssim": "SSIM (slam: keyframes)",
    "fps": "frames/s",
}
"""The figures a summary reports (those the jobs have): from ``metrics.json`` (the held-out block as
``heldout_*``) and, for ``slam`` jobs, ``runtime.json``'s frames per second."""
JOB_FILE = "job.json"


@dataclass(frozen=True)
class SweepJob:
    """One job: configuration, sequence and seed names, its kind and resolved options; ``input``: the
    ``synthesize`` options of a ``slam`` job's input (or None)."""

    config: str
    sequence: str
    seed: int
    kind: str
    options: dict[str, Any]
    input: dict[str, Any] | None = None
    key: str = ""

    @property
    def folder(self) -> str:
        return f"{_safe(self.config)}-{_safe(self.sequence)}-s{self.seed}-{self.key[:8]}"


@dataclass
class SweepSpec:
    path: Path
    kind: str
    jobs: list[SweepJob]
    shared: Path
    data_kind: str | None = None
    configurations: list[str] = field(default_factory=list)
    sequences: list[str] = field(default_factory=list)
    seeds: list[int] = field(default_factory=list)


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._+=-]+", "_", str(name)).strip("_") or "_"


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, default=str)


def content_key(obj: Any) -> str:
    """SHA-256 (hex) of the canonical JSON of ``obj`` (keys sorted, no whitespace)."""
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()


def _mapping(path: Path, name: str, v: Any) -> dict[str, Any]:
    if v is None:
        return {}
    if not isinstance(v, dict):
        raise ConfigError(f"{path}: {name} must be a mapping of options, got {v!r}")
    return dict(v)


def load_sweep(spec_path: str | Path, shared_data: str | Path | None = None) -> SweepSpec:
    """The jobs of a sweep spec (module docstring), checked: every error names the file and the key."""
    import difflib

    path = Path(spec_path)
    try:
        spec = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"sweep spec not found: {path}") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({e})") from None
    if not isinstance(spec, dict):
        raise ConfigError(f"{path}: a sweep spec is a mapping (kind, sequences, seeds, base, configurations, grid)")
    for k in spec:
        if k not in SPEC_KEYS:
            close = difflib.get_close_matches(str(k), SPEC_KEYS, n=1)
            raise ConfigError(f"{path}: unknown key {k!r}" + (f"; did you mean {close[0]!r}?" if close else "") +
                              f" (known: {', '.join(SPEC_KEYS)})")
    kind = spec.get("kind")
    if kind not in SWEEP_KINDS:
        raise ConfigError(f"{path}: kind must be one of {', '.join(SWEEP_KINDS)}, got {kind!r}")

    raw_seqs = spec.get("sequences")
    if not raw_seqs:
        raise ConfigError(f"{path}: 'sequences' is required (a list of names / paths, or name: {{options}})")
    seqs: dict[str, dict[str, Any]] = {}
    if isinstance(raw_seqs, list):
        for s in raw_seqs:
            if not isinstance(s, str):
                raise ConfigError(f"{path}: sequences: a list holds names or paths; give option sets as a mapping "
                                  f"name: {{...}}, got {s!r}")
            if kind == "eval":
                raise ConfigError(f"{path}: eval sweeps name their sequences with options (name: {{est: ..., gt: "
                                  "...}}), not as a list")
            seqs[Path(s).name or s] = {"seq": s}
    elif isinstance(raw_seqs, dict):
        for name, v in raw_seqs.items():
            seqs[str(name)] = {"seq": v} if isinstance(v, str) and kind != "eval" else \
                _mapping(path, f"sequences.{name}", v)
    else:
        raise ConfigError(f"{path}: sequences must be a list or a mapping, got {raw_seqs!r}")
    for name, o in seqs.items():
        if kind in ("slam", "synthesize") and "seq" not in o:
            raise ConfigError(f"{path}: sequences.{name} needs 'seq' (a sequence name or path)")
        if "synthesize" in o and kind != "slam":
            raise ConfigError(f"{path}: sequences.{name}.synthesize: only slam sweeps synthesize their input")
        if "synthesize" in o and "demo" in o:
            raise ConfigError(f"{path}: sequences.{name}: give either synthesize (an input made from seq) or demo")

    seeds_v = spec.get("seeds", [0])
    if isinstance(seeds_v, int) and not isinstance(seeds_v, bool):
        if seeds_v < 1:
            raise ConfigError(f"{path}: seeds: N must be at least 1, got {seeds_v}")
        seeds = list(range(seeds_v))
    elif isinstance(seeds_v, list) and seeds_v and all(isinstance(s, int) and not isinstance(s, bool)
                                                       for s in seeds_v):
        seeds = list(dict.fromkeys(seeds_v))
    else:
        raise ConfigError(f"{path}: seeds must be a count N or a list of integers, got {seeds_v!r}")

    base = _mapping(path, "base", spec.get("base"))
    configs = spec.get("configurations")
    if configs is None:
        configs = {"default": {}}
    if not isinstance(configs, dict) or not configs:
        raise ConfigError(f"{path}: configurations must be a mapping name: {{options}}, got {configs!r}")
    configs = {str(n): _mapping(path, f"configurations.{n}", v) for n, v in configs.items()}
    grid = _mapping(path, "grid", spec.get("grid"))
    for k, vals in grid.items():
        if not isinstance(vals, list) or not vals:
            raise ConfigError(f"{path}: grid.{k} must be a non-empty list of values, got {vals!r}")
    if grid:
        points = [dict(zip(grid, combo)) for combo in itertools.product(*grid.values())]
        named = {}
        for cname, copts in configs.items():
            for pt in points:
                label = ",".join(f"{k}={v}" for k, v in pt.items())
                named[label if spec.get("configurations") is None else f"{cname}+{label}"] = {**copts, **pt}
        configs = named

    if shared_data:
        shared = Path(shared_data)
    elif spec.get("shared"):  # relative to the spec's folder
        shared = path.parent / Path(str(spec["shared"])).expanduser()
    else:
        shared = Path(__file__).resolve().parents[2] / "shared" / "data"
    jobs = []
    for cname, copts in configs.items():
        for sname, sopts in seqs.items():
            for seed in seeds:
                opts = {**base, **sopts, **copts}
                synth = opts.pop("synthesize", None) if kind == "slam" else None
                if synth is not None and not isinstance(synth, dict):
                    raise ConfigError(f"{path}: sequences.{sname}.synthesize must be a mapping of synthesis options")
                key = content_key({"kind": kind, "options": opts, "input": synth, "seed": seed, "sequence": sname,
                                   "blurbench": __version__})
                jobs.append(SweepJob(cname, sname, seed, kind, opts, synth, key))
    checked: set[str] = set()
    for j in jobs:
        for cls, opts in _config_layers(j):
            key = canonical_json([cls.__name__, opts])
            if key in checked:
                continue
            checked.add(key)
            try:
                from .config import build_config

                build_config(cls, opts)
            except (ConfigError, ValueError, TypeError) as e:
                raise ConfigError(f"{path}: configuration {j.config!r}, sequence {j.sequence!r}: {e}") from None
    folders = [j.folder for j in jobs]
    if len(set(folders)) != len(folders):
        raise ConfigError(f"{path}: two jobs resolve to the same folder (configuration or sequence names that differ "
                          "only in punctuation)")
    return SweepSpec(path, kind, jobs, shared, spec.get("data_kind"), list(configs), list(seqs), seeds)


RUNNER_KEYS = {"slam": ("seq", "demo"), "synthesize": ("seq", "seq_options"),
               "eval": ("est", "gt", "renders", "gt_images", "keyframes")}
"""Options a kind's suite runner takes itself; the rest build its config dataclass."""


def _config_layers(job: SweepJob) -> list[tuple[type, dict[str, Any]]]:
    """The config dataclasses a job's options must build (checked before anything runs)."""
    opts = {k: v for k, v in job.options.items() if k not in RUNNER_KEYS[job.kind]}
    if job.kind == "slam":
        from .slam.config import SlamConfig
        from .synth.config import SynthConfig

        return [(SlamConfig, opts)] + ([(SynthConfig, dict(job.input))] if job.input is not None else [])
    if job.kind == "synthesize":
        from .synth.config import SynthConfig

        return [(SynthConfig, opts)]
    from .evaluation.run import EvalConfig

    return [(EvalConfig, opts)]


# ----------------------------------------------------------------------------------------------------------------
# running


def _input_name(job: SweepJob) -> str:
    synth_key = content_key({"seq": job.options.get("seq"), "seq_options": job.options.get("seq_options"),
                             "synthesize": job.input, "seed": job.seed, "blurbench": __version__})
    return f"{_safe(job.sequence)}-s{job.seed}-{synth_key[:8]}"


def read_job(folder: Path) -> dict[str, Any] | None:
    """A job folder's ``job.json`` (None when absent or unreadable: the job did not finish)."""
    try:
        return json.loads((Path(folder) / JOB_FILE).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def job_figures(out: Path) -> dict[str, float]:
    """The :data:`FIGURES` a finished job wrote: ``metrics.json`` (held-out block as ``heldout_*``), slam's fps."""
    figs: dict[str, float] = {}
    try:
        m = json.loads((out / "metrics.json").read_text())
    except (OSError, json.JSONDecodeError):
        m = {}
    held = m.get("heldout") or {}
    m = {**m, "heldout_psnr_db": held.get("psnr_db"), "heldout_ssim": held.get("ssim")}
    try:
        m["fps"] = json.loads((out / "runtime.json").read_text()).get("fps")
    except (OSError, json.JSONDecodeError):
        pass
    for k in FIGURES:
        v = m.get(k)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            figs[k] = float(v)
    return figs


def run_sweep_job(kind: str, name: str, data_kind: str | None, options: dict[str, Any], seed: int | None,
                  out: str, work: str, shared: str, progress: bool, record: dict[str, Any]) -> dict[str, Any]:
    """Run one job (the task an executor runs) with the suite runner of ``kind`` into ``out`` and write its
    ``job.json``: ``record`` plus status, outputs, figures, wall time (and the error when it failed)."""
    from .suite import Job, Substitution, _Context, run_job

    out_p, t0 = Path(out), time.perf_counter()
    out_p.mkdir(parents=True, exist_ok=True)
    (out_p / JOB_FILE).unlink(missing_ok=True)  # a retried job: its failure record goes
    sub = Substitution(Path(shared), Path(work))
    ctx = _Context(Path(work), progress, seed, sub)
    rec = dict(record)
    try:
        run_job(Job(name, kind, data_kind, sub(options)), out_p, ctx)
        rec["status"] = "ok"
        rec["figures"] = job_figures(out_p)
    except Exception as e:  # recorded; the other jobs go on
        rec["status"] = "failed"
        rec["error"] = f"{type(e).__name__}: {e}"
        rec["traceback"] = traceback.format_exc()
    out_p.mkdir(parents=True, exist_ok=True)  # a runner may have cleared it before failing
    rec["outputs"] = sorted(p.name + ("/" if p.is_dir() else "") for p in out_p.iterdir() if p.name != JOB_FILE)
    rec["wall_s"] = round(time.perf_counter() - t0, 3)
    write_json_atomic(out_p / JOB_FILE, rec)
    return rec


def prepare_synth_input(seq: str, seq_options: dict[str, Any] | None, options: dict[str, Any], dst: str,
                        progress: bool) -> str:
    """Synthesize a ``slam`` job's input (``synthesize:`` of its sequence) into ``dst`` unless it is there already
    (``manifest.json``, written last); an interrupted synthesis resumes. Returns ``dst``."""
    from .config import build_config
    from .datasets import open_sequence
    from .synth import SynthConfig, synthesize

    out = Path(dst)
    if not (out / "manifest.json").is_file():
        synthesize(open_sequence(seq, **(seq_options or {})), build_config(SynthConfig, options), out,
                   resume=out.exists(), progress=progress)
    return str(out)


def prepare_demo_input(seq: str, options: dict[str, Any], demo: dict[str, Any], seed: int) -> str:
    """Synthesize (once, into the user cache) the demo input a ``slam`` job with these options reads, so that jobs
    running at once never make the same input together."""
    from .config import build_config
    from .slam import DemoInput, SlamConfig, open_slam_input

    cfg = build_config(SlamConfig, {k: v for k, v in options.items() if k not in ("seq", "demo")})
    seq_obj = open_slam_input(seq, Path("."), cfg.width, cfg.height, DemoInput(**{**demo, "seed": seed}),
                              progress=False)
    return str(seq_obj.root)


def _failed_record(rec: dict[str, Any], error: str, tb: str = "") -> dict[str, Any]:
    return {**rec, "status": "failed", "error": error, "traceback": tb, "outputs": [], "wall_s": 0.0}


def run_sweep(spec_path: str | Path, out_dir: str | Path, executor: str | Any | None = None, workers: int = 1,
              scheduler: str | None = None, shared_data: str | Path | None = None,
              progress: bool = True) -> dict[str, Any]:
    """Run (or resume) the sweep of ``spec_path`` into ``out_dir`` (module docstring) and write its summary.
    Returns ``{"jobs", "skipped", "ran", "failed", "summary": {...paths}}``."""
    from .executor import TaskFailure, open_executor, run_tasks
    from .suite import Substitution

    spec = load_sweep(spec_path, shared_data)
    out = Path(out_dir)
    (out / "jobs").mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "sweep.json", {
        "schema": "blurbench.sweep.v1", "spec": str(spec.path), "kind": spec.kind, "blurbench": __version__,
        "jobs": [{"folder": j.folder, "key": j.key, "configuration": j.config, "sequence": j.sequence,
                  "seed": j.seed, "options": j.options, "input": j.input} for j in spec.jobs]})
    todo = []
    for j in spec.jobs:
        rec = read_job(out / "jobs" / j.folder)
        if rec is None or rec.get("status") != "ok":
            todo.append(j)
    skipped = len(spec.jobs) - len(todo)
    if skipped:
        log.info("sweep: %d of %d jobs finished before, %d to run", skipped, len(spec.jobs), len(todo))
    sub = Substitution(spec.shared, out)
    failed = 0
    # nothing to run (a finished sweep): no cluster to start
    with open_executor(executor if todo else "local", workers if todo else 1, scheduler if todo else None) as ex:
        # 1. inputs of slam jobs, once per sequence and seed (shared by every configuration)
        inputs: dict[str, tuple] = {}
        demos: dict[str, tuple] = {}
        for j in todo:
            if j.input is not None:
                name = _input_name(j)
                dst = out / "inputs" / name
                if not (dst / "manifest.json").is_file():
                    inputs[name] = (sub(j.options["seq"]), sub(j.options.get("seq_options")),
                                    {**sub(j.input), "seed": j.seed}, str(dst), progress and ex.workers == 1)
            elif j.kind == "slam" and str(j.options.get("seq", "")).startswith("demo"):
                demo = dict(j.options.get("demo") or {})
                k = content_key({"options": {k: v for k, v in j.options.items() if k in ("width", "height")},
                                 "demo": demo, "seed": j.seed})
                demos.setdefault(k, (j.options["seq"], sub(j.options), demo, j.seed))
        input_failures: dict[str, str] = {}
        for name, res in run_tasks(prepare_synth_input, inputs, executor=ex, progress=progress,
                                   desc="sweep inputs", unit="input"):
            if isinstance(res, TaskFailure):
                input_failures[name] = str(res)
                log.error("sweep input %s failed: %s", name, res)
        for k, res in run_tasks(prepare_demo_input, demos, executor=ex, progress=False, desc="demo inputs"):
            if isinstance(res, TaskFailure):
                log.warning("demo input could not be prepared ahead (%s); the jobs make it themselves", res)
        # 2. the jobs
        tasks: dict[str, tuple] = {}
        for j in todo:
            folder = out / "jobs" / j.folder
            rec = {"configuration": j.config, "sequence": j.sequence, "seed": j.seed, "kind": j.kind, "key": j.key,
                   "options": j.options, "input": j.input, "blurbench": __version__}
            opts = dict(j.options)
            if j.input is not None:
                name = _input_name(j)
                if name in input_failures:
                    folder.mkdir(parents=True, exist_ok=True)
                    write_json_atomic(folder / JOB_FILE, _failed_record(
                        rec, f"its input {name} failed: {input_failures[name]}"))
                    failed += 1
                    continue
                opts["seq"] = str(out / "inputs" / name)
                opts.pop("seq_options", None)
            if j.kind == "synthesize":
                opts["seed"] = j.seed
            tasks[j.folder] = (j.kind, "synthesized" if j.kind == "synthesize" else j.folder, spec.data_kind, opts,
                               j.seed if j.kind == "slam" else None, str(folder),
                               str(folder) if j.kind == "synthesize" else str(out / "jobs"), str(spec.shared),
                               progress and ex.workers == 1, rec)
        for folder, res in run_tasks(run_sweep_job, tasks, executor=ex, progress=progress, desc="sweep jobs",
                                     unit="job"):
            if isinstance(res, TaskFailure):  # the worker died: the record is written here
                write_json_atomic(out / "jobs" / folder / JOB_FILE, _failed_record(tasks[folder][-1], str(res),
                                                                                   res.traceback))
                failed += 1
            elif res.get("status") != "ok":
                log.error("sweep job %s failed: %s", folder, res.get("error"))
                failed += 1
    paths = write_summary(spec, out)
    return {"jobs": len(spec.jobs), "skipped": skipped, "ran": len(tasks), "failed": failed, "summary": paths}


# ----------------------------------------------------------------------------------------------------------------
# summary


def summarize_jobs(spec: SweepSpec, out: Path) -> list[dict[str, Any]]:
    """Per configuration × sequence: jobs, finished, failed, and per figure mean, sample std (0 for one seed) and
    n over the finished seeds."""
    rows = []
    for c in spec.configurations:
        for s in spec.sequences:
            jobs = [j for j in spec.jobs if j.config == c and j.sequence == s]
            recs = [read_job(out / "jobs" / j.folder) or {} for j in jobs]
            ok = [r for r in recs if r.get("status") == "ok"]
            row: dict[str, Any] = {"configuration": c, "sequence": s, "jobs": len(jobs), "ok": len(ok),
                                   "failed": sum(r.get("status") == "failed" for r in recs),
                                   "missing": sum("status" not in r for r in recs)}
            for f in FIGURES:
                v = [r["figures"][f] for r in ok if f in (r.get("figures") or {})]
                if v:
                    mean = sum(v) / len(v)
                    std = math.sqrt(sum((x - mean) ** 2 for x in v) / (len(v) - 1)) if len(v) > 1 else 0.0
                    row[f] = {"mean": mean, "std": std, "n": len(v)}
            rows.append(row)
    return rows


def _fmt(v: float) -> str:
    return f"{v:.4g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.3e}"


def write_summary(spec: SweepSpec, out: Path) -> dict[str, str]:
    """``summary.csv``, ``summary.md`` and ``summary.png`` in ``out`` from the jobs' ``job.json`` files."""
    rows = summarize_jobs(spec, out)
    figs = [f for f in FIGURES if any(f in r for r in rows)]
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["configuration", "sequence", "jobs", "ok", "failed", "missing"] +
               [f"{f}_{s}" for f in figs for s in ("mean", "std", "n")])
    for r in rows:
        w.writerow([r["configuration"], r["sequence"], r["jobs"], r["ok"], r["failed"], r["missing"]] +
                   [x for f in figs for x in ((repr(r[f]["mean"]), repr(r[f]["std"]), r[f]["n"]) if f in r
                                              else ("", "", 0))])
    write_text_atomic(out / "summary.csv", buf.getvalue())

    failed = sum(r["failed"] for r in rows)
    lines = [f"# Sweep: {spec.path.name} ({spec.kind}, {len(spec.jobs)} jobs, seeds {', '.join(map(str, spec.seeds))})",
             "", "Mean ± sample standard deviation over the finished seeds (n in the ok column).", "",
             "| configuration | sequence | ok | failed | " + " | ".join(FIGURES[f] for f in figs) + " |",
             "|---|---|---:|---:|" + "---:|" * len(figs)]
    for r in rows:
        cells = [f"{_fmt(r[f]['mean'])} ± {_fmt(r[f]['std'])}" if f in r else "—" for f in figs]
        lines.append(f"| {r['configuration']} | {r['sequence']} | {r['ok']}/{r['jobs']} | {r['failed']} | " +
                     " | ".join(cells) + " |")
    if failed:
        lines += ["", "Failed jobs (rerun the sweep to retry them):", ""]
        for j in spec.jobs:
            rec = read_job(out / "jobs" / j.folder) or {}
            if rec.get("status") == "failed":
                lines.append(f"- `jobs/{j.folder}`: {rec.get('error', '').splitlines()[0] if rec.get('error') else ''}")
    write_text_atomic(out / "summary.md", "\n".join(lines) + "\n")
    _plot(rows, figs, out / "summary.png", spec)
    return {"csv": str(out / "summary.csv"), "md": str(out / "summary.md"), "png": str(out / "summary.png")}


def _plot(rows: list[dict[str, Any]], figs: list[str], path: Path, spec: SweepSpec) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    import numpy as np

    n = max(len(figs), 1)
    cols = min(n, 3)
    fig, axes = plt.subplots((n + cols - 1) // cols, cols, figsize=(4.2 * cols, 3.2 * ((n + cols - 1) // cols)),
                             dpi=100, squeeze=False)
    x = np.arange(len(spec.configurations))
    width = 0.8 / max(len(spec.sequences), 1)
    for ax, f in zip(axes.flat, figs):
        for k, s in enumerate(spec.sequences):
            sel = [next(r for r in rows if r["configuration"] == c and r["sequence"] == s) for c in spec.configurations]
            mean = [r[f]["mean"] if f in r else np.nan for r in sel]
            std = [r[f]["std"] if f in r else 0.0 for r in sel]
            ax.bar(x + (k - (len(spec.sequences) - 1) / 2) * width, mean, width, yerr=std, capsize=3, label=s)
        ax.set_title(FIGURES[f], fontsize=9)
        ax.set_xticks(x, spec.configurations, rotation=30, ha="right", fontsize=7)
    for ax in list(axes.flat)[len(figs):]:
        ax.axis("off")
    if figs and len(spec.sequences) > 1:
        axes.flat[0].legend(fontsize=7)
    if not figs:
        axes.flat[0].text(0.5, 0.5, "no finished job with figures", ha="center", va="center")
    fig.suptitle(f"{spec.path.name}: mean ± std over seeds", fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)

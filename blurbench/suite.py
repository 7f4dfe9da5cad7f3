"""Suites: the jobs of ``reports/suite.yaml`` that produce the leaderboard's results from data at hand, and the
run-to-run spread of the ``slam`` jobs (``blurbench report --suite FILE [--measure-spread N]``).

A top-floor module (ARCHITECTURE.md, Layers): running a job needs synthesis, the detector study, SLAM and the
evaluation harness, so it lives above all of them; :mod:`blurbench.evaluation.report` (leaderboard, baseline check)
only reads the results written here.

Suite file: ``{"jobs": [{"name": ..., "kind": ..., ["data_kind": ...], options...}, ...]}``. Job kinds
(:data:`JOB_KINDS`):

- ``eval`` — ``est``, ``gt`` and any :class:`~blurbench.evaluation.run.EvalConfig` option, or ``renders`` /
  ``gt_images`` (and ``keyframes``): ``blurbench eval`` into ``<work>/<name>``;
- ``synthesize`` — ``seq`` (+ ``seq_options`` for :func:`~blurbench.datasets.open_sequence`) and any
  :class:`~blurbench.synth.SynthConfig` option into ``<work>/<name>-data``, then the blurry frames are scored against
  the sharp ground truth (the "no deblurring" floor) into ``<work>/<name>``;
- ``rank`` — ``pairs`` (pair datasets), ``metrics`` (names), ``bootstrap`` (default 200): the detector study,
  written as ``ranking.csv`` and friends;
- ``slam`` — ``seq``, optional ``demo: {frames, blur, ...}`` and any :class:`~blurbench.slam.SlamConfig` option; its
  ``metrics.json`` is the result.

String options may use ``{shared}`` (the shared data folder) and ``{work}``; a job whose inputs are missing is
skipped with a warning (the baseline check then reports it). ``data_kind`` (``synthetic``, ``semi-synthetic``,
``real``) is recorded in the result's contract; ``slam`` jobs find theirs.
"""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import yaml

from .errors import ConfigError
from .io import write_json_atomic

log = logging.getLogger(__name__)

JOB_KINDS = ("eval", "synthesize", "rank", "slam")
INPUT_KEYS = ("est", "gt", "seq", "renders", "gt_images")
"""Options naming a job's inputs: the job is skipped when one of them (other than ``demo...``) does not exist."""


@dataclass
class Job:
    """One suite job: ``name`` (its result folder under the work folder), ``kind`` (:data:`JOB_KINDS`),
    ``data_kind`` (or None) and the remaining options, as written in the suite file."""

    name: str
    kind: str
    data_kind: str | None = None
    options: dict[str, Any] = field(default_factory=dict)


def load_suite(suite_path: str | Path) -> list[Job]:
    """The jobs of a suite file, checked: every job a mapping with a ``name`` and a known ``kind``."""
    path = Path(suite_path)
    try:
        spec = yaml.safe_load(path.read_text()) or {}
    except FileNotFoundError:
        raise ConfigError(f"suite file not found: {path}") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({e})") from None
    if not isinstance(spec, dict) or not isinstance(spec.get("jobs") or [], list):
        raise ConfigError(f"{path}: a suite is a mapping with a list 'jobs'")
    jobs = []
    for k, j in enumerate(spec.get("jobs") or [], start=1):
        if not isinstance(j, dict) or not j.get("name") or not j.get("kind"):
            raise ConfigError(f"{path}: job {k} needs a 'name' and a 'kind' ({', '.join(JOB_KINDS)}), got {j!r}")
        opts = dict(j)
        name, kind = str(opts.pop("name")), opts.pop("kind")
        if kind not in JOB_KINDS:
            raise ConfigError(f"{path}: job {name}: unknown kind {kind!r} (eval, synthesize, rank or slam)")
        jobs.append(Job(name, kind, opts.pop("data_kind", None), opts))
    return jobs


def default_shared_data(suite_path: str | Path) -> Path:
    """``{shared}`` when not given: ``../shared/data`` beside the checkout holding ``reports/suite.yaml``."""
    return Path(suite_path).resolve().parents[2] / "shared" / "data"


def _stamp(out: Path, data_kind: str | None, source: str) -> None:
    """Record the data kind and the source of the figures in ``out/metrics.json``'s contract."""
    mj = out / "metrics.json"
    m = json.loads(mj.read_text())
    m.setdefault("contract", {})
    if data_kind:
        m["contract"]["data_kind"] = data_kind
    m["contract"].setdefault("source", source)
    write_json_atomic(mj, m)


@dataclass
class _Context:
    work: Path
    progress: bool
    seed: int | None
    sub: Callable[[Any], Any]


def _run_eval(job: Job, out: Path, ctx: _Context) -> None:
    from .config import build_config
    from .evaluation.run import EvalConfig, evaluate, write_results

    opts = dict(job.options)
    args = {k: opts.pop(k, None) for k in ("est", "gt", "renders", "gt_images", "keyframes")}
    res = evaluate(args["est"], args["gt"], build_config(EvalConfig, opts), renders=args["renders"],
                   gt_images=args["gt_images"], keyframes=args["keyframes"])
    write_results(res, out)
    _stamp(out, job.data_kind, "external estimate")


def _run_synthesize(job: Job, out: Path, ctx: _Context) -> None:
    from .config import build_config
    from .datasets import open_sequence
    from .evaluation.run import EvalConfig, evaluate, write_results
    from .synth import SynthConfig, synthesize

    opts = dict(job.options)
    seq_opts = opts.pop("seq_options", {}) or {}
    seq = open_sequence(opts.pop("seq"), **seq_opts)
    syn = ctx.work / f"{job.name}-data"
    cfg = build_config(SynthConfig, opts)
    synthesize(seq, cfg, syn, resume=True, progress=ctx.progress)
    renders, gts = (syn / "blur", syn / "sharp") if cfg.pairs else (syn / "rgb", syn / "sharp")
    write_results(evaluate(None, None, EvalConfig(), renders=renders, gt_images=gts), out)
    _stamp(out, job.data_kind or ("synthetic" if seq.format == "demo" else "semi-synthetic"), "synthesis")


def _run_rank(job: Job, out: Path, ctx: _Context) -> None:
    from .metrics.rank import load_pairs, rank_metrics

    opts = dict(job.options)
    pairs = [p for src in opts.pop("pairs") for p in load_pairs(ctx.sub(src))]
    rank_metrics(pairs, out, metrics=opts.pop("metrics", None), n_boot=int(opts.pop("bootstrap", 200)),
                 cache=None, progress=ctx.progress)


def _run_slam(job: Job, out: Path, ctx: _Context) -> None:
    from .config import build_config
    from .slam import DemoInput, SlamConfig, open_slam_input, run_slam

    opts = dict(job.options)
    demo_opts = dict(opts.pop("demo", None) or {})
    if ctx.seed is not None:
        opts["seed"], demo_opts["seed"] = ctx.seed, ctx.seed
    demo = DemoInput(**demo_opts)
    spec_seq = opts.pop("seq")
    cfg = build_config(SlamConfig, opts)
    seq = open_slam_input(spec_seq, out, cfg.width, cfg.height, demo, progress=ctx.progress)
    if (out / "checkpoint.pt").exists() or (out / "metrics.json").exists():
        shutil.rmtree(out)
    run_slam(seq, cfg, out, progress=ctx.progress)


RUNNERS: dict[str, Callable[[Job, Path, _Context], None]] = {
    "eval": _run_eval, "synthesize": _run_synthesize, "rank": _run_rank, "slam": _run_slam}


def run_suite(suite_path: str | Path, work_dir: str | Path, shared_data: str | Path | None = None,
              progress: bool = True, seed: int | None = None, kinds: tuple[str, ...] | None = None) -> list[str]:
    """Run the jobs of a suite file (module docstring) into ``work_dir``; returns the result folders written.

    ``shared_data``: the folder for ``{shared}`` (default :func:`default_shared_data`). ``seed``: run the ``slam``
    jobs with this seed (SLAM and demo synthesis) instead of theirs; ``kinds``: only jobs of these kinds
    (:func:`measure_spread` reruns the ``slam`` jobs and the ``synthesize`` jobs they read).
    """
    jobs = load_suite(suite_path)
    shared = Path(shared_data) if shared_data else default_shared_data(suite_path)
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)

    def sub(v):
        return v.format(shared=shared, work=work) if isinstance(v, str) else v

    ctx = _Context(work, progress, seed, sub)
    done = []
    for job in jobs:
        if kinds is not None and job.kind not in kinds:
            continue
        job = Job(job.name, job.kind, job.data_kind, {k: sub(v) for k, v in job.options.items()})
        missing = [job.options[k] for k in INPUT_KEYS if k in job.options and
                   not str(job.options[k]).startswith("demo") and not Path(job.options[k]).exists()]
        if missing:
            log.warning("suite job %s skipped: missing %s", job.name, ", ".join(map(str, missing)))
            continue
        out = work / job.name
        RUNNERS[job.kind](job, out, ctx)
        done.append(str(out))
    return done


def measure_spread(suite_path: str | Path, work_dir: str | Path, seeds: int = 3,
                   shared_data: str | Path | None = None, progress: bool = True) -> dict[str, Any]:
    """Rerun the suite's ``slam`` jobs with seeds ``0 .. seeds-1`` (into ``work_dir/s<k>``, with the ``synthesize``
    jobs whose outputs they read) and return, per ``slam`` entry and tracked figure, ``{"mean", "spread" (sample
    std), "n", "values"}`` — the run-to-run spread the baseline's relative tolerances come from
    (:func:`blurbench.evaluation.report.make_baseline`). ``work_dir`` must not lie inside a folder the leaderboard
    collects (these runs are not entries)."""
    import numpy as np

    from .evaluation.report import TRACKED, collect, trackable

    if seeds < 2:
        raise ConfigError("measuring a spread needs at least 2 seeds")
    slam_names = {j.name for j in load_suite(suite_path) if j.kind == "slam"}
    per: dict[str, dict[str, list[float]]] = {}
    for k in range(seeds):
        run_suite(suite_path, Path(work_dir) / f"s{k}", shared_data, progress=progress, seed=k,
                  kinds=("synthesize", "slam"))
        for e in collect([Path(work_dir) / f"s{k}"]):
            if e.name not in slam_names:
                continue
            m = trackable(e.metrics)
            for fig in TRACKED:
                v = m.get(fig)
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    per.setdefault(e.name, {}).setdefault(fig, []).append(float(v))
    out: dict[str, Any] = {}
    for name, figs in per.items():
        out[name] = {fig: {"mean": float(np.mean(v)), "spread": float(np.std(v, ddof=1)), "n": len(v),
                           "values": v} for fig, v in figs.items() if len(v) >= 2}
    return out

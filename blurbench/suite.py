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

Jobs are independent, each in its own folder, except where a job reads another's output (an option naming
``{work}/<name>`` or ``{work}/<name>-data``): :func:`run_suite` runs them in waves, every job after the jobs it
reads, and the jobs of a wave on any executor (:mod:`blurbench.executor`; ``local`` by default, one after another).
A failed job is recorded and the others finish; :func:`run_suite` then raises one error naming every failure.
"""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import yaml

from .errors import BlurbenchError, ConfigError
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


@dataclass(frozen=True)
class Substitution:
    """``{shared}`` and ``{work}`` in string options, recursively in lists and mappings (picklable: suite jobs may
    run in worker processes)."""

    shared: Path
    work: Path

    def __call__(self, v: Any) -> Any:
        if isinstance(v, str):
            return v.format(shared=self.shared, work=self.work)
        if isinstance(v, list):
            return [self(x) for x in v]
        if isinstance(v, dict):
            return {k: self(x) for k, x in v.items()}
        return v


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
    cfg = build_config(EvalConfig, opts)
    res = evaluate(args["est"], args["gt"], cfg, renders=args["renders"], gt_images=args["gt_images"],
                   keyframes=args["keyframes"])
    write_results(res, out, plots=cfg.plots)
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


class SuiteJobsFailed(BlurbenchError):
    """Suite jobs failed (the others finished): ``failures`` maps each job name to its
    :class:`~blurbench.executor.TaskFailure`."""

    def __init__(self, failures: dict[str, Any]):
        self.failures = failures
        super().__init__(f"{len(failures)} suite job(s) failed (the others finished):\n  " + "\n  ".join(
            f"{name}: {f}" for name, f in failures.items()) + "\n  (-v prints their tracebacks)")


def run_job(job: Job, out: Path, ctx: _Context) -> str:
    """Run one suite job into ``out`` with its kind's runner (:data:`RUNNERS`); returns ``str(out)``. The task an
    executor runs: module-level, its arguments picklable."""
    RUNNERS[job.kind](job, Path(out), ctx)
    return str(out)


def job_dependencies(jobs: list[Job], work: Path) -> dict[str, set[str]]:
    """For each job, the names of the jobs whose output folders (``<work>/<name>``, ``<work>/<name>-data``) one of
    its options (after substitution) names."""
    outs = {j.name: (str(work / j.name), str(work / f"{j.name}-data")) for j in jobs}

    def strings(v: Any):
        if isinstance(v, str):
            yield v
        elif isinstance(v, (list, tuple)):
            for x in v:
                yield from strings(x)
        elif isinstance(v, dict):
            for x in v.values():
                yield from strings(x)

    deps: dict[str, set[str]] = {}
    for j in jobs:
        found = set()
        for v in strings(j.options):
            v = str(Path(v)) if v else v
            for other, paths in outs.items():
                if other != j.name and any(v == p or v.startswith(p + "/") for p in paths):
                    found.add(other)
        deps[j.name] = found
    return deps


DONE_MARKER = ".suite-job.json"
"""Written into a job's result folder when it finished: its content key (:func:`job_key`)."""


def job_key(job: Job, seed: int | None) -> str:
    """The content key of a suite job: SHA-256 of its kind, data kind, options (after substitution), the seed the
    suite runs it with and the blurbench version."""
    import hashlib

    from . import __version__

    blob = json.dumps({"name": job.name, "kind": job.kind, "data_kind": job.data_kind, "options": job.options,
                       "seed": seed, "version": __version__}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def _finished(out: Path, key: str) -> bool:
    try:
        return json.loads((out / DONE_MARKER).read_text()).get("key") == key
    except (OSError, ValueError, AttributeError):
        return False


def run_suite(suite_path: str | Path, work_dir: str | Path, shared_data: str | Path | None = None,
              progress: bool = True, seed: int | None = None, kinds: tuple[str, ...] | None = None,
              executor: str | Any | None = None, workers: int = 1, scheduler: str | None = None,
              resume: bool = False) -> list[str]:
    """Run the jobs of a suite file (module docstring) into ``work_dir``; returns the result folders written, in
    the suite's order.

    ``shared_data``: the folder for ``{shared}`` (default :func:`default_shared_data`). ``seed``: run the ``slam``
    jobs with this seed (SLAM and demo synthesis) instead of theirs; ``kinds``: only jobs of these kinds
    (:func:`measure_spread` reruns the ``slam`` jobs and the ``synthesize`` jobs they read). ``executor``,
    ``workers``, ``scheduler``: where the jobs of a wave run (:func:`blurbench.executor.run_tasks`; default one
    after another in this process). Raises :class:`SuiteJobsFailed` after the other jobs finished when jobs failed.
    ``resume``: skip a job whose folder holds the marker of a finished run with the same content key
    (:func:`job_key`) unless a job it reads ran again (a marked job of another key has its old outputs,
    ``<name>`` and ``<name>-data``, removed first); every finished job writes the marker.
    """
    from .executor import TaskFailure, open_executor, run_tasks

    jobs = load_suite(suite_path)
    shared = Path(shared_data) if shared_data else default_shared_data(suite_path)
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    sub = Substitution(shared, work)
    ctx = _Context(work, progress, seed, sub)
    jobs = [Job(j.name, j.kind, j.data_kind, sub(j.options)) for j in jobs if kinds is None or j.kind in kinds]
    deps = job_dependencies(jobs, work)
    order = {j.name: k for k, j in enumerate(jobs)}
    done: dict[str, str] = {}
    ran: set[str] = set()
    failures: dict[str, Any] = {}
    keys = {j.name: job_key(j, seed) for j in jobs}
    pending = list(jobs)
    with open_executor(executor, workers, scheduler) as ex:
        while pending:
            ready = [j for j in pending if not (deps[j.name] & {p.name for p in pending})]
            if not ready:
                raise ConfigError(f"{suite_path}: the jobs {', '.join(j.name for j in pending)} read each other's "
                                  "outputs (a cycle)")
            pending = [j for j in pending if j not in ready]
            tasks = {}
            for job in ready:
                if deps[job.name] & set(failures):
                    log.warning("suite job %s skipped: a job it reads failed (%s)", job.name,
                                ", ".join(sorted(deps[job.name] & set(failures))))
                    continue
                missing = [job.options[k] for k in INPUT_KEYS if k in job.options and
                           not str(job.options[k]).startswith("demo") and not Path(job.options[k]).exists()]
                if missing:
                    log.warning("suite job %s skipped: missing %s", job.name, ", ".join(map(str, missing)))
                    continue
                if resume and not (deps[job.name] & ran) and _finished(work / job.name, keys[job.name]):
                    log.info("suite job %s: finished before (same content key), skipped", job.name)
                    done[job.name] = str(work / job.name)
                    continue
                if resume and (work / job.name / DONE_MARKER).is_file():  # a finished run of other options
                    log.info("suite job %s: its options or inputs changed, its old outputs removed", job.name)
                    for old in (work / job.name, work / f"{job.name}-data"):
                        shutil.rmtree(old, ignore_errors=True)
                tasks[job.name] = (job, work / job.name, ctx)
            for name, res in run_tasks(run_job, tasks, executor=ex, progress=progress and len(tasks) > 1,
                                       desc="suite jobs", unit="job"):
                if isinstance(res, TaskFailure):
                    log.error("suite job %s failed: %s", name, res)
                    log.debug("%s", res.traceback)
                    failures[name] = res
                else:
                    done[name] = res
                    ran.add(name)
                    write_json_atomic(Path(res) / DONE_MARKER, {"key": keys[name], "job": name})
    if failures:
        raise SuiteJobsFailed(failures)
    return [done[n] for n in sorted(done, key=order.__getitem__)]


def measure_spread(suite_path: str | Path, work_dir: str | Path, seeds: int = 3,
                   shared_data: str | Path | None = None, progress: bool = True, executor: str | Any | None = None,
                   workers: int = 1, scheduler: str | None = None) -> dict[str, Any]:
    """Rerun the suite's ``slam`` jobs with seeds ``0 .. seeds-1`` (into ``work_dir/s<k>``, with the ``synthesize``
    jobs whose outputs they read) and return, per ``slam`` entry and tracked figure, ``{"mean", "spread" (sample
    std), "n", "values"}`` — the run-to-run spread the baseline's relative tolerances come from
    (:func:`blurbench.evaluation.report.make_baseline`). ``work_dir`` must not lie inside a folder the leaderboard
    collects (these runs are not entries). ``executor``, ``workers``, ``scheduler``: as :func:`run_suite` (one
    executor for every seed)."""
    import numpy as np

    from .evaluation.report import TRACKED, collect, trackable
    from .executor import open_executor

    if seeds < 2:
        raise ConfigError("measuring a spread needs at least 2 seeds")
    slam_names = {j.name for j in load_suite(suite_path) if j.kind == "slam"}
    per: dict[str, dict[str, list[float]]] = {}
    with open_executor(executor, workers, scheduler) as ex:
        for k in range(seeds):
            run_suite(suite_path, Path(work_dir) / f"s{k}", shared_data, progress=progress, seed=k,
                      kinds=("synthesize", "slam"), executor=ex)
    for k in range(seeds):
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

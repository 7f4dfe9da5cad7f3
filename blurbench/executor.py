"""Executors: one owner of "run many independent tasks" (``--executor local|processes|dask``).

:func:`run_tasks` calls ``fn(*args)`` for every ``(key, args)`` task and yields ``(key, result)`` as tasks finish,
in completion order. A task that raises (or whose worker dies) yields a :class:`TaskFailure` (exception type,
message, traceback text) in place of its result; it never stops the other tasks. The executors
(:data:`EXECUTORS`, chosen by name):

- ``local`` — every task in this process, one after another (nothing to pickle; the reference);
- ``processes`` — a pool of ``workers`` fresh ``spawn`` processes on this machine (standard library);
- ``dask`` — a ``distributed.Client``: on an existing cluster (``scheduler="tcp://HOST:8786"``, e.g. one
  dask-jobqueue started on a SLURM cluster) or, without a scheduler, on a ``LocalCluster`` of ``workers`` worker
  processes with one thread each, started here and closed at the end. Needs the optional ``blurbench[cluster]``
  extra (``dask[distributed]``), imported only when this executor is opened.

A worker process of ``processes`` or ``dask`` runs one task at a time with one intra-op thread (torch, OpenCV,
OpenMP / BLAS), so ``N`` workers on ``N`` cores do not oversubscribe them; ``local`` leaves the threads as they are.
``fn`` and the task arguments must be picklable for the process executors (module-level functions and plain data).

An executor opened once (:func:`open_executor`, a context manager) can run several batches (:meth:`Executor.run`),
so a pipeline of stages starts its cluster only once; :func:`run_tasks` accepts either a name or an open executor.
"""

from __future__ import annotations

import logging
import os
import sys
import time
import traceback
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from typing import Any, Callable, Hashable, Iterable, Iterator, Mapping

from .errors import ConfigError, MissingDependencyError
from .progress import progress_counter

log = logging.getLogger(__name__)

THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS",
              "VECLIB_MAXIMUM_THREADS", "OPENCV_FOR_THREADS_NUM")
"""Environment variables that bound the intra-op threads of the numerical libraries a task may load."""

CLUSTER_HINT = "pip install 'blurbench[cluster]'  (dask[distributed])"


@dataclass(frozen=True)
class TaskFailure:
    """What a failed task left: the exception's type and message, and the traceback as text (from the worker)."""

    key: Any
    type: str
    message: str
    traceback: str = ""

    def __str__(self) -> str:
        return f"{self.type}: {self.message}"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["key"] = str(self.key)
        return d


def limit_threads(threads: int = 1) -> None:
    """Bound this process's intra-op threads: the environment for libraries not loaded yet, and torch / OpenCV if
    they are (called in every worker process before each task)."""
    for k in THREAD_ENV:
        os.environ[k] = str(threads)
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    cv2 = sys.modules.get("cv2")
    if cv2 is not None and hasattr(cv2, "setNumThreads"):
        cv2.setNumThreads(threads)


def call_task(fn: Callable[..., Any], key: Any, args: tuple, threads: int | None) -> Any:
    """Run one task (in the worker): ``fn(*args)``, or the :class:`TaskFailure` of its exception."""
    if threads:
        limit_threads(threads)
    try:
        return fn(*args)
    except Exception as e:
        return TaskFailure(key, type(e).__name__, str(e), traceback.format_exc())
    finally:
        if threads:  # a task may have imported torch / OpenCV (with their default threads) on its way
            limit_threads(threads)


def _failure(key: Any, e: BaseException) -> TaskFailure:
    return TaskFailure(key, type(e).__name__, str(e), "".join(traceback.format_exception(e)))


class Executor:
    """Runs batches of tasks; subclasses say how. ``workers``: how many tasks run at once."""

    name = ""

    def __init__(self, workers: int = 1):
        if int(workers) < 1:
            raise ConfigError(f"--workers must be at least 1, got {workers}")
        self.workers = int(workers)

    def run(self, fn: Callable[..., Any], tasks: list[tuple[Hashable, tuple]]) -> Iterator[tuple[Hashable, Any]]:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name, "workers": self.workers}

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LocalExecutor(Executor):
    """Every task in this process, in order."""

    name = "local"

    def __init__(self, workers: int = 1):
        super().__init__(1)

    def run(self, fn, tasks):
        for key, args in tasks:
            yield key, call_task(fn, key, args, None)


def _pool_init(threads: int) -> None:
    limit_threads(threads)


class ProcessExecutor(Executor):
    """A ``spawn`` process pool of ``workers`` (``concurrent.futures``); one intra-op thread per worker."""

    name = "processes"

    def __init__(self, workers: int = 2):
        super().__init__(workers)
        self._pool = None

    def _get_pool(self):
        if self._pool is None:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_pool_init, initargs=(1,))
        return self._pool

    def run(self, fn, tasks):
        from concurrent.futures import as_completed

        pool = self._get_pool()
        futs = {pool.submit(call_task, fn, key, args, 1): key for key, args in tasks}
        try:
            for fut in as_completed(futs):
                key = futs[fut]
                try:
                    yield key, fut.result()
                except Exception as e:  # the worker died (BrokenProcessPool) or the result did not unpickle
                    yield key, _failure(key, e)
        finally:
            for f in futs:
                f.cancel()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


def _import_distributed():
    try:
        import distributed
    except ImportError as e:
        raise MissingDependencyError(f"the dask executor needs dask.distributed ({e}); {CLUSTER_HINT}") from None
    return distributed


class DaskExecutor(Executor):
    """A ``distributed.Client`` on ``scheduler`` (an existing cluster) or on a ``LocalCluster`` of ``workers``
    single-threaded worker processes that this executor starts and closes."""

    name = "dask"

    def __init__(self, workers: int = 2, scheduler: str | None = None):
        super().__init__(workers)
        distributed = _import_distributed()
        self.scheduler = scheduler
        self.cluster = None
        t0 = time.perf_counter()
        if scheduler:
            try:
                self.client = distributed.Client(scheduler, timeout=30)
            except (OSError, TimeoutError) as e:
                raise ConfigError(f"--scheduler {scheduler}: cannot reach the dask scheduler ({e})") from None
            info = self.client.scheduler_info()
            self.workers = max(sum(int(w.get("nthreads", 1)) for w in info.get("workers", {}).values()), 1)
        else:
            env = {k: "1" for k in THREAD_ENV}
            self.cluster = distributed.LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                                    host="127.0.0.1", dashboard_address=None, env=env,
                                                    silence_logs=logging.ERROR)
            self.client = distributed.Client(self.cluster)
        self.startup_s = time.perf_counter() - t0
        log.info("dask executor: %s (%d worker threads, %.1f s to start)", scheduler or "LocalCluster",
                 self.workers, self.startup_s)

    def run(self, fn, tasks):
        distributed = _import_distributed()
        futs = {}
        for n, (key, args) in enumerate(tasks):
            f = self.client.submit(call_task, fn, key, args, 1, pure=False, key=f"blurbench-task-{n}-{time.time_ns()}")
            futs[f] = key
        try:
            for fut in distributed.as_completed(list(futs)):
                key = futs[fut]
                try:
                    yield key, fut.result()
                except Exception as e:  # KilledWorker, a lost connection, a result that did not deserialise
                    yield key, _failure(key, e)
                fut.release()
        finally:
            for f in futs:
                if not f.done():
                    f.cancel()

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name, "workers": self.workers, "scheduler": self.scheduler or "LocalCluster"}

    def close(self) -> None:
        try:
            self.client.close()
        finally:
            if self.cluster is not None:
                self.cluster.close()
                self.cluster = None


EXECUTORS: dict[str, str] = {
    "local": "every task in this process, one after another",
    "processes": "a pool of --workers spawned processes on this machine",
    "dask": "dask.distributed: --scheduler ADDRESS, or a LocalCluster of --workers processes (blurbench[cluster])",
}
"""The executors by name, with a line each (the CLI's help)."""


def default_executor(workers: int, scheduler: str | None = None) -> str:
    """The executor when none is named: ``dask`` with a scheduler, ``processes`` for several workers, else
    ``local``."""
    if scheduler:
        return "dask"
    return "processes" if workers > 1 else "local"


def make_executor(name: str | None = None, workers: int = 1, scheduler: str | None = None) -> Executor:
    """Open the executor ``name`` (:data:`EXECUTORS`; None: :func:`default_executor`). Close it when done (or use
    :func:`open_executor`)."""
    name = name or default_executor(workers, scheduler)
    if name not in EXECUTORS:
        import difflib

        close = difflib.get_close_matches(str(name), EXECUTORS, n=1)
        raise ConfigError(f"unknown executor {name!r} ({', '.join(EXECUTORS)})" +
                          (f"; did you mean {close[0]!r}?" if close else ""))
    if scheduler and name != "dask":
        raise ConfigError(f"--scheduler applies to the dask executor only (got --executor {name})")
    if name == "local":
        if workers > 1:
            log.warning("executor local runs one task at a time; --workers %d ignored", workers)
        return LocalExecutor()
    if name == "processes":
        return ProcessExecutor(workers)
    return DaskExecutor(workers, scheduler)


@contextmanager
def open_executor(executor: str | Executor | None = None, workers: int = 1, scheduler: str | None = None):
    """An executor for a ``with`` block: an open :class:`Executor` is passed through (and left open), a name (or
    None) is opened here and closed at the end."""
    if isinstance(executor, Executor):
        yield executor
        return
    ex = make_executor(executor, workers, scheduler)
    try:
        yield ex
    finally:
        ex.close()


def run_tasks(fn: Callable[..., Any], tasks: Mapping[Hashable, tuple] | Iterable[tuple[Hashable, tuple]],
              executor: str | Executor | None = None, workers: int = 1, scheduler: str | None = None,
              progress: bool = True, desc: str = "tasks", unit: str = "task") -> Iterator[tuple[Hashable, Any]]:
    """Run ``fn(*args)`` for every ``(key, args)`` of ``tasks`` (a mapping ``key -> args`` or pairs) on
    ``executor`` and yield ``(key, result | TaskFailure)`` as they finish (module docstring). Keys must be unique.
    A progress bar counts finished tasks (failures in its postfix)."""
    items = list(tasks.items()) if isinstance(tasks, Mapping) else [(k, tuple(a)) for k, a in tasks]
    keys = [k for k, _ in items]
    if len(set(keys)) != len(keys):
        raise ConfigError(f"{desc}: task keys must be unique")
    if not items:
        return
    with open_executor(executor, workers, scheduler) as ex:
        bar = progress_counter(len(items), desc=desc, unit=unit, enabled=progress)
        failed = 0
        try:
            for key, res in ex.run(fn, items):
                if isinstance(res, TaskFailure):
                    failed += 1
                    log.debug("%s %s failed: %s\n%s", desc, key, res, res.traceback)
                    bar.set_postfix_str(f"{failed} failed")
                bar.update(1)
                yield key, res
        finally:
            bar.close()

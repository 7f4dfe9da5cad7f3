"""``blurbench score``: metrics over many images, in parallel, cached by content, failures recorded.

Each image is scored by every requested metric; a metric that fails on an image records its reason
(``MetricUndefined``, ``MetricUnavailable`` or any exception) in the ``errors`` column and never stops the
batch. Results are cached by (SHA-256 of the file bytes, metric, blurbench version) in a SQLite file under
the user cache (``~/.cache/blurbench/scores.sqlite``), so re-running on the same files is instant.

The images are scored on any executor (:mod:`blurbench.executor`: ``local``, ``processes``, ``dask``); the scores
come back to the calling process, which alone writes the cache. The cache is in SQLite's WAL mode with a busy
timeout, so several ``blurbench score`` processes may share one cache file at once.
"""

from __future__ import annotations

import hashlib
import json
import logging
import sqlite3
from pathlib import Path
from typing import Any, Iterable

from .. import __version__
from ..errors import ConfigError, DataMissingError
from ..io import IMAGE_EXTENSIONS, list_images, read_rgb

log = logging.getLogger(__name__)


def default_cache_path() -> Path:
    from ..paths import cache_dir

    return cache_dir() / "scores.sqlite"


def offline_panel() -> list[str]:
    """Every registered metric that runs offline on the CPU (the default panel)."""
    from .registry import list_metrics

    return [s.name for s in list_metrics() if s.family != "deep" and s.available()[0]]


CACHE_BUSY_TIMEOUT_S = 60.0
"""How long a cache write waits for another process's write to finish, seconds."""


class ScoreCache:
    """(file hash, metric, version) -> score or error, in SQLite. Written by the process that calls
    :func:`score_files` (the scores of every executor come back to it); WAL journal and a busy timeout, so several
    processes may read and write one cache file at once."""

    def __init__(self, path: Path | None):
        self.path = path
        self.db = None
        if path is not None:
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.db = sqlite3.connect(str(path), timeout=CACHE_BUSY_TIMEOUT_S)
            self.db.execute(f"PRAGMA busy_timeout = {int(CACHE_BUSY_TIMEOUT_S * 1000)}")
            self.db.execute("PRAGMA journal_mode = WAL")
            self.db.execute("CREATE TABLE IF NOT EXISTS scores (hash TEXT, metric TEXT, version TEXT, value REAL, "
                            "error TEXT, PRIMARY KEY (hash, metric, version))")
            self.db.commit()

    def get(self, h: str, metric: str) -> tuple[float | None, str | None] | None:
        if self.db is None:
            return None
        row = self.db.execute("SELECT value, error FROM scores WHERE hash=? AND metric=? AND version=?",
                              (h, metric, __version__)).fetchone()
        return None if row is None else (row[0], row[1])

    def put_many(self, rows: Iterable[tuple[str, str, float | None, str | None]]) -> None:
        if self.db is None:
            return
        with self.db:  # one transaction; waits up to the busy timeout for another writer
            self.db.executemany("INSERT OR REPLACE INTO scores VALUES (?, ?, ?, ?, ?)",
                                [(h, m, __version__, v, e) for h, m, v, e in rows])

    def close(self) -> None:
        if self.db is not None:
            self.db.close()
            self.db = None


def file_hash(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def score_one(path: str, metrics: list[str]) -> dict[str, tuple[float | None, str | None]]:
    """Score one image file with ``metrics``: ``{metric: (value, None) | (None, reason)}``."""
    from .registry import create_metric

    out: dict[str, tuple[float | None, str | None]] = {}
    try:
        img = read_rgb(path)
    except Exception as e:  # an unreadable image fails every metric, with the reason
        return {m: (None, f"{type(e).__name__}: {e}") for m in metrics}
    for m in metrics:
        try:
            out[m] = (create_metric(m)(img), None)
        except Exception as e:
            out[m] = (None, f"{type(e).__name__}: {e}")
    return out


def collect_images(inputs: list[str | Path]) -> list[Path]:
    """Image files from files, folders (not recursive) and sequences (any layout ``open_sequence`` reads)."""
    files: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS:
            files.append(p)
        elif p.is_dir() and any(q.suffix.lower() in IMAGE_EXTENSIONS for q in p.iterdir()):
            files.extend(list_images(p))
        else:
            from ..datasets import open_sequence

            seq = open_sequence(str(item))
            paths = [f.rgb_path for f in seq if f.rgb_path is not None]
            if not paths:
                raise ConfigError(f"{item}: the sequence's frames are not image files (score them as a folder)")
            files.extend(paths)
    if not files:
        raise DataMissingError(f"no images found in {', '.join(map(str, inputs))}")
    return files


def score_files(files: list[Path], metrics: list[str] | None = None, workers: int = 1, cache: Path | None = None,
                progress: bool = True, executor: str | Any | None = None, scheduler: str | None = None
                ) -> list[dict[str, Any]]:
    """Rows ``{"image": path, <metric>: value | None, ..., "errors": {metric: reason}}`` in input order.

    ``executor``: ``local``, ``processes``, ``dask`` or an open :class:`blurbench.executor.Executor` (default:
    ``processes`` for ``workers`` > 1, else ``local``); ``scheduler``: a dask scheduler address. The values do
    not depend on the executor (each image is scored by the same code in one process). A metric registered at run
    time (``register_metric`` in a script) exists in worker processes only when its module is imported there."""
    from ..executor import TaskFailure, run_tasks
    from .registry import resolve

    metrics = [resolve(m).name for m in (metrics or offline_panel())]
    store = ScoreCache(cache)
    hashes = [file_hash(f) for f in files]
    results: list[dict[str, tuple[float | None, str | None]]] = [{} for _ in files]
    todo: dict[int, list[str]] = {}
    for k, h in enumerate(hashes):
        for m in metrics:
            hit = store.get(h, m)
            if hit is None:
                todo.setdefault(k, []).append(m)
            else:
                results[k][m] = hit
    if len(todo) <= 1 and executor is None and not scheduler:
        executor = "local"  # one image: not worth starting workers
    try:
        tasks = {k: (str(files[k]), ms) for k, ms in todo.items()}
        for k, r in run_tasks(score_one, tasks, executor=executor, workers=workers, scheduler=scheduler,
                              progress=progress, desc="score", unit="image"):
            if isinstance(r, TaskFailure):  # the worker itself failed: every metric of the image, not cached
                results[k].update({m: (None, f"{r.type}: {r.message}") for m in todo[k]})
                continue
            results[k].update(r)
            store.put_many((hashes[k], m, v, e) for m, (v, e) in r.items())
    finally:
        store.close()
    rows = []
    for f, r in zip(files, results):
        row: dict[str, Any] = {"image": str(f)}
        errors = {}
        for m in metrics:
            v, e = r.get(m, (None, "not computed"))
            row[m] = v
            if e:
                errors[m] = e
        row["errors"] = json.dumps(errors) if errors else ""
        rows.append(row)
    return rows


def write_table(rows: list[dict[str, Any]], path: str | Path) -> Path:
    """CSV (``.csv``) or Parquet (``.parquet``, needs pyarrow or fastparquet), written atomically."""
    import pandas as pd

    from ..io import atomic_path

    path = Path(path)
    df = pd.DataFrame(rows)
    with atomic_path(path) as tmp:
        if path.suffix.lower() == ".parquet":
            try:
                df.to_parquet(tmp, index=False)
            except ImportError as e:
                raise ConfigError(f"Parquet output needs pyarrow or fastparquet ({e}); `pip install pyarrow` or "
                                  "write .csv") from None
        elif path.suffix.lower() == ".csv":
            df.to_csv(tmp, index=False)
        else:
            raise ConfigError(f"{path}: choose a .csv or .parquet output")
    return path


def summarise_failures(rows: list[dict[str, Any]]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for r in rows:
        if r["errors"]:
            for m in json.loads(r["errors"]):
                counts[m] = counts.get(m, 0) + 1
    return counts

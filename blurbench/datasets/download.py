"""Download, extract and verify the named sequences of :mod:`blurbench.datasets.catalog`.

Everything here uses the standard library (``urllib``, ``tarfile``, ``zipfile``, ``hashlib``) plus
``tqdm`` for progress bars.

- :func:`download_file` streams a URL to ``<dest>.part``, resumes an existing ``.part`` with an HTTP
  ``Range`` request, retries transient network errors (continuing where it stopped), checks the
  SHA-256 and only then renames the file to ``dest``. After a final network failure the ``.part`` is
  kept so the next call resumes it; after a checksum mismatch it is deleted.
- :func:`extract_archive` unpacks ``.tgz`` / ``.tar.gz`` / ``.tar`` (also ``.tar.bz2`` / ``.tar.xz``)
  and ``.zip`` into a hidden temporary folder beside the destination, refusing absolute member names,
  ``..`` components and links that leave the extraction folder (tar: :mod:`tarfile`'s ``data`` extraction
  filter, which also refuses device/FIFO members; zip: :mod:`zipfile`, symbolic links refused), and
  moves the sequence folder into place with :func:`os.replace`, so a half-extracted folder never
  appears under the final name.
- :func:`download_sequence` ties both together for a catalog entry and records the archive's SHA-256 in
  ``<data root>/<dataset>/<top folder>.sha256``.
- :func:`verify_sequence` checks the on-disk structure (file lists, frame counts, expected files)
  without decoding any image, with the layout check of the dataset family's module (the same file patterns
  its reader reads).
"""

from __future__ import annotations

import hashlib
import http.client
import logging
import os
import platform
import re
import shutil
import stat
import sys
import tarfile
import tempfile
import time
import urllib.error
import urllib.parse
import urllib.request
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import BinaryIO

from tqdm import tqdm

from .. import __version__
from ..errors import BlurbenchError, DataFormatError, DataMissingError, DownloadError
from ..io import write_text_atomic
from . import readers as _families  # noqa: F401  (registers every family's reader and layout check)
from .catalog import NamedSequence, fetch_command, resolve_data_root, sequence_dir
from .common import Check, count_entries
from .registry import READERS

log = logging.getLogger(__name__)

__all__ = ["download_file", "extract_archive", "download_sequence", "verify_sequence", "VerifyReport",
           "checksum_record_path", "DOWNLOADS_DIRNAME"]

DOWNLOADS_DIRNAME = ".downloads"
# HTTP statuses worth retrying; any other HTTP error fails at once.
TRANSIENT_HTTP_STATUS = frozenset({408, 425, 429, 500, 502, 503, 504})
# Delay before retry k (1-based) is RETRY_BACKOFF_S * 2**(k-1), capped at RETRY_BACKOFF_MAX_S.
RETRY_BACKOFF_S = 1.0
RETRY_BACKOFF_MAX_S = 30.0
# Top-level archive entries that are never part of a sequence (macOS resource forks, Finder files).
_IGNORED_TOP = frozenset({"__MACOSX", ".DS_Store"})
_COPY_BUFFER = 1 << 20
# Restarts from zero (server replies inconsistent in size or range) before a download gives up.
MAX_INCONSISTENT_RESTARTS = 2


# ----------------------------------------------------------------------------------------------------
# download_file
# ----------------------------------------------------------------------------------------------------

class _ShortRead(OSError):
    """The server closed the connection before sending the announced number of bytes (transient)."""


class _PartHash:
    """SHA-256 of the bytes of the ``.part`` file, kept up to date across resumed attempts."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.h = hashlib.sha256()
        self.n = 0

    def update(self, chunk: bytes) -> None:
        self.h.update(chunk)
        self.n += len(chunk)

    def sync(self, part: Path) -> None:
        """Re-hash ``part`` from disk when what was hashed differs from what is on disk."""
        size = part.stat().st_size if part.exists() else 0
        if size == self.n:
            return
        self.reset()
        if size:
            with open(part, "rb") as f:
                for chunk in iter(lambda: f.read(_COPY_BUFFER), b""):
                    self.update(chunk)

    def hexdigest(self) -> str:
        return self.h.hexdigest()


def _parse_content_range(value: str | None) -> tuple[int | None, int | None]:
    """``bytes START-END/TOTAL`` or ``bytes */TOTAL`` -> (start, total); unknown parts are ``None``."""
    if not value:
        return None, None
    m = re.fullmatch(r"\s*bytes\s+(?:(\d+)-(\d+)|\*)/(\d+|\*)\s*", value)
    if not m:
        return None, None
    start = int(m.group(1)) if m.group(1) is not None else None
    total = int(m.group(3)) if m.group(3) != "*" else None
    return start, total


def _fetch_once(url: str, part: Path, state: _PartHash, progress: bool, chunk_size: int, timeout_s: float,
                desc: str) -> bool:
    """One HTTP request. Returns ``True`` when ``part`` holds the whole file, ``False`` to start over at once
    (the part was unusable and has been deleted). Network problems propagate as ``OSError`` /
    ``http.client.HTTPException`` (retried by the caller); permanent ones raise :class:`DownloadError`."""
    offset = part.stat().st_size if part.exists() else 0
    headers = {"User-Agent": f"blurbench/{__version__}", "Accept-Encoding": "identity"}
    if offset:
        headers["Range"] = f"bytes={offset}-"
    req = urllib.request.Request(url, headers=headers)
    try:
        resp = urllib.request.urlopen(req, timeout=timeout_s)
    except urllib.error.HTTPError as e:
        content_range = e.headers.get("Content-Range") if e.headers is not None else None
        try:
            e.close()
        except Exception:  # noqa: BLE001 - closing an error body must not mask the error
            pass
        if e.code == 416 and offset:
            _, total = _parse_content_range(content_range)
            if total is None or total == offset:
                log.info("%s: the partial download %s is already complete (%d bytes)", url, part, offset)
                state.sync(part)
                return True
            log.warning("%s: %s has %d bytes but the file has %d; starting over", url, part, offset, total)
            part.unlink()
            state.reset()
            return False
        if e.code in TRANSIENT_HTTP_STATUS:
            raise
        raise DownloadError(f"{url}: HTTP {e.code} {e.reason}") from None

    with resp:
        status = getattr(resp, "status", None)
        if offset and status == 206:
            start, total = _parse_content_range(resp.headers.get("Content-Range"))
            if start != offset:
                log.warning("%s: asked for bytes from %d but the server sent them from %s; starting over",
                            url, offset, start)
                part.unlink()
                state.reset()
                return False
            mode = "ab"
            state.sync(part)
        else:
            if offset:
                log.info("%s: the server ignored the Range request (status %s); restarting from zero", url, status)
            offset = 0
            mode = "wb"
            state.reset()
            cl = resp.headers.get("Content-Length") if resp.headers else None
            total = int(cl) if cl and cl.strip().isdigit() else None
        try:
            f: BinaryIO = open(part, mode)
        except OSError as e:
            raise DownloadError(f"cannot write {part}: {e}") from e
        with f, tqdm(total=total, initial=offset, unit="B", unit_scale=True, unit_divisor=1024, desc=desc,
                     file=sys.stderr, disable=not progress, leave=True) as bar:
            while True:
                chunk = resp.read(chunk_size)
                if not chunk:
                    break
                try:
                    f.write(chunk)
                except OSError as e:
                    raise DownloadError(f"cannot write {part}: {e}") from e
                state.update(chunk)
                bar.update(len(chunk))
    if total is not None:
        size = part.stat().st_size
        if size < total:
            raise _ShortRead(f"connection closed after {size} of {total} bytes")
        if size > total:
            log.warning("%s: received %d bytes but %d were announced; starting over", url, size, total)
            part.unlink()
            state.reset()
            return False
    return True


def download_file(url: str, dest: Path, expected_sha256: str | None = None, progress: bool = True,
                  chunk_size: int = 1 << 20, timeout_s: float = 60, retries: int = 3) -> str:
    """Download ``url`` to ``dest`` and return the file's SHA-256 (lower-case hex).

    Streams into ``dest.with_suffix(dest.suffix + '.part')``. An existing ``.part`` is resumed with
    ``Range: bytes=N-``: a ``206`` reply is appended, a ``200`` reply (server ignores ranges) restarts from
    zero, a ``416`` reply means the part is already complete. Transient network errors (connection
    drops, timeouts, HTTP 408/425/429/5xx) are retried up to ``retries`` times, each retry resuming
    with a Range request; other HTTP errors raise :class:`DownloadError` at once. When the retries are
    exhausted :class:`DownloadError` is raised and the ``.part`` is kept, so a later call resumes it.

    The SHA-256 covers the whole file (including a resumed part). If ``expected_sha256`` is given and
    differs, the ``.part`` is deleted and :class:`DownloadError` names the URL and both hashes. On
    success the ``.part`` is renamed onto ``dest`` (atomic; an existing ``dest`` is replaced).
    """
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    part = dest.with_suffix(dest.suffix + ".part")
    state = _PartHash()
    failures = 0
    restarts = 0
    while True:
        try:
            if _fetch_once(url, part, state, progress, chunk_size, timeout_s, dest.name):
                break
            restarts += 1
            if restarts > MAX_INCONSISTENT_RESTARTS:
                raise DownloadError(f"{url}: the server's replies are inconsistent (size or range changed "
                                    "between requests); giving up")
        except (OSError, http.client.HTTPException) as e:
            failures += 1
            if failures > retries:
                raise DownloadError(f"{url}: download failed after {failures} attempt(s): {e}; the partial "
                                    f"file {part} is kept and the next download resumes it") from e
            delay = min(RETRY_BACKOFF_S * 2 ** (failures - 1), RETRY_BACKOFF_MAX_S)
            log.warning("%s: %s; retry %d of %d in %.1f s", url, e, failures, retries, delay)
            if delay > 0:
                time.sleep(delay)
    state.sync(part)
    actual = state.hexdigest()
    if expected_sha256 is not None and actual != expected_sha256.strip().lower():
        part.unlink(missing_ok=True)
        raise DownloadError(f"{url}: SHA-256 mismatch: expected {expected_sha256.strip().lower()}, got {actual} "
                            "(the download was deleted; try again, or report the changed file)")
    os.replace(part, dest)
    log.info("downloaded %s -> %s (sha256 %s)", url, dest, actual)
    return actual


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(_COPY_BUFFER), b""):
            h.update(chunk)
    return h.hexdigest()


# ----------------------------------------------------------------------------------------------------
# extract_archive
# ----------------------------------------------------------------------------------------------------

_TAR_SUFFIXES = (".tgz", ".tar.gz", ".tar", ".tar.bz2", ".tbz2", ".tar.xz", ".txz")


def _archive_kind(archive: Path) -> str:
    name = archive.name.lower()
    if name.endswith(".zip"):
        return "zip"
    if name.endswith(_TAR_SUFFIXES):
        return "tar"
    if zipfile.is_zipfile(archive):
        return "zip"
    if tarfile.is_tarfile(archive):
        return "tar"
    raise DataFormatError(archive, "not a tar or zip archive", expected="a .tgz, .tar.gz, .tar or .zip file")


def _member_parts(archive: Path, name: str) -> tuple[str, ...]:
    """Validated path components of an archive member (empty for the archive root itself)."""
    raw = name.replace("\\", "/")
    if raw.startswith("/") or re.match(r"^[A-Za-z]:", raw):
        raise DataFormatError(archive, f"member {name!r} has an absolute path; refusing to extract",
                              expected="relative member paths")
    parts = tuple(p for p in raw.split("/") if p not in ("", "."))
    if ".." in parts:
        raise DataFormatError(archive, f"member {name!r} contains '..' (path traversal); refusing to extract",
                              expected="member paths inside the archive folder")
    return parts


def _require_tar_filters() -> None:
    if not hasattr(tarfile, "data_filter"):
        raise BlurbenchError(f"extracting tar archives safely needs tarfile's extraction filters (Python >= 3.11.4); "
                             f"this is Python {platform.python_version()}: upgrade Python")


def _check_members(archive: Path, members: list[tuple[str, str | None, bool]]) -> None:
    """Before anything is written: every member name, and every link target (``(name, link target or None,
    is_symlink)``), is relative and free of ``..``. Symbolic-link targets are resolved against the link's
    folder, so without ``..`` and absolute targets no chain of links can leave the archive folder, whatever
    ``os.path.realpath`` (on which the extraction filter relies) makes of them: the filter of some Python releases
    could be bypassed through such chains (CVE-2025-4517). Links inside their own folder stay allowed."""
    for name, target, symlink in members:
        _member_parts(archive, name)
        if target is None:
            continue
        t = target.replace("\\", "/")
        if t.startswith("/") or re.match(r"^[A-Za-z]:", t) or ".." in t.split("/"):
            kind = "symbolic link" if symlink else "hard link"
            raise DataFormatError(archive, f"{kind} {name!r} -> {target!r} points outside its folder (absolute or "
                                  "'..' target); refusing to extract", expected="links inside the archive")


def _extract_tar(archive: Path, root: Path) -> None:
    """Extract with tarfile's ``data`` filter (refuses links that resolve outside ``root``, device files and FIFOs,
    and clears special mode bits) after :func:`_check_members` (the filter alone would strip a leading ``/``
    rather than refuse it)."""
    _require_tar_filters()
    try:
        tf = tarfile.open(archive, "r:*")
    except (tarfile.TarError, OSError) as e:
        raise DataFormatError(archive, f"cannot open tar archive: {e}", expected="a valid .tar/.tgz file") from e
    with tf:
        try:
            members = tf.getmembers()
            _check_members(archive, [(m.name, m.linkname if (m.issym() or m.islnk()) else None, m.issym())
                                     for m in members])
            tf.extractall(root, members=members, filter="data")
        except tarfile.FilterError as e:
            raise DataFormatError(archive, f"{e}; refusing to extract",
                                  expected="regular files, folders and links inside the archive") from None
        except (tarfile.TarError, EOFError, zlib.error) as e:
            raise DataFormatError(archive, f"corrupt or truncated tar archive: {e}",
                                  expected="a complete .tar/.tgz file") from e


def _extract_zip(archive: Path, root: Path) -> None:
    """Extract with :mod:`zipfile` after :func:`_check_members`; symbolic-link members are refused (zipfile
    would write them as small text files)."""
    try:
        zf = zipfile.ZipFile(archive)
    except (zipfile.BadZipFile, OSError) as e:
        raise DataFormatError(archive, f"cannot open zip archive: {e}", expected="a valid .zip file") from e
    with zf:
        try:
            infos = zf.infolist()
            _check_members(archive, [(i.filename, None, False) for i in infos])
            for i in infos:
                if stat.S_ISLNK(i.external_attr >> 16):
                    raise DataFormatError(archive, f"member {i.filename!r} is a symbolic link; refusing to extract",
                                          expected="regular files and folders (links in zip archives are not "
                                                   "supported)")
            zf.extractall(root, members=infos)
        except (zipfile.BadZipFile, EOFError, zlib.error) as e:
            raise DataFormatError(archive, f"corrupt or truncated zip archive: {e}",
                                  expected="a complete .zip file") from e


def _top_entries(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.name not in _IGNORED_TOP)


def extract_archive(archive: Path, dest_parent: Path, expected_folder: str, overwrite: bool = False) -> Path:
    """Extract ``archive`` so that ``dest_parent / expected_folder`` holds the sequence; return that path.

    ``expected_folder`` may have several components (``Replica/room0``); the unit moved into place is
    then its first component (``Replica``). The archive is first extracted into a hidden temporary folder
    inside ``dest_parent`` (same file system), then the top folder is renamed into place with
    :func:`os.replace`. Where the top folder is found in the extracted tree:

    1. a top-level folder named like the first component (the normal case);
    2. a single top-level folder of another name that contains it (an extra wrapper level);
    3. a single top-level folder of another name: it is taken as the top folder and renamed (when
       ``expected_folder`` has several components and that folder is named like the last one, it is
       taken as the sequence itself and the missing parents are created);
    4. no single top-level folder (files, or several entries, at the archive root): the archive's
       content is taken as the sequence folder itself.

    Every member name and link target is checked before anything is written (absolute paths and ``..``
    components are refused); tar archives are then extracted with :mod:`tarfile`'s ``data`` filter (which
    also refuses links resolving outside the extraction folder and device/FIFO members; Python >= 3.11.4),
    zip archives with :mod:`zipfile` (symbolic-link members refused). A refused archive raises
    :class:`DataFormatError` and nothing is left behind.

    An existing ``dest_parent / expected_folder`` is left untouched (a warning is logged and the archive is
    not even opened) unless ``overwrite`` is true; then only that folder is replaced (old copy moved
    aside, new one renamed in, old copy deleted). When the first component already exists but
    ``expected_folder`` inside it does not, only ``expected_folder`` is moved into it.
    """
    archive = Path(archive)
    dest_parent = Path(dest_parent)
    parts = _member_parts(archive, expected_folder)
    if not parts:
        raise ValueError(f"expected_folder must name a folder, got {expected_folder!r}")
    first, rest = parts[0], parts[1:]
    target = dest_parent.joinpath(*parts)
    if os.path.lexists(target) and not overwrite:
        log.warning("%s already exists; left untouched (not extracting %s; pass overwrite=True to replace it)",
                    target, archive.name)
        return target
    if not archive.is_file():
        raise DataMissingError(f"archive not found: {archive}")
    kind = _archive_kind(archive)
    dest_parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".extract-{first}-", dir=dest_parent))
    try:
        x = work / "x"
        x.mkdir()
        log.info("extracting %s into %s", archive, dest_parent)
        (_extract_zip if kind == "zip" else _extract_tar)(archive, x)

        top: Path | None = None
        leaf: Path | None = None
        entries = _top_entries(x)
        single = entries[0] if len(entries) == 1 and entries[0].is_dir() and not entries[0].is_symlink() else None
        if (x / first).is_dir() and not (x / first).is_symlink():
            top = x / first
        elif single is not None and (single / first).is_dir() and not (single / first).is_symlink():
            top = single / first
            log.info("%s: using %s/%s (extra wrapper folder)", archive.name, single.name, first)
        elif single is not None:
            if rest and single.name == parts[-1]:
                leaf = single
            else:
                top = single
            log.info("%s: its top-level folder %r is used as %r", archive.name, single.name,
                     parts[-1] if leaf is not None else first)
        else:
            if not entries:
                raise DataFormatError(archive, "the archive is empty", expected=f"a folder {expected_folder}")
            leaf = x
            log.info("%s has no single top-level folder; its content is used as %s", archive.name, expected_folder)
        if leaf is not None:
            if rest:
                top = work / "top"
                inner = top.joinpath(*rest)
                inner.parent.mkdir(parents=True, exist_ok=True)
                os.replace(leaf, inner)
            else:
                top = leaf
        assert top is not None
        src = top.joinpath(*rest)
        if not src.is_dir():
            found = ", ".join(p.name for p in _top_entries(top)) or "nothing"
            raise DataFormatError(archive, f"{'/'.join(rest)} not found in the archive's {first} folder "
                                  f"(found: {found})", expected=f"a folder {expected_folder}")

        final_top = dest_parent / first
        if not os.path.lexists(final_top):
            os.replace(top, final_top)
        else:
            if os.path.lexists(target):  # only when overwrite
                old = work / "old"
                os.replace(target, old)
                log.warning("replacing %s (overwrite=True)", target)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, target)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return target


# ----------------------------------------------------------------------------------------------------
# download_sequence
# ----------------------------------------------------------------------------------------------------

def checksum_record_path(entry: NamedSequence, data_root: str | Path | None = None) -> Path:
    """``<data root>/<dataset>/<folder>.sha256``; for a folder with several components (``Replica/room0``)
    the record sits beside the top folder (``Replica.sha256``), as the archive holds that whole folder."""
    first = PurePosixPath(entry.folder).parts[0]
    return resolve_data_root(data_root) / entry.dataset / f"{first}.sha256"


def _read_checksum_record(path: Path) -> str | None:
    try:
        tok = path.read_text(encoding="utf-8").split()
    except OSError:
        return None
    if tok and re.fullmatch(r"[0-9a-fA-F]{64}", tok[0]):
        return tok[0].lower()
    return None


def _archive_name(url: str, entry: NamedSequence) -> str:
    name = os.path.basename(urllib.parse.unquote(urllib.parse.urlsplit(url).path))
    if not name or name in (".", "..") or "." not in name:
        name = f"{PurePosixPath(entry.folder).parts[0]}.archive"  # format detected from the content
    return name


def _expand_7scenes(folder: Path, delete: bool) -> None:
    """7-Scenes scene archives hold one ``seq-XX.zip`` per sequence: extract those that are not yet
    folders (same safety rules); with ``delete`` remove each inner zip once its folder exists."""
    if not folder.is_dir():
        return
    for z in sorted(folder.glob("seq-*.zip")):
        if not (folder / z.stem).exists():
            extract_archive(z, folder, z.stem)
        if delete:
            z.unlink()


def download_sequence(entry: NamedSequence, data_root: str | Path | None = None, progress: bool = True,
                      keep_archive: bool = False, url_override: str | None = None, overwrite: bool = False) -> Path:
    """Download, verify and extract ``entry`` into ``<data root>/<dataset>/<folder>``; return that folder.

    - An entry without ``url`` (and no ``url_override``) raises :class:`DataMissingError` whose hint is
      ``entry.manual``.
    - Idempotent: when the folder exists and :func:`verify_sequence` passes, nothing is done. When it
      exists but fails verification it is left untouched (never overwrites user data) and a warning lists
      the failed checks, unless ``overwrite`` is true, in which case it is downloaded again and replaced.
    - The archive goes to ``<data root>/<dataset>/.downloads/<archive name>`` (resumable ``.part``); it is
      checked against ``entry.sha256`` when known, extracted with :func:`extract_archive`, its SHA-256 is
      written (atomically, ``sha256sum`` format) to :func:`checksum_record_path`, and it is deleted
      unless ``keep_archive``. An archive already kept there from an earlier run is reused (after
      re-checking ``entry.sha256`` when known).
    - 7-Scenes: the per-sequence ``seq-XX.zip`` files inside the scene archive are extracted too.
    - After extraction the folder is verified; failed checks are logged as warnings (the data stays).
    """
    url = url_override or entry.url
    if url is None:
        raise DataMissingError(f"{entry.name} ({entry.description}) cannot be downloaded automatically",
                               hint=entry.manual or fetch_command(entry, data_root))
    root = resolve_data_root(data_root)
    ds_dir = root / entry.dataset
    target = sequence_dir(entry, data_root)
    if target.exists():
        if entry.fmt == "7scenes":
            _expand_7scenes(target, delete=False)  # the user's folder: extract missing seq-XX, delete nothing
        report = verify_sequence(entry, data_root)
        if report.ok:
            log.info("%s is already in %s and verified; nothing to do", entry.name, target)
            return target
        if not overwrite:
            log.warning("%s exists but fails verification; left untouched (delete it or pass overwrite=True to "
                        "download it again):\n%s", target, report.summary())
            return target

    dl_dir = ds_dir / DOWNLOADS_DIRNAME
    archive = dl_dir / _archive_name(url, entry)
    sha: str | None = None
    if archive.is_file():
        sha = _sha256_file(archive)
        if entry.sha256 and sha != entry.sha256.lower():
            log.warning("kept archive %s has SHA-256 %s, expected %s; downloading it again", archive, sha,
                        entry.sha256.lower())
            archive.unlink()
            sha = None
        else:
            log.info("reusing the archive %s kept from an earlier download", archive)
    if sha is None:
        log.info("downloading %s from %s", entry.name, url)
        sha = download_file(url, archive, expected_sha256=entry.sha256, progress=progress)

    extract_archive(archive, ds_dir, entry.folder, overwrite=overwrite)
    if entry.fmt == "7scenes":
        _expand_7scenes(target, delete=True)
    write_text_atomic(checksum_record_path(entry, data_root), f"{sha}  {archive.name}\n")
    if not keep_archive:
        archive.unlink(missing_ok=True)
        try:
            dl_dir.rmdir()
        except OSError:
            pass
    report = verify_sequence(entry, data_root)
    if report.ok:
        log.info("%s is ready in %s", entry.name, target)
    else:
        log.warning("%s was extracted but fails verification:\n%s", entry.name, report.summary())
    return target


# ----------------------------------------------------------------------------------------------------
# verify_sequence
# ----------------------------------------------------------------------------------------------------

@dataclass
class VerifyReport:
    """Result of :func:`verify_sequence`: ``checks`` holds ``(name, passed, detail)``; ``ok`` is true when
    every check passed."""

    ok: bool
    path: Path
    checks: list[Check] = field(default_factory=list)
    name: str = ""

    @property
    def failed(self) -> list[Check]:
        return [c for c in self.checks if not c[1]]

    def summary(self) -> str:
        head = f"{self.name or self.path.name}: {'OK' if self.ok else 'FAILED'} ({self.path})"
        lines = [head] + [f"  [{'ok' if passed else 'FAIL'}] {name}: {detail}" for name, passed, detail in self.checks]
        return "\n".join(lines)


def verify_sequence(entry: NamedSequence, data_root: str | Path | None = None) -> VerifyReport:
    """Check that ``entry`` is complete on disk, without reading image pixels.

    Missing folder: one failed ``folder`` check whose detail is :func:`fetch_command`. Otherwise the layout
    check of the entry's format, registered with its reader (``ReaderSpec.verify``: each dataset family's module
    checks the files its reader reads, e.g. :func:`~blurbench.datasets.tum.verify_tum`,
    :func:`~blurbench.datasets.sevenscenes.verify_7scenes`), given ``entry.rgb_frames`` as the expected number of
    colour frames; a format without one gets a non-empty-folder check. Always: the ``.sha256`` record written by
    :func:`download_sequence` (informational; it fails only if ``entry.sha256`` is known and the record
    differs).
    """
    path = sequence_dir(entry, data_root)
    if not path.is_dir():
        return VerifyReport(False, path, [("folder", False, fetch_command(entry, data_root))], entry.name)
    checks: list[Check] = [("folder", True, str(path))]
    spec = READERS.get(entry.fmt)
    try:
        if spec is not None and spec.verify is not None:
            checks += spec.verify(path, rgb_frames=entry.rgb_frames)
        else:
            n = count_entries(path, lambda n: not n.startswith("."))
            checks.append(("content", n > 0, f"{n} entries (no structural checks for format {entry.fmt!r})"))
    except (OSError, BlurbenchError) as e:
        checks.append(("structure", False, f"{type(e).__name__}: {e}"))

    rec_path = checksum_record_path(entry, data_root)
    recorded = _read_checksum_record(rec_path) if rec_path.is_file() else None
    if recorded is None:
        checks.append(("checksum record", True, f"none ({rec_path.name} absent: not downloaded by blurbench)"
                       if not rec_path.is_file() else f"{rec_path.name} unreadable (informational)"))
    elif entry.sha256 and recorded != entry.sha256.lower():
        checks.append(("checksum record", False, f"{rec_path.name} records {recorded}, the catalog expects "
                       f"{entry.sha256.lower()}"))
    else:
        checks.append(("checksum record", True, f"archive sha256 {recorded} ({rec_path.name})"))
    return VerifyReport(all(c[1] for c in checks), path, checks, entry.name)

"""Native CPU kernels, compiled on first use with torch's C++ extension mechanism and cached.

``load()`` returns the compiled module or ``None`` (with one warning saying why: no compiler, a failed build,
or ``BLURBENCH_NATIVE=0``); every caller keeps a pure-torch path beside the native one and tests compare
the two. Build flags are portable (``-O3 -fopenmp``; no ``-march=native``, no ``-ffast-math``). The build
directory is ``$BLURBENCH_CACHE/torch_extensions`` (default ``~/.cache/blurbench/torch_extensions``).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import logging
import os
import shutil
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

SOURCES = ("splat.cpp",)
KERNEL_VERSION = 2  # bump when a kernel's signature changes
RASTER_SOURCES = ("raster.cpp", "raster_tiles.inc")  # the .inc is #included by raster.cpp (digest only)
RASTER_KERNEL_VERSION = 2  # bump when raster.cpp's signature changes
# no FMA contraction: the same rounding as torch (only the tile loops fuse, explicitly: raster_tiles.inc)
RASTER_CFLAGS = ("-O3", "-fopenmp", "-ffp-contract=off")


def _torch_tag() -> str:
    import torch

    return "".join(c if c.isalnum() else "_" for c in torch.__version__)


def _name() -> str:
    """Extension name: kernel version and torch version (a build against another torch is not reused)."""
    return f"blurbench_native_v{KERNEL_VERSION}_torch{_torch_tag()}"


def source_digest(sources: tuple[str, ...], cflags: tuple[str, ...] = ()) -> str:
    """First 12 hex digits of the SHA-256 of the sources' bytes and the flags: part of the extension's name
    and build folder, so an edited source (or other flags) never loads a stale cached build."""
    h = hashlib.sha256()
    here = Path(__file__).parent
    for s in sources:
        h.update(s.encode() + b"\0" + (here / s).read_bytes() + b"\0")
    h.update(" ".join(cflags).encode())
    return h.hexdigest()[:12]


def _raster_name() -> str:
    return (f"blurbench_raster_v{RASTER_KERNEL_VERSION}_{source_digest(RASTER_SOURCES, RASTER_CFLAGS)}"
            f"_torch{_torch_tag()}")


def build_dir() -> Path:
    from ..paths import cache_dir

    return cache_dir() / "torch_extensions"


def _build(name: str, sources: tuple[str, ...], out: Path, what: str, cflags=("-O3", "-fopenmp")) -> Any | None:
    """Build (or load the cached build of) one extension; None with one warning when that fails."""
    if os.environ.get("BLURBENCH_NATIVE", "1") == "0":
        log.info("native kernels disabled by BLURBENCH_NATIVE=0; using the torch path")
        return None
    cxx = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")
    if cxx is None:
        log.warning("no C++ compiler found (c++/g++); %s unavailable, using the torch path", what)
        return None
    try:
        from torch.utils.cpp_extension import load as cpp_load

        here = Path(__file__).parent
        out.mkdir(parents=True, exist_ok=True)
        with _ninja_on_path():
            return cpp_load(name=name, sources=[str(here / s) for s in sources], build_directory=str(out),
                            extra_cflags=list(cflags), extra_ldflags=["-fopenmp"], verbose=False)
    except Exception as e:  # a failed build must never stop the program: the torch path is exact
        log.warning("%s could not be built (%s: %s); using the torch path", what, type(e).__name__,
                    str(e).splitlines()[0] if str(e) else "")
        return None


@functools.cache
def load() -> Any | None:
    """The compiled extension, or None when it cannot be had (a warning says why, once)."""
    return _build(_name(), SOURCES, build_dir(), "native kernels")


@functools.cache
def load_raster() -> Any | None:
    """The compiled Gaussian rasteriser kernel (``raster.cpp``: projection and compositing, forward and
    backward), or None when it cannot be had (a warning says why, once; ``BLURBENCH_NATIVE=0`` disables it
    too). Its name and build folder carry a digest of the sources and flags (:func:`source_digest`), so a
    changed ``raster.cpp`` or ``raster_tiles.inc`` is always rebuilt rather than a stale cached module loaded.

    The compositing tile loops are compiled for three instruction sets (baseline, AVX2 + FMA, AVX-512 + FMA)
    and the best one the CPU supports runs; ``BLURBENCH_RASTER_ISA=baseline|avx2|avx512|auto`` overrides that
    (an unsupported or unknown name raises ``ValueError``). ``mod.tile_isa()`` says which one runs."""
    name = _raster_name()
    compiled = tuple(s for s in RASTER_SOURCES if s.endswith(".cpp"))  # the .inc is #included, not compiled
    mod = _build(name, compiled, build_dir() / "raster" / name, "native raster kernel", RASTER_CFLAGS)
    isa = os.environ.get("BLURBENCH_RASTER_ISA")
    if mod is not None and isa:
        try:
            mod.set_tile_isa(isa)
        except RuntimeError as e:
            raise ValueError(f"BLURBENCH_RASTER_ISA={isa!r}: {str(e).splitlines()[0]} (supported here: "
                             f"{', '.join(['auto'] + list(mod.supported_tile_isas()))})") from None
    return mod


@contextlib.contextmanager
def _ninja_on_path():
    """torch builds with ``ninja`` from PATH; the PyPI ``ninja`` package (a dependency) keeps it in its own
    folder, which is put on PATH for the duration of the build only."""
    if shutil.which("ninja") is not None:
        yield
        return
    try:
        import ninja
    except ImportError:
        yield
        return
    old = os.environ.get("PATH", "")
    os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + old
    try:
        yield
    finally:
        os.environ["PATH"] = old


def capabilities() -> dict[str, bool]:
    """Which native kernels are available (builds them if needed)."""
    return {"zbuffer_splat": load() is not None}

"""Native CPU kernels: built at install time by ``setup.py`` (next to this file, one shared library per kernel),
compiled on first use with torch's C++ extension mechanism only as a fallback, and always optional.

:func:`load` / :func:`load_raster` return the compiled module or ``None`` (with one warning saying why: no
compiler, a failed build, or ``BLURBENCH_NATIVE=0``); every caller keeps a pure-torch path beside the native one
and tests compare the two. Which build runs is said by :func:`kernel_status` / :func:`describe` (``blurbench bench
raster`` and ``blurbench slam`` print it).

Where a kernel comes from, in order:

1. **prebuilt**: ``blurbench/native/<name><EXT_SUFFIX>``, written by ``pip install`` (``setup.py`` builds every
   entry of :data:`KERNELS`). ``<name>`` (:func:`module_name`) carries the kernel version, a digest of its sources
   and flags and the torch version, so a library built from other sources or against another torch is never
   loaded: it simply has another name.
2. **compiled at first use** into ``$BLURBENCH_CACHE/torch_extensions`` (default ``~/.cache/blurbench/...``) when
   no matching prebuilt library exists (sources edited after install, a torch upgraded since, an install with
   ``BLURBENCH_BUILD_NATIVE=0``). ``BLURBENCH_NATIVE=jit`` forces this path.
3. **the torch path** when neither can be had.

Build flags are portable (``-O3 -fopenmp``; no ``-march=native``, no ``-ffast-math``); the rasteriser picks its
tile-loop instruction set at run time.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.util
import logging
import os
import shutil
import sysconfig
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

HERE = Path(__file__).parent


@dataclass(frozen=True)
class Kernel:
    """One native extension: what it is called, what it is built from, and how."""

    key: str  # "splat" | "raster" | "track" | "ssim"
    what: str  # for messages
    version: int  # bump when a kernel's signature changes
    sources: tuple[str, ...]  # compiled translation units, relative to this folder
    digest_sources: tuple[str, ...]  # everything whose bytes the build depends on (#included files too)
    cflags: tuple[str, ...]


KERNELS: dict[str, Kernel] = {
    "splat": Kernel("splat", "native kernels (z-buffer splatting)", 2, ("splat.cpp",), ("splat.cpp",),
                    ("-O3", "-fopenmp")),
    # no FMA contraction: the same rounding as torch (only the tile loops fuse, explicitly: raster_tiles.inc)
    "raster": Kernel("raster", "native raster kernel", 2, ("raster.cpp",), ("raster.cpp", "raster_tiles.inc"),
                     ("-O3", "-fopenmp", "-ffp-contract=off")),
    # dense RGB-D tracking's per-iteration work (blurbench.slam.tracking); no FMA contraction, as raster
    "track": Kernel("track", "native tracking kernel", 1, ("track.cpp",), ("track.cpp",),
                    ("-O3", "-ffp-contract=off")),
    # the mapping loss's mean SSIM and its gradient (blurbench.ssim)
    "ssim": Kernel("ssim", "native SSIM kernel", 1, ("ssim.cpp",), ("ssim.cpp",),
                   ("-O3", "-fopenmp", "-ffp-contract=off")),
}
LDFLAGS = ("-fopenmp",)


def _torch_tag() -> str:
    import torch

    return "".join(c if c.isalnum() else "_" for c in torch.__version__)


def source_digest(sources: tuple[str, ...], cflags: tuple[str, ...] = ()) -> str:
    """First 12 hex digits of the SHA-256 of the sources' bytes and the flags: part of the extension's name
    and build folder, so an edited source (or other flags) never loads a stale build."""
    h = hashlib.sha256()
    for s in sources:
        h.update(s.encode() + b"\0" + (HERE / s).read_bytes() + b"\0")
    h.update(" ".join(cflags).encode())
    return h.hexdigest()[:12]


def module_name(kernel: Kernel) -> str:
    """The extension's module name: kernel, version, source digest, torch version."""
    return (f"blurbench_{kernel.key}_v{kernel.version}_{source_digest(kernel.digest_sources, kernel.cflags)}"
            f"_torch{_torch_tag()}")


def prebuilt_path(kernel: Kernel) -> Path:
    """Where ``setup.py`` puts the kernel's shared library (it may not exist)."""
    return HERE / (module_name(kernel) + sysconfig.get_config_var("EXT_SUFFIX"))


def build_dir() -> Path:
    from ..paths import cache_dir

    return cache_dir() / "torch_extensions"


_STATUS: dict[str, str] = {}  # kernel key -> how it was obtained (filled by _load)


def _import_prebuilt(kernel: Kernel) -> Any | None:
    path = prebuilt_path(kernel)
    if not path.is_file():
        return None
    import torch  # noqa: F401  (the library links libtorch: torch must be loaded first)

    name = f"{__name__}.{module_name(kernel)}"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _jit_build(kernel: Kernel, out: Path) -> Any | None:
    """Compile (or load the cached compilation of) one extension; None with one warning when that fails."""
    cxx = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")
    if cxx is None:
        log.warning("no C++ compiler found (c++/g++); %s unavailable, using the torch path", kernel.what)
        _STATUS[kernel.key] = "unavailable: no C++ compiler (torch path)"
        return None
    try:
        from torch.utils.cpp_extension import load as cpp_load

        out.mkdir(parents=True, exist_ok=True)
        log.warning("%s: no prebuilt library for these sources and this torch (%s); compiling it now, once "
                    "(reinstall blurbench to build it at install time)", kernel.what, prebuilt_path(kernel).name)
        with _ninja_on_path():
            mod = cpp_load(name=module_name(kernel), sources=[str(HERE / s) for s in kernel.sources],
                           build_directory=str(out), extra_cflags=list(kernel.cflags), extra_ldflags=list(LDFLAGS),
                           verbose=False)
        _STATUS[kernel.key] = f"compiled at first use ({out})"
        return mod
    except Exception as e:  # a failed build must never stop the program: the torch path is exact
        first = str(e).splitlines()[0] if str(e) else ""
        log.warning("%s could not be built (%s: %s); using the torch path", kernel.what, type(e).__name__, first)
        _STATUS[kernel.key] = f"unavailable: build failed ({type(e).__name__}: {first}) (torch path)"
        return None


def _load(kernel: Kernel) -> Any | None:
    mode = os.environ.get("BLURBENCH_NATIVE", "1")
    if mode == "0":
        log.info("native kernels disabled by BLURBENCH_NATIVE=0; using the torch path")
        _STATUS[kernel.key] = "disabled by BLURBENCH_NATIVE=0 (torch path)"
        return None
    if mode != "jit":
        try:
            mod = _import_prebuilt(kernel)
        except Exception as e:  # a broken prebuilt library (e.g. a missing system library): say so, compile
            log.warning("%s: the prebuilt %s could not be loaded (%s: %s); compiling instead", kernel.what,
                        prebuilt_path(kernel).name, type(e).__name__, str(e).splitlines()[0] if str(e) else "")
            mod = None
        if mod is not None:
            _STATUS[kernel.key] = f"prebuilt at install ({prebuilt_path(kernel).name})"
            return mod
    out = build_dir() if kernel.key == "splat" else build_dir() / kernel.key / module_name(kernel)
    return _jit_build(kernel, out)


@functools.cache
def load() -> Any | None:
    """The compiled z-buffer splatting extension (``splat.cpp``), or None when it cannot be had (a warning says
    why, once)."""
    return _load(KERNELS["splat"])


@functools.cache
def load_raster() -> Any | None:
    """The compiled Gaussian rasteriser kernel (``raster.cpp``: projection and compositing, forward and
    backward), or None when it cannot be had (a warning says why, once; ``BLURBENCH_NATIVE=0`` disables it
    too).

    The compositing tile loops are compiled for three instruction sets (baseline, AVX2 + FMA, AVX-512 + FMA)
    and the best one the CPU supports runs; ``BLURBENCH_RASTER_ISA=baseline|avx2|avx512|auto`` overrides that
    (an unsupported or unknown name raises ``ValueError``). ``mod.tile_isa()`` says which one runs."""
    mod = _load(KERNELS["raster"])
    isa = os.environ.get("BLURBENCH_RASTER_ISA")
    if mod is not None and isa:
        try:
            mod.set_tile_isa(isa)
        except RuntimeError as e:
            raise ValueError(f"BLURBENCH_RASTER_ISA={isa!r}: {str(e).splitlines()[0]} (supported here: "
                             f"{', '.join(['auto'] + list(mod.supported_tile_isas()))})") from None
    return mod


@functools.cache
def load_track() -> Any | None:
    """The compiled tracking kernel (``track.cpp``: warp and residuals, medians, robust cost, normal equations of
    one pyramid level), or None when it cannot be had (a warning says why, once; ``BLURBENCH_NATIVE=0``
    disables it too)."""
    return _load(KERNELS["track"])


@functools.cache
def load_ssim() -> Any | None:
    """The compiled SSIM kernel (``ssim.cpp``: the mean SSIM of :func:`blurbench.ssim.ssim_torch` and its
    gradient), or None when it cannot be had (a warning says why, once; ``BLURBENCH_NATIVE=0`` disables it too)."""
    return _load(KERNELS["ssim"])


def kernel_status() -> dict[str, str]:
    """How each native kernel is served here: ``prebuilt at install (...)``, ``compiled at first use (...)``,
    ``disabled ...`` or ``unavailable: ... (torch path)``. Loads the kernels if they are not loaded yet."""
    load()
    raster = load_raster()
    load_track()
    load_ssim()
    status = {k: _STATUS[k] for k in KERNELS if k in _STATUS}  # in KERNELS' order, whichever loaded first
    if raster is not None:
        status["raster"] += f", tile loops {raster.tile_isa()}"
    return status


def describe() -> str:
    """One line for a command's log: which native kernels run and where they came from."""
    return "native kernels: " + "; ".join(f"{k} {v}" for k, v in kernel_status().items())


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

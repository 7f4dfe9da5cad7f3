"""Builds blurbench's native C++ kernels at install time (the rest of the metadata is in ``pyproject.toml``).

The kernels (``blurbench/native``: z-buffer splatting, the Gaussian rasteriser, tracking, SSIM) are torch C++
extensions, so they are compiled against the torch of the environment blurbench is installed into. Install torch
first and install blurbench without build isolation::

    pip install torch==2.13.0 && pip install --no-build-isolation -e .

A failed compilation fails the install, loudly (a missing compiler or missing Python headers is said there, not
discovered later as a 30x slower run). ``BLURBENCH_BUILD_NATIVE=0`` skips the kernels: they are then compiled at
first use, or the torch path runs. Built libraries are kept in ``$BLURBENCH_CACHE/prebuilt-<compiler>`` (default
``~/.cache/blurbench``) under their content-addressed names (kernel version, digest of sources and flags, torch
version, Python ABI): a reinstall of the same sources with the same compiler and torch copies them instead of
compiling again.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

from setuptools import setup

ROOT = Path(__file__).resolve().parent


def _standalone(name: str, rel: str):
    """Load one of blurbench's import-free modules from the source tree (the package is not installed yet)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / rel)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look the module up while the class body runs
    spec.loader.exec_module(mod)
    return mod


def _compiler_tag() -> str:
    cxx = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++") or "c++"
    try:
        version = subprocess.run([cxx, "--version"], capture_output=True, text=True, timeout=30).stdout
    except OSError:
        version = cxx
    return hashlib.sha256(f"{cxx}\0{version}".encode()).hexdigest()[:10]


def native_extensions():
    if os.environ.get("BLURBENCH_BUILD_NATIVE", "1") == "0":
        print("blurbench: BLURBENCH_BUILD_NATIVE=0, native kernels not built (compiled at first use instead)",
              file=sys.stderr)
        return [], {}
    try:
        from torch.utils.cpp_extension import BuildExtension, CppExtension
    except ImportError:
        sys.exit(
            "blurbench: its native C++ kernels are built at install time against the installed torch, and torch "
            "cannot be imported in this build environment.\n"
            "  Install torch first, then blurbench without build isolation:\n"
            "    pip install torch==2.13.0 && pip install --no-build-isolation <path or name of blurbench>\n"
            "  (./run.sh setup does this), or skip the kernels with BLURBENCH_BUILD_NATIVE=0 (they are then "
            "compiled at first use, or the slower torch path runs).")
    native = _standalone("_blurbench_native_for_setup", "blurbench/native/__init__.py")
    paths = _standalone("_blurbench_paths_for_setup", "blurbench/paths.py")
    exts = [CppExtension(f"blurbench.native.{native.module_name(k)}",
                         [f"blurbench/native/{s}" for s in k.sources],
                         extra_compile_args=list(k.cflags), extra_link_args=list(native.LDFLAGS))
            for k in native.KERNELS.values()]
    cache = paths.cache_dir() / f"prebuilt-{_compiler_tag()}"

    class CachedBuildExtension(BuildExtension):
        """torch's BuildExtension, with a content-addressed copy of every library it builds."""

        def build_extension(self, ext):
            target = Path(self.get_ext_fullpath(ext.name))
            cached = cache / target.name
            if cached.is_file():
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(cached, target)
                print(f"blurbench: {target.name} taken from the build cache {cache}", file=sys.stderr)
                return
            print(f"blurbench: compiling {target.name} (a minute or two)", file=sys.stderr)
            super().build_extension(ext)
            try:
                cache.mkdir(parents=True, exist_ok=True)
                part = cached.with_name(cached.name + ".part")
                shutil.copy2(target, part)
                os.replace(part, cached)
            except OSError as e:  # an unwritable cache costs the next install a compilation, nothing else
                print(f"blurbench: could not keep {target.name} in {cache}: {e}", file=sys.stderr)

    # no ninja: its build file lives in one shared temporary folder, which two parallel builds would overwrite;
    # each kernel is one translation unit, so the parallelism is across kernels (two at once)
    return exts, {"build_ext": CachedBuildExtension.with_options(use_ninja=False)}


if __name__ == "__main__":  # setuptools' build backend runs this file as __main__
    ext_modules, cmdclass = native_extensions()
    setup(ext_modules=ext_modules, cmdclass=cmdclass, options={"build_ext": {"parallel": 2}})

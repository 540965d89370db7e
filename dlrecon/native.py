"""Builds, caches and loads dlrecon's C++ extensions (the rasterizer, the bundle adjustment's kernels) and its
plain C-ABI libraries (the graph segmentation).

An extension is compiled once per source/flags/torch version with `torch.utils.cpp_extension.load`
into a persistent cache (DLRECON_EXTENSIONS_DIR, default ~/.cache/dlrecon/extensions); later processes
import the cached library directly: the cache key is a hash of the sources, flags, CPU ISA flags, torch
and Python versions (a few kB read, no compiler, no ninja). Importing this module never compiles anything.
Every extension has a PyTorch twin that its callers fall back to when it cannot be built.

A `SharedLibrary` is one C++ file with an `extern "C"` interface, compiled by the system compiler ($CXX, else
c++) into the same cache and loaded with ctypes: no torch, so processes that need no tensors (the precompute
workers) stay light. Its callers fall back to a library routine when it cannot be built.
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib.util
import logging
import os
import platform
import shutil
import subprocess
import sys
import time
import warnings
from abc import ABC, abstractmethod
from pathlib import Path
from types import ModuleType

log = logging.getLogger(__name__)

# -O3 with OpenMP, tuned to this CPU (-march=native: AVX2/AVX-512 lanes for the row loops);
# the CPU's feature flags are part of the cache key, so a cache moved to another CPU rebuilds.
# -fno-trapping-math lets the vectoriser if-convert float compares (results are unchanged);
# no -ffast-math: it would break bit-level agreement with the twins' cut-offs.
CFLAGS = ["-O3", "-fopenmp", "-std=c++17", "-march=native", "-fno-trapping-math"]
LDFLAGS = ["-fopenmp"]


def cache_dir() -> Path:
    root = os.environ.get("DLRECON_EXTENSIONS_DIR") or Path.home() / ".cache" / "dlrecon" / "extensions"
    return Path(root)


_ISA_PREFIXES = ("sse", "ssse", "avx", "fma", "f16c", "bmi", "popcnt", "amx")


def _cpu_flags() -> bytes:
    """The instruction-set flags of this CPU (from /proc/cpuinfo; the machine name elsewhere).

    Only ISA flags count: kernels and hypervisors report other flags that may change."""
    try:
        with open("/proc/cpuinfo", "rb") as f:
            for line in f:
                if line.startswith(b"flags"):
                    words = line.decode(errors="replace").split(":", 1)[-1].split()
                    return " ".join(sorted(w for w in words if w.startswith(_ISA_PREFIXES))).encode()
    except OSError:
        pass
    return (platform.machine() + platform.processor()).encode()


def _import_built(name: str, path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class _Built(ABC):
    """What an extension and a shared library have in common: `load()` (raises RuntimeError when the code
    cannot be built) and `available()`, which warns once."""

    fallback = "its fallback"  # what the callers use instead, for the warning
    _warned = False

    @abstractmethod
    def load(self):
        """The loaded code; RuntimeError when it cannot be built or loaded."""

    def available(self, fallback: str | None = None) -> bool:
        """True when the code is (or can be) loaded; warns once, naming `fallback`, when it cannot."""
        try:
            self.load()
            return True
        except RuntimeError as exc:
            if not self._warned:
                warnings.warn(f"{exc}; falling back to {fallback or self.fallback}", RuntimeWarning, stacklevel=3)
                self._warned = True
            return False


class Extension(_Built):
    """One C++ extension: `prefix` names its cache folder, `what` names it in messages."""

    fallback = "the (slow) PyTorch twin"

    def __init__(self, prefix: str, sources: list[Path], what: str):
        self.prefix, self.sources, self.what = prefix, list(sources), what
        self._module: ModuleType | None = None
        self._failed: str | None = None

    def name(self) -> str:
        import torch

        h = hashlib.sha256()
        h.update(_cpu_flags())
        for source in self.sources:
            h.update(source.read_bytes())
        h.update(" ".join(CFLAGS + LDFLAGS).encode())
        h.update(torch.__version__.encode())
        h.update(sys.version.encode())
        return f"{self.prefix}_{h.hexdigest()[:12]}"

    def load(self) -> ModuleType:
        """The compiled module, building it on first use; raises RuntimeError if it cannot be built."""
        if self._module is not None:
            return self._module
        if self._failed is not None:
            raise RuntimeError(self._failed)
        name = self.name()
        build_dir = cache_dir() / name
        built = build_dir / f"{name}.so"
        try:
            if built.exists():
                self._module = _import_built(name, built)
            else:
                build_dir.mkdir(parents=True, exist_ok=True)
                log.warning("compiling the C++ %s into %s (once; about a minute on an idle machine)", self.what, build_dir)
                from torch.utils.cpp_extension import load

                start = time.perf_counter()

                self._module = load(
                    name=name,
                    sources=[str(s) for s in self.sources],
                    extra_cflags=list(CFLAGS),  # torch appends to the lists it gets
                    extra_ldflags=list(LDFLAGS),
                    build_directory=str(build_dir),
                    verbose=False,
                )
                log.warning("compiled the C++ %s in %.0f s", self.what, time.perf_counter() - start)
        except Exception as exc:  # no compiler, broken toolchain, ...
            self._failed = f"the C++ {self.what} could not be built or loaded: {exc}"
            raise RuntimeError(self._failed) from exc
        return self._module


# no -fopenmp: a library called from worker processes that are already one per core
LIBRARY_FLAGS = ["-O3", "-std=c++17", "-march=native", "-fno-trapping-math", "-shared", "-fPIC"]


class SharedLibrary(_Built):
    """One C++ source with an `extern "C"` interface, built into the cache and loaded with ctypes (see the module
    docstring); `what` names it in messages."""

    def __init__(self, prefix: str, source: Path, what: str):
        self.prefix, self.source, self.what = prefix, Path(source), what
        self._lib: ctypes.CDLL | None = None
        self._failed: str | None = None

    def name(self) -> str:
        h = hashlib.sha256()
        h.update(_cpu_flags())
        h.update(self.source.read_bytes())
        h.update(" ".join(LIBRARY_FLAGS).encode())
        h.update(os.environ.get("CXX", "c++").encode())
        return f"{self.prefix}_{h.hexdigest()[:12]}"

    def load(self) -> ctypes.CDLL:
        """The loaded library, compiling it on first use; raises RuntimeError if it cannot be built."""
        if self._lib is not None:
            return self._lib
        if self._failed is not None:
            raise RuntimeError(self._failed)
        name = self.name()
        built = cache_dir() / name / f"{name}.so"
        try:
            if not built.exists():
                compiler = shutil.which(os.environ.get("CXX", "c++"))
                if compiler is None:
                    raise RuntimeError("no C++ compiler found (set CXX)")
                built.parent.mkdir(parents=True, exist_ok=True)
                # a private name, then an atomic rename: processes that build at once never load a partial file
                partial = built.with_name(f".{built.name}.{os.getpid()}")
                done = subprocess.run([compiler, *LIBRARY_FLAGS, str(self.source), "-o", str(partial)],
                                      capture_output=True, text=True)
                if done.returncode != 0:
                    partial.unlink(missing_ok=True)
                    errors = [line for line in done.stderr.splitlines() if "error" in line]
                    raise RuntimeError(errors[0].strip() if errors else f"{compiler} exited with {done.returncode}")
                os.replace(partial, built)
            self._lib = ctypes.CDLL(str(built))
        except (OSError, RuntimeError) as exc:
            self._failed = f"the C++ {self.what} could not be built or loaded: {exc}"
            raise RuntimeError(self._failed) from exc
        return self._lib

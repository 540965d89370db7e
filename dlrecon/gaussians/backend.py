"""Builds, caches and loads the C++ projection and rasterizer (`csrc/*.cpp`).

The extension is compiled once per source/flags/torch version with
`torch.utils.cpp_extension.load` into a persistent cache (DLRECON_EXTENSIONS_DIR,
default ~/.cache/dlrecon/extensions); later processes import the cached library
directly: the cache key is a hash of the sources, flags, CPU ISA flags, torch and Python
versions (a few kB read, no compiler, no ninja). Importing this module never compiles anything.
"""

from __future__ import annotations

import hashlib
import importlib.util
import logging
import os
import platform
import sys
import warnings
from pathlib import Path
from types import ModuleType

import torch

log = logging.getLogger(__name__)

SOURCES = [Path(__file__).parent / "csrc" / name for name in ("rasterize.cpp", "projection.cpp")]
# -O3 with OpenMP, tuned to this CPU (-march=native: AVX2/AVX-512 lanes for the row loops);
# the CPU's feature flags are part of the cache key, so a cache moved to another CPU rebuilds.
# -fno-trapping-math lets the vectoriser if-convert float compares (results are unchanged);
# no -ffast-math: it would break bit-level agreement with the twin's cut-offs.
CFLAGS = ["-O3", "-fopenmp", "-std=c++17", "-march=native", "-fno-trapping-math"]
LDFLAGS = ["-fopenmp"]

_module: ModuleType | None = None
_failed: str | None = None


def _cache_dir() -> Path:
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


def _name() -> str:
    h = hashlib.sha256()
    h.update(_cpu_flags())
    for source in SOURCES:
        h.update(source.read_bytes())
    h.update(" ".join(CFLAGS + LDFLAGS).encode())
    h.update(torch.__version__.encode())
    h.update(sys.version.encode())
    return f"dlrecon_rasterize_{h.hexdigest()[:12]}"


def _import_built(name: str, path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_extension() -> ModuleType:
    """The compiled module, building it on first use; raises RuntimeError if it cannot be built."""
    global _module, _failed
    if _module is not None:
        return _module
    if _failed is not None:
        raise RuntimeError(_failed)
    name = _name()
    build_dir = _cache_dir() / name
    built = build_dir / f"{name}.so"
    try:
        if built.exists():
            _module = _import_built(name, built)
        else:
            build_dir.mkdir(parents=True, exist_ok=True)
            log.warning("dlrecon: compiling the C++ Gaussian rasterizer into %s (once, about a minute)", build_dir)
            from torch.utils.cpp_extension import load

            _module = load(
                name=name,
                sources=[str(s) for s in SOURCES],
                extra_cflags=list(CFLAGS),  # torch appends to the lists it gets
                extra_ldflags=list(LDFLAGS),
                build_directory=str(build_dir),
                verbose=False,
            )
    except Exception as exc:  # no compiler, broken toolchain, ...
        _failed = f"the C++ rasterizer could not be built or loaded: {exc}"
        raise RuntimeError(_failed) from exc
    return _module


def cpp_available() -> bool:
    """True when the C++ rasterizer is (or can be) loaded; warns once when it cannot."""
    try:
        load_extension()
        return True
    except RuntimeError as exc:
        if not getattr(cpp_available, "_warned", False):
            warnings.warn(f"{exc}; falling back to the (slow) PyTorch twin", RuntimeWarning, stacklevel=3)
            cpp_available._warned = True
        return False


def gsplat_available() -> bool:
    return importlib.util.find_spec("gsplat") is not None

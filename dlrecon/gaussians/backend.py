"""Builds, caches and loads the C++ rasterizer (`csrc/rasterize.cpp`).

The extension is compiled once per source/flags/torch version with
`torch.utils.cpp_extension.load` into a persistent cache (DLRECON_EXTENSIONS_DIR,
default ~/.cache/dlrecon/extensions); later processes import the cached library
directly. Importing this module never compiles anything.
"""

from __future__ import annotations

import hashlib
import importlib.util
import logging
import os
import sys
import warnings
from pathlib import Path
from types import ModuleType

import torch

log = logging.getLogger(__name__)

SOURCE = Path(__file__).parent / "csrc" / "rasterize.cpp"
# -O3 with OpenMP; no -march=native (the cache may move to another CPU) and no
# -ffast-math (it would break bit-level agreement with the twin's cut-offs).
CFLAGS = ["-O3", "-fopenmp", "-std=c++17"]
LDFLAGS = ["-fopenmp"]

_module: ModuleType | None = None
_failed: str | None = None


def _cache_dir() -> Path:
    root = os.environ.get("DLRECON_EXTENSIONS_DIR") or Path.home() / ".cache" / "dlrecon" / "extensions"
    return Path(root)


def _name() -> str:
    h = hashlib.sha256()
    h.update(SOURCE.read_bytes())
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
                sources=[str(SOURCE)],
                extra_cflags=CFLAGS,
                extra_ldflags=LDFLAGS,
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

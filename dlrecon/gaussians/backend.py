"""The C++ projection, rasterizer and mapping loss (`csrc/*.cpp`), built and cached by `dlrecon.native`."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

from dlrecon.native import Extension

SOURCES = [Path(__file__).parent / "csrc" / name for name in ("rasterize.cpp", "projection.cpp", "loss.cpp")]
EXTENSION = Extension("dlrecon_rasterize", SOURCES, "Gaussian rasterizer")


def load_extension() -> ModuleType:
    """The compiled module, building it on first use; raises RuntimeError if it cannot be built."""
    return EXTENSION.load()


def cpp_available() -> bool:
    """True when the C++ rasterizer is (or can be) loaded; warns once when it cannot."""
    return EXTENSION.available()


def gsplat_available() -> bool:
    return importlib.util.find_spec("gsplat") is not None

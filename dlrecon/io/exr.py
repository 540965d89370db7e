"""Float32 EXR images through the OpenEXR package (OpenCV cannot read or write EXR here)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenEXR

from dlrecon.errors import DlreconError


def write_exr(path: Path, channels: dict[str, np.ndarray]) -> None:
    """Write float32 [H, W] planes, one per named channel (e.g. {"P": prob}), ZIP-compressed."""
    if not channels:
        raise ValueError("write_exr needs at least one channel")
    planes = {}
    shape = None
    for name, plane in channels.items():
        plane = np.ascontiguousarray(plane, dtype=np.float32)
        if plane.ndim != 2:
            raise ValueError(f"channel {name}: expected [H, W], got shape {plane.shape}")
        if shape is not None and plane.shape != shape:
            raise ValueError(f"channel {name}: shape {plane.shape} differs from {shape}")
        shape = plane.shape
        planes[name] = plane
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, planes) as f:
        f.write(str(path))


def read_exr(path: Path) -> dict[str, np.ndarray]:
    """Read every channel of an EXR file as float32 [H, W] arrays."""
    path = Path(path)
    if not path.is_file():
        raise DlreconError(f"EXR file not found: {path}")
    try:
        with OpenEXR.File(str(path)) as f:
            return {name: np.asarray(ch.pixels, dtype=np.float32).copy() for name, ch in f.channels().items()}
    except Exception as exc:  # OpenEXR raises bare RuntimeError/OSError with C++ messages
        raise DlreconError(f"cannot read EXR file {path}: {exc}") from None


def read_exr_channel(path: Path, name: str) -> np.ndarray:
    """One named channel of an EXR file, float32 [H, W]."""
    channels = read_exr(path)
    if name not in channels:
        raise DlreconError(f"EXR file {path} has no channel '{name}' (has {', '.join(channels)})")
    return channels[name]

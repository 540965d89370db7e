"""glibc malloc settings for processes that churn through frame-sized numpy temporaries.

glibc serves a block above its mmap threshold (128 kB at first; a 320x240 float32 plane is 300 kB) with fresh
pages from the kernel and trims the top of its heap when more than 128 kB is free, so a loop of array
expressions pays page faults again on every frame. On the virtual machines we measured on, that was a quarter
of the graph segmenter's time (walk s13 at 640x480: 163 -> 116 and 127 -> 103 ms per frame, interleaved runs).
The track and map stages showed no difference (torch and our C++ keep their buffers), so only the precompute
processes ask for it.

`keep_freed_memory()` raises the mmap threshold to glibc's maximum (32 MB on 64-bit) and the trim threshold to
256 MB: freed blocks stay in the process and are reused. A process then holds on to its peak heap. Elsewhere than
on glibc it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util

# mallopt parameters (malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 << 20
TRIM_THRESHOLD = 256 << 20

_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Apply the settings once per process; True when glibc accepted them."""
    global _applied
    if _applied is None:
        _applied = False
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = libc.mallopt
        except (OSError, AttributeError):  # not glibc
            return False
        mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        mallopt.restype = ctypes.c_int
        _applied = bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _applied

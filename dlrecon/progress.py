"""Progress bars for per-frame loops (tqdm on stderr), silenced by `dlrecon -q`."""

from __future__ import annotations

import sys
from typing import Iterable, Optional, TypeVar

from tqdm import tqdm

T = TypeVar("T")
_quiet = False


def set_quiet(quiet: bool) -> None:
    global _quiet
    _quiet = quiet


def progress(iterable: Iterable[T], total: Optional[int] = None, desc: str = "") -> Iterable[T]:
    """Wrap a loop in a progress bar unless quiet."""
    return tqdm(iterable, total=total, desc=desc, disable=_quiet, file=sys.stderr, leave=False,
                mininterval=0.5, dynamic_ncols=True, unit="frame")

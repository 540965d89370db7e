"""Progress bars for per-frame loops (tqdm on stderr) and the one log handler that writes around them.

Every message of a run goes through `setup_logging`'s handler, which writes with `tqdm.write`: a message
printed while a bar is drawn lands on its own line above the bar instead of inside it. `dlrecon -q`
silences the bars (and info messages).
"""

from __future__ import annotations

import logging
import sys
import warnings
from typing import Iterable, Optional, TypeVar

from tqdm import tqdm

T = TypeVar("T")
_quiet = False
FORMAT = "dlrecon: %(message)s"
# third-party loggers that speak at INFO about their own set-up (numexpr: "NumExpr defaulting to 2 threads.")
QUIET_LOGGERS = ("numexpr", "numexpr.utils", "matplotlib", "PIL", "h5py")


def set_quiet(quiet: bool) -> None:
    global _quiet
    _quiet = quiet


class TqdmHandler(logging.Handler):
    """A logging handler that writes each record with `tqdm.write` (to stderr), so open bars are redrawn below it."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:  # noqa: BLE001 - logging must never raise
            self.handleError(record)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    # a Python warning (e.g. a C++ extension that fell back to its twin) as one log line, not two with source
    logging.getLogger("dlrecon").warning("%s", message)


def setup_logging(level: int = logging.INFO, quiet: bool = False) -> None:
    """Route the root logger and Python warnings through one `TqdmHandler` ("dlrecon: message"); quiet: no bars."""
    handler = TqdmHandler()
    handler.setFormatter(logging.Formatter(FORMAT))
    root = logging.getLogger()
    for old in [h for h in root.handlers if isinstance(h, TqdmHandler)]:  # main() called again (tests)
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level)
    for name in QUIET_LOGGERS:
        logging.getLogger(name).setLevel(max(level, logging.WARNING))
    warnings.showwarning = _show_warning
    set_quiet(quiet)


def progress(iterable: Iterable[T], total: Optional[int] = None, desc: str = "") -> Iterable[T]:
    """Wrap a loop in a progress bar unless quiet."""
    return tqdm(iterable, total=total, desc=desc, disable=_quiet, file=sys.stderr, leave=False,
                mininterval=0.5, dynamic_ncols=True, unit="frame")

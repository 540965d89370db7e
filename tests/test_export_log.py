"""The run's log: one handler that writes around progress bars, Python warnings as one line, numexpr quiet."""

import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).parents[1]

SCRIPT = textwrap.dedent("""
    import logging, time, warnings
    from dlrecon.progress import progress, setup_logging
    setup_logging(logging.INFO)
    log = logging.getLogger("dlrecon")
    import numexpr  # says "NumExpr defaulting to N threads." at INFO on import
    for i in progress(range(4), 4, "bar"):
        if i == 2:
            log.info("track: hello from inside the loop")
            warnings.warn("a fallback was taken", RuntimeWarning)
        time.sleep(0.02)
    log.warning("after the bar")
""")


def test_messages_land_on_their_own_lines_around_a_bar():
    done = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120,
                          cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert done.returncode == 0, done.stderr
    lines = done.stderr.replace("\r", "\n").splitlines()
    assert "dlrecon: track: hello from inside the loop" in lines
    assert "dlrecon: a fallback was taken" in lines  # the warning as one log line, without its source line
    assert "dlrecon: after the bar" in lines
    assert not any("NumExpr" in line for line in lines)
    assert not any("dlrecon: dlrecon:" in line for line in lines)
    # no message shares a line with the bar
    assert not any("hello" in line and "|" in line for line in lines)

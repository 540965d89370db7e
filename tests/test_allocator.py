"""dlrecon.allocator: with the settings, memory freed by large temporaries stays in the process for reuse."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# 100 blocks of 1 MB allocated, then freed; prints how much of them the process still holds (MB)
PROBE = """
import sys
import numpy as np
from dlrecon.allocator import keep_freed_memory
if sys.argv[1] == "1":
    assert keep_freed_memory() and keep_freed_memory()
def rss():
    return int(open("/proc/self/statm").read().split()[1]) * 4096 / 2 ** 20
base = rss()
blocks = [np.ones(1 << 18, np.float32) for _ in range(100)]
held = rss() - base
del blocks
print(round(held), round(rss() - base))
"""


def _probe(apply: bool) -> tuple[int, int]:
    out = subprocess.run([sys.executable, "-c", PROBE, "1" if apply else "0"], cwd=REPO,
                         capture_output=True, text=True, check=True)
    held, after = out.stdout.split()
    return int(held), int(after)


@pytest.mark.skipif(not Path("/proc/self/statm").exists() or not sys.platform.startswith("linux"),
                    reason="needs Linux and glibc")
def test_freed_blocks_stay_for_reuse_only_with_the_settings():
    held, after = _probe(apply=False)
    assert held >= 95 and after < 10  # glibc's default: blocks over 128 kB go back to the kernel when freed
    held, after = _probe(apply=True)
    assert held >= 95 and after >= 95  # kept: the next frame's temporaries reuse them without page faults

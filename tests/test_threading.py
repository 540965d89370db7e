"""The OpenMP wait policy dlrecon sets before torch loads (see dlrecon/__init__.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

PROBE = "import dlrecon, torch, os; print(os.environ['OMP_WAIT_POLICY'])"


def _probe(**env: str) -> str:
    clean = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    out = subprocess.run([sys.executable, "-c", PROBE], env={**clean, **env, "PYTHONPATH": str(REPO)},
                         capture_output=True, text=True, check=True)
    return out.stdout.strip()


def test_passive_wait_policy_by_default():
    assert _probe() == "PASSIVE"


def test_wait_policy_set_by_the_user_wins():
    assert _probe(OMP_WAIT_POLICY="ACTIVE") == "ACTIVE"

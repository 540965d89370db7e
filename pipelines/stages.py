"""The chain of stages, in order. A stage appears here only once it exists."""

from __future__ import annotations

from pipelines import ingest, precompute, track
from pipelines.runner import Stage

STAGES: list[Stage] = [ingest.STAGE, precompute.STAGE, track.STAGE]

"""The chain of stages, in order. A stage appears here only once it exists."""

from __future__ import annotations

import dataclasses

from pipelines import ingest, track
from pipelines.runner import Stage

STAGES: list[Stage] = [ingest.STAGE]
if not any(s.name == "precompute" for s in STAGES):
    # until the precompute stage is on the list, track reads RUN/precompute only if a complete one is there
    STAGES.append(dataclasses.replace(track.STAGE, inputs=("ingest",)))
else:
    STAGES.append(track.STAGE)

"""The chain of stages, in order. A stage appears here only once it exists."""

from __future__ import annotations

from pipelines import ingest
from pipelines import map as map_stage
from pipelines import refine
from pipelines.runner import Stage

STAGES: list[Stage] = [ingest.STAGE]

# Stages after track join the chain once every stage they read is registered before them
# (map reads ingest, precompute and track; refine also map).
for _stage in (map_stage.STAGE, refine.STAGE):
    if all(name in {s.name for s in STAGES} for name in _stage.inputs):
        STAGES.append(_stage)

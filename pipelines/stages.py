"""The chain of stages, in order: ingest -> precompute -> track -> segment -> map -> refine -> export."""

from __future__ import annotations

from pipelines import export, ingest, precompute, refine, segment, track
from pipelines import map as map_stage
from pipelines.runner import Stage

_CHAIN: list[Stage] = [ingest.STAGE, precompute.STAGE, track.STAGE, segment.STAGE, map_stage.STAGE,
                       refine.STAGE]
# export comes last and reads every stage before it
STAGES: list[Stage] = _CHAIN + [export.make_stage(s.name for s in _CHAIN)]

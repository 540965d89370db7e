"""The chain of stages, in order. A stage appears here only once it exists."""

from __future__ import annotations

from pipelines import export, ingest, precompute, track
from pipelines.runner import Stage

STAGES: list[Stage] = [ingest.STAGE, precompute.STAGE, track.STAGE]
# export comes last and reads every earlier stage on the list; it joins once there is a map to export
if "map" in {s.name for s in STAGES}:
    STAGES.append(export.make_stage(s.name for s in STAGES))

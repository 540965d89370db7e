"""The chain of stages, in order: ingest -> precompute -> track -> map -> refine -> export."""

from __future__ import annotations

import dataclasses

from pipelines import export, ingest, precompute, refine, track
from pipelines import map as map_stage
from pipelines.runner import Stage

# what a complete artifact of each stage always holds (the resume check refuses a manifest without them)
OUTPUTS: dict[str, tuple[str, ...]] = {
    "ingest": ("frames.json", "intrinsics.json", "frames/*"),
    "precompute": ("objects.json",),
    "track": ("poses.npz", "keyframes.json", "trajectory.tum"),
    "map": ("gaussians.npz", "dynamic_objects.json"),
    "refine": ("gaussians.npz",),
}

_CHAIN: list[Stage] = [dataclasses.replace(s, outputs=OUTPUTS.get(s.name, s.outputs)) for s in
                       (ingest.STAGE, precompute.STAGE, track.STAGE, map_stage.STAGE, refine.STAGE)]
# export comes last and reads every stage before it
STAGES: list[Stage] = _CHAIN + [export.make_stage(s.name for s in _CHAIN)]

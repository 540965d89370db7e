"""Stage `segment`: the keyframes segmented again after track, with the rigid motion cue of its poses and BA depth
(dlrecon/semantics/posed.py), and its own dynamic probability P_seg per keyframe (posed.dynamic_probability),
which the map fuses with track's P_k under `map.prob_source=fused`. Off by default (`segment.enabled`): then it
writes segment.json only and the map reads precompute's labels."""

from __future__ import annotations

import logging

from dlrecon.io.artifacts import IngestArtifact, PrecomputeArtifact, SegmentArtifact, TrackArtifact
from dlrecon.io.frames import FrameSet
from dlrecon.progress import progress
from dlrecon.semantics.posed import posed_params, segment_keyframes, track_intrinsics
from dlrecon.semantics.preview import preview_strip
from pipelines.runner import StageContext, declare

log = logging.getLogger("dlrecon")


def run(ctx: StageContext) -> dict:
    cfg = ctx.config.segment
    art = SegmentArtifact(ctx.out)
    if not cfg.enabled:
        art.write_record(False, [])
        return {"enabled": False}
    frames = FrameSet(ctx.inputs["ingest"])
    track = ctx.read(TrackArtifact)
    traj = track.trajectory()
    probs: dict = {}
    ids, objects, timing = segment_keyframes(frames, traj, track.depth, track_intrinsics(track, frames).K,
                                             ctx.config.precompute, posed_params(cfg), progress, probs)
    art.make_folders(depth=False)
    art.write_record(True, sorted(ids))
    for f, m in ids.items():
        art.write_labels(f, m)
        art.write_prob(f, probs[f], frames.rgb(f))
    art.write_objects(objects)
    preview_strip(frames, art, ctx.out / art.PREVIEW, frames_shown=sorted(ids))
    log.info("segment: %d keyframes, %d objects (%.0f ms/keyframe segmentation, %.0f ms association)", len(ids),
             len(objects), timing["segment_ms_per_keyframe"], timing["associate_ms_per_keyframe"])
    return {"enabled": True, "keyframes": len(ids), "objects": len(objects), **timing}


STAGE = declare(SegmentArtifact, reads=(IngestArtifact, PrecomputeArtifact, TrackArtifact), sections=("segment",),
                run=run, summary="keyframe labels from the rigid cue of track's poses and BA depth (opt-in)")

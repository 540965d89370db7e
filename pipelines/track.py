"""Stage `track`: keyframes, pixel-level dynamic probability P_k and probability-weighted dense BA.

Reads ingest (frames, intrinsics), precompute when present (object labels, metric depth) and, when
`track.use_feedback` is set, the map stage's P_post maps when a complete map artifact exists (an optional
input: its manifest id is recorded in track's manifest and shown by `dlrecon status`).
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from dlrecon.io.artifacts import IngestArtifact, MapArtifact, PrecomputeArtifact, TrackArtifact
from dlrecon.io.frames import FrameSet
from dlrecon.progress import progress
from dlrecon.tracking.ba import EXTENSION as BA_KERNELS
from dlrecon.tracking.degenerate import check_trackable
from dlrecon.tracking.tracker import Tracker, TrackInputs
from pipelines.runner import StageContext, declare

log = logging.getLogger("dlrecon")


def _per_frame(artifact, read):
    """frame -> array from `read(artifact, frame)`, None without the artifact or where the file is missing."""
    return lambda i: None if artifact is None else read(artifact, i)


def run(ctx: StageContext) -> dict:
    cfg = ctx.config.track
    frames = FrameSet(ctx.inputs["ingest"])
    check_trackable(frames.count, frames.rgb, cfg.min_frames, cfg.min_texture, cfg.min_motion_px)  # issue 19
    pre = ctx.read(PrecomputeArtifact)
    pre = pre if pre.complete() else None
    post = ctx.read_optional(MapArtifact) if cfg.use_feedback else None
    inputs = TrackInputs(frames.count, frames.timestamps, frames.intrinsics, frames.rgb,
                         _per_frame(pre, PrecomputeArtifact.labels), _per_frame(pre, PrecomputeArtifact.depth),
                         _per_frame(post, MapArtifact.post))

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the window BA's small kernels run faster on one thread than on two
    try:
        BA_KERNELS.available()  # build the C++ kernels (once, with its own message) before the progress bar starts
        result = Tracker(cfg, inputs, progress).run()
    finally:
        torch.set_num_threads(threads)
    TrackArtifact(ctx.out).write(result, frames.timestamps, frames.rgb)

    if "estimate" in result.focal:
        log.info("track: focal length %.1f px estimated from the first frames (ingest guessed %.1f from the field of "
                 "view; %s; tracking pixels)", result.focal["estimate"], result.focal["guess"],
                 "used" if cfg.use_focal_estimate and result.focal.get("trusted") else
                 "not used: " + ("not trusted" if cfg.use_focal_estimate else "track.use_focal_estimate=false"))
    log.info("track: %d frames, %d keyframes, %d edges, %s%s", frames.count, len(result.keyframes), len(result.edges),
             "metric" if result.metric else "up to scale",
             f", P_post used for {len(result.feedback_used)} keyframes" if result.feedback_used else "")
    final = [e for e in result.residuals if e["ba"] == "global"]
    return {"frames": frames.count, "keyframes": len(result.keyframes), "edges": len(result.edges),
            "metric": result.metric, "labels": pre is not None and pre.has_labels,
            "depth_prior": result.metric, "use_probability": cfg.use_probability,
            "feedback_used": len(result.feedback_used), "feedback_frames": result.feedback_used,
            "fill_fallbacks": result.fill_fallbacks,
            "global_rmse_px": final[-1]["rmse"] if final else None,
            "tracking_size": [result.size[0], result.size[1]] if result.size else None,
            "focal": result.focal, "sigma_median_px": float(np.median(result.sigmas)) if result.sigmas else None,
            "seeded_pairs": sum(s["seeded"] for s in result.seeded),
            "failed_pairs": len(result.seeded), "two_view_restarts": len(result.restarts),
            "rolling_shutter": result.rolling}


STAGE = declare(TrackArtifact, reads=(IngestArtifact, PrecomputeArtifact), optional=(MapArtifact,),
                sections=("track",), run=run,
                summary="keyframes, pixel-level dynamic probability, probability-weighted dense BA, poses")

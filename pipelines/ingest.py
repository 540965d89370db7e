"""Stage `ingest`: a video, image folder or TUM-layout folder -> frames at the working resolution."""

from __future__ import annotations

import logging

from dlrecon.io.artifacts import IngestArtifact
from dlrecon.io.frames import write_frameset
from dlrecon.io.sources import open_source
from dlrecon.progress import progress
from pipelines.runner import StageContext, declare

log = logging.getLogger("dlrecon")


def run(ctx: StageContext) -> dict:
    cfg = ctx.config.ingest
    source = open_source(ctx.source, cfg.depth_factor, cfg.max_time_diff, cfg.fps)
    summary = write_frameset(ctx.out, source, cfg, progress)
    k = summary.intrinsics
    undistorted = getattr(source, "undistortion", None) is not None
    if undistorted:
        log.info("ingest: frames, depth, labels and clean plates undistorted (calibration.json k1 k2 p1 p2 k3 = %s); "
                 "the intrinsics are those of the undistorted pinhole frames",
                 " ".join(f"{c:g}" for c in source.undistortion.coefficients))
    log.info("ingest: %d frames at %dx%d from %s (%s); intrinsics fx %.1f fy %.1f cx %.1f cy %.1f from %s%s%s",
             summary.count, summary.width, summary.height, ctx.source, source.kind, k.fx, k.fy, k.cx, k.cy,
             k.source, "; depth" if summary.has_depth else "", "; ground truth" if summary.has_ground_truth else "")
    return {"frames": summary.count, "width": summary.width, "height": summary.height,
            "source_kind": source.kind, "intrinsics_source": k.source, "intrinsics": k.to_dict(),
            "depth": summary.has_depth, "ground_truth": summary.has_ground_truth, "labels": summary.has_labels,
            "undistorted": undistorted}


STAGE = declare(IngestArtifact, reads=(), sections=("ingest",), run=run,
                summary="frames, timestamps, intrinsics, depth and ground truth at the working resolution")

"""Stage `precompute`: instance label maps with ids stable over time, and metric depth per frame."""

from __future__ import annotations

import logging

from dlrecon.io.artifacts import IngestArtifact, PrecomputeArtifact
from dlrecon.progress import progress
from dlrecon.semantics.batch import run_precompute
from pipelines.runner import StageContext, declare

log = logging.getLogger("dlrecon")


def run(ctx: StageContext) -> dict:
    summary = run_precompute(ctx.inputs["ingest"], ctx.out, ctx.config.precompute, progress)
    log.info("precompute: %d frames, %d objects (segmenter %s, depth %s, %d workers; %.0f ms/frame segmentation, "
             "%.0f ms/frame association)", summary["frames"], summary["objects"], summary["segmenter"],
             summary["depth"], summary["workers"], summary["segment_ms_per_frame"], summary["associate_ms_per_frame"])
    return summary


STAGE = declare(PrecomputeArtifact, reads=(IngestArtifact,), sections=("precompute",), run=run,
                summary="instance label maps with ids stable over time, object table, metric depth")

"""Stage `map`: the Gaussian map with per-Gaussian probability and label, object-level pruning and the
feedback P_post (dlrecon/mapping)."""

from __future__ import annotations

import logging
import os

import torch

from dlrecon.gaussians.backend import cpp_available
from dlrecon.io.artifacts import IngestArtifact, MapArtifact, PrecomputeArtifact, SegmentArtifact, TrackArtifact
from dlrecon.io.frames import FrameSet
from dlrecon.mapping.artifacts import write_map_artifacts
from dlrecon.mapping.keyframes import load_inputs, segment_sources
from dlrecon.mapping.mapper import Mapper
from dlrecon.progress import progress
from dlrecon.semantics.refine import LoopRefiner
from pipelines.runner import StageContext, declare

log = logging.getLogger("dlrecon")


def run(ctx: StageContext) -> dict:
    cfg = ctx.config.map
    torch.set_num_threads(cfg.threads or os.cpu_count() or 1)
    # the segment stage's labels when it made any (segment.enabled), else precompute's; its P_seg with prob_source=fused(_loss)
    sources = segment_sources(ctx.read(SegmentArtifact), cfg.prob_source)
    inputs = load_inputs(ctx.inputs["ingest"], ctx.inputs["precompute"], ctx.inputs["track"], cfg.resolution_scale,
                         cfg.depth_source, cfg.far_quantile, cfg.far_factor, *sources)
    mi = inputs.map_intrinsics
    log.info("map: %d keyframes at %dx%d (mapping resolution), depth from %s%s", len(inputs.keyframes), mi.width,
             mi.height, inputs.depth_source, "" if inputs.metric else " (poses up to scale)")
    cpp_available()  # build the C++ rasterizer (once, with its own message) before the progress bar starts
    rcfg = ctx.config.refine
    refiner = LoopRefiner(rcfg.tau_match, rcfg.merge_keyframes, rcfg.tau_grad) if rcfg.enabled and cfg.refine_in_loop else None
    fine = None
    if cfg.fine_scale > cfg.resolution_scale:  # coarse to fine: the fine pass's keyframes (Mapper.fine_pass)
        fine = load_inputs(ctx.inputs["ingest"], ctx.inputs["precompute"], ctx.inputs["track"], cfg.fine_scale,
                           cfg.depth_source, cfg.far_quantile, cfg.far_factor, *sources)
    mapper = Mapper(inputs, cfg, refiner=refiner, fine=fine)
    result = mapper.run(progress)
    frames = FrameSet(ctx.inputs["ingest"])
    summary = write_map_artifacts(ctx.out, result, mapper.inputs, frames)
    summary["depth_source"] = inputs.depth_source
    if fine is not None:
        summary["fine_pass_s"] = round(result.stats.get("fine_seconds", 0.0), 2)
    if cfg.exposure:  # the refine stage continues with them
        summary["exposure"] = mapper.exposure_table()
    if refiner is not None:
        summary.update(refine_merges=refiner.merges, refine_densified=refiner.densified)
    log.info("map: %d Gaussians, %d dynamic objects removed, %.2f s per keyframe", summary["gaussians"],
             len(result.removals), summary["seconds_per_keyframe"])
    return summary


STAGE = declare(MapArtifact, reads=(IngestArtifact, PrecomputeArtifact, TrackArtifact, SegmentArtifact), sections=("map",), run=run,
                summary="Gaussian map with probability and labels, dynamic objects pruned, P_post feedback maps")

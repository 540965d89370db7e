"""Stage `refine`: semantic label refinement of the map (alias merges, densification of fragmented
dynamic regions); `refine.enabled=false` copies the map through (the ablation), and so does
`map.refine_in_loop=true` (the map stage refined inside its loop; its merges are written here)."""

from __future__ import annotations

import logging
import os
import shutil

import numpy as np
import torch

from dlrecon.io.artifacts import (
    IngestArtifact,
    MapArtifact,
    PrecomputeArtifact,
    RefineArtifact,
    SegmentArtifact,
    TrackArtifact,
)
from dlrecon.mapping.keyframes import load_inputs, segment_sources
from dlrecon.mapping.mapper import Mapper
from dlrecon.semantics.refine import refine_map
from pipelines.runner import StageContext, declare

log = logging.getLogger("dlrecon")


def run(ctx: StageContext) -> dict:
    cfg, mcfg = ctx.config.refine, ctx.config.map
    source, out = ctx.read(MapArtifact), RefineArtifact(ctx.out)
    if not cfg.enabled:
        shutil.copyfile(source.gaussians_file, out.gaussians_file)
        out.write_merges([])
        log.info("refine: disabled, map copied through")
        return {"enabled": False, "merges": 0}
    if mcfg.refine_in_loop:  # the map stage refined inside its loop: its map is the refined one
        summary = (source.manifest() or {}).get("summary", {})
        merges = summary.get("refine_merges", [])
        shutil.copyfile(source.gaussians_file, out.gaussians_file)
        out.write_merges(merges)
        log.info("refine: ran inside the mapping loop (%d label merges), map copied through", len(merges))
        return {"enabled": True, "in_loop": True, "merges": len(merges),
                "densified": int(summary.get("refine_densified", 0))}
    torch.set_num_threads(mcfg.threads or os.cpu_count() or 1)
    sources = segment_sources(ctx.read(SegmentArtifact), mcfg.prob_source)  # the labels and P the map was made with
    scale = max(mcfg.fine_scale, mcfg.resolution_scale)  # the resolution the map ended at (the fine pass's when on)
    inputs = load_inputs(ctx.inputs["ingest"], ctx.inputs["precompute"], ctx.inputs["track"], scale,
                         mcfg.depth_source, mcfg.far_quantile, mcfg.far_factor, *sources)
    removed = source.dynamic_objects()
    dynamic = {int(r["id"]) for r in removed}
    # the removed objects keep their loss mask, as in the map stage: refine must not repaint where they stood
    mapper = Mapper.from_map(inputs, mcfg, np.load(source.gaussians_file),
                             {int(r["id"]): int(r["confirmed_keyframe"]) for r in removed},
                             areas={int(r["id"]): r.get("area_share") for r in removed},
                             colours={int(r["id"]): r.get("colour_lab") for r in removed})
    if mcfg.exposure:  # the map's per-keyframe affines, so refine's steps do not bake exposure into the colours
        mapper.set_exposure((source.manifest() or {}).get("summary", {}).get("exposure", {}))
    result = refine_map(mapper, dynamic, cfg.tau_match, cfg.merge_keyframes, cfg.tau_grad, cfg.iterations)
    cleaned = mapper.clean()  # refine's steps move centres: the static export's bounds still hold
    mapper.gmap.save(out.gaussians_file)
    if mapper.result.dynamic:  # kept, not dropped: the same file as the map stage's, for what left in refine
        out.write_gaussian_rows(out.DYNAMIC, mapper.result.dynamic)
    out.write_merges(result.merges)
    log.info("refine: %d label merges, %d Gaussians split in fragmented dynamic regions, %d iterations, "
             "%d floaters and %d hidden Gaussians removed", len(result.merges), result.densified, result.iterations,
             cleaned["floaters"], cleaned["hidden"])
    return {"enabled": True, "merges": len(result.merges), "densified": result.densified,
            "dynamic_split": cleaned["dynamic"],
            "gaussians": len(mapper.gmap), "floaters_removed": cleaned["floaters"], "hidden_removed": cleaned["hidden"]}


STAGE = declare(RefineArtifact, reads=(IngestArtifact, PrecomputeArtifact, TrackArtifact, SegmentArtifact, MapArtifact),
                sections=("map", "refine"), run=run,
                summary="semantic label refinement: alias merges and densification of fragmented dynamic regions")

"""Stage `export`: the static map and the run's results as files other tools open (dlrecon.export.bundle),
and the HTML report (dlrecon.export.run_report). See docs/EXPORTS.md."""

from __future__ import annotations

import logging
from typing import Iterable

from dlrecon.export.bundle import export_run, load_inputs
from dlrecon.export.run_report import write_report
from dlrecon.io.artifacts import (
    ExportArtifact,
    IngestArtifact,
    MapArtifact,
    PrecomputeArtifact,
    RefineArtifact,
    TrackArtifact,
)
from pipelines.runner import Stage, StageContext, declare

log = logging.getLogger("dlrecon")

# what export reads, in order; refine only where it is on the stage list
READS = (IngestArtifact, PrecomputeArtifact, TrackArtifact, MapArtifact, RefineArtifact)


def run(ctx: StageContext) -> dict:
    cfg = ctx.config.export
    summary = export_run(load_inputs(ctx.inputs), ctx.out, cfg)
    log.info("export: %s from %d Gaussians into %s (%s)", ", ".join(summary["formats"]), summary["gaussians"],
             ctx.run_dir / ExportArtifact.STAGE, ", ".join(f"{k} {v:.1f} s" for k, v in summary["timings_s"].items()))
    write_report(ctx.run_dir, ctx.out / ExportArtifact.REPORT, export_dir=ctx.out, export_summary=summary,
                 viewer_points=cfg.viewer_points)
    return summary


def make_stage(available: Iterable[str]) -> Stage:
    """The export stage reading every artifact of READS whose stage is on the stage list (`available` names)."""
    names = set(available)
    return declare(ExportArtifact, reads=tuple(a for a in READS if a.STAGE in names), sections=("export",), run=run,
                   summary="3DGS PLY, semantic and per-object PLY, mesh, EXR maps, COLMAP model, TUM, report")

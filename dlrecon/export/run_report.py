"""The run report: one self-contained HTML page about a run folder (timings, trajectory, pictures, exports).

`write_report` reads the run's artifact folders (never writes into them) and
writes one HTML file; the export stage writes `export/report.html`, and the
CLI writes `RUN/report.html` after the export stage has been renamed into place.
"""

from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path
from typing import Optional

import numpy as np

from dlrecon import __version__
from dlrecon.errors import DlreconError
from dlrecon.export.bundle import GLB_FILES
from dlrecon.export.report import HtmlReport
from dlrecon.io.artifacts import (
    ARTIFACTS,
    MANIFEST,
    ExportArtifact,
    IngestArtifact,
    MapArtifact,
    PrecomputeArtifact,
    TrackArtifact,
    newest_map,
    run_source,
)
from dlrecon.io.pictures import label_image, probability_picture, read_rgb, trajectory_picture

log = logging.getLogger("dlrecon")

MAX_LINKS_PER_FOLDER = 12


def _stage_rows(run_dir: Path, export_summary: Optional[dict]) -> list[list]:
    rows = []
    for name, cls in ARTIFACTS.items():
        m = cls.in_run(run_dir).manifest()
        if name == "export" and export_summary is not None:
            t = sum(export_summary.get("timings_s", {}).values())
            rows.append([name, "running (this report)", round(t, 3), None, ""])
        elif m is not None:
            rows.append([name, m.get("status", "?"), m.get("wall_time_s"), m.get("peak_rss_mb"), m.get("created", "")])
    return rows


def _trajectory_picture(run_dir: Path) -> Optional[np.ndarray]:
    """Top view (x, z) of the estimated camera path with its keyframes, as an RGB image."""
    track = TrackArtifact.in_run(run_dir)
    if not track.poses_file.is_file():
        return None
    traj = track.trajectory()
    return trajectory_picture(traj.poses, traj.keyframes, title="camera path (own frame)")


def _ground_truth_section(rep: HtmlReport, run_dir: Path) -> bool:
    """ATE and the aligned trajectory against ingest's ground truth (dlrecon.eval); False when there is none."""
    if IngestArtifact.in_run(run_dir).ground_truth() is None or not TrackArtifact.in_run(run_dir).poses_file.is_file():
        return False
    try:
        from dlrecon.eval import evaluate_run, plot_trajectory
        from dlrecon.eval.report import aligned_trajectory
    except ImportError:
        return False
    try:
        metrics = evaluate_run(run_dir)
    except DlreconError as exc:  # odd ground truth must not cost the run its exports
        rep.paragraph(f"no evaluation against the ground truth: {exc}", note=True)
        return False
    if "ate_rmse_m" not in metrics:
        return False
    rep.table(["metric", "value"], [[k, v if isinstance(v, (int, str)) else float(v)] for k, v in metrics.items()])
    aligned, gt_poses = aligned_trajectory(run_dir, metrics.get("alignment", "se3"))
    with tempfile.TemporaryDirectory() as tmp:
        png = plot_trajectory(aligned, gt_poses, Path(tmp) / "trajectory.png",
                              title=f"ATE {metrics['ate_rmse_m'] * 100:.2f} cm ({metrics['alignment']})")
        picture = read_rgb(png)
    if picture is not None:
        rep.images([("estimate (aligned) against ground truth", picture)], width=picture.shape[1])
    return True


def _viewer_section(rep: HtmlReport, run_dir: Path, export_dir: Path, max_points: int) -> None:
    """The interactive 3D view (dlrecon.export.viewer): the newest map, the removed objects, the camera path."""
    from dlrecon.export.frame import ExportFrame
    from dlrecon.export.viewer import removed_names, viewer_html, viewer_scene
    from dlrecon.io.gaussians import read_gaussians

    try:
        map_file = newest_map(run_dir)
    except DlreconError:
        return
    track, mapped = TrackArtifact.in_run(run_dir), MapArtifact.in_run(run_dir)
    if not track.poses_file.is_file() or max_points <= 0:
        return
    gmap = read_gaussians(map_file)
    poses = track.trajectory().poses
    removed = mapped.removed_objects()
    names = removed_names(mapped.dynamic_objects())
    try:  # the GLB's frame, as the export stage wrote it
        m = np.asarray((ExportArtifact(export_dir).frame() or {})["files"][GLB_FILES]["file_from_world"])
    except (KeyError, ValueError, TypeError):
        m = ExportFrame.estimate(gmap.means[gmap.opacity >= 0.5], poses).file_from_world("y")
    rep.heading("3D view")
    rep.raw(viewer_html(viewer_scene(gmap, poses, m, removed, names, max_points)))
    if removed is None:
        rep.paragraph("no removed objects to show (the map removed none)", note=True)


def _thumb_frames(run_dir: Path, export_dir: Path, count: int) -> list[int]:
    renders = ExportArtifact(export_dir).render_frames()
    if renders:
        return renders[:count]
    track = TrackArtifact.in_run(run_dir)
    if track.poses_file.is_file():
        kf = track.trajectory().keyframes
        if len(kf):
            idx = np.unique(np.round(np.linspace(0, len(kf) - 1, min(count, len(kf)))).astype(int))
            return [int(kf[i]) for i in idx]
    return []


def _picture_rows(rep: HtmlReport, run_dir: Path, export_dir: Path, frames: list[int]) -> None:
    ingest, pre = IngestArtifact.in_run(run_dir), PrecomputeArtifact.in_run(run_dir)
    track, mapped, export = TrackArtifact.in_run(run_dir), MapArtifact.in_run(run_dir), ExportArtifact(export_dir)

    def picture(plane: Optional[np.ndarray]) -> Optional[np.ndarray]:
        return None if plane is None else probability_picture(plane)

    def labels(ids: Optional[np.ndarray]) -> Optional[np.ndarray]:
        return None if ids is None else label_image(ids)

    rows = [
        ("input frames", lambda k: read_rgb(ingest.frame_path(k))),
        ("segment labels (precompute)", lambda k: labels(pre.labels(k))),
        ("pixel probability P_k (track)", lambda k: picture(track.prob(k))),
        ("fused probability P_post (map)", lambda k: picture(mapped.post(k))),
        ("map renders", lambda k: read_rgb(export.render_path("color", k))),
        ("rendered labels", lambda k: read_rgb(export.render_path("label", k))),
        ("rendered depth", lambda k: read_rgb(export.render_path("depth", k))),
    ]
    for title, get in rows:
        items = []
        for k in frames:
            img = get(k)
            if img is not None:
                items.append((f"frame {k}", img))
        if items:
            rep.paragraph(title)
            rep.images(items)


def _export_links(report_path: Path, export_dir: Path) -> list[tuple[str, str]]:
    """(text, relative href) for every export file; long folders are cut to their first files and the folder."""
    base = report_path.parent
    links = []
    if not export_dir.is_dir():
        return links
    for p in sorted(export_dir.iterdir()):
        if p.name.startswith(".") or p.name in (MANIFEST, report_path.name):
            continue
        rel = os.path.relpath(p, base)
        if p.is_file():
            links.append((f"{p.name} ({p.stat().st_size / 2**20:.1f} MB)", rel))
            continue
        files = sorted(f for f in p.rglob("*") if f.is_file())
        links.append((f"{p.name}/ ({len(files)} files)", rel + "/"))
        for f in files[:MAX_LINKS_PER_FOLDER]:
            links.append((f"  {f.relative_to(export_dir).as_posix()}", os.path.relpath(f, base)))
        if len(files) > MAX_LINKS_PER_FOLDER:
            links.append((f"  ... and {len(files) - MAX_LINKS_PER_FOLDER} more in {p.name}/", rel + "/"))
    return links


def write_report(run_dir: Path, path: Path, export_dir: Optional[Path] = None,
                 export_summary: Optional[dict] = None, thumbnails: int = 6, viewer_points: int = 60000) -> Path:
    """Write the report of `run_dir` to `path`; `export_dir` is the export folder it links to (RUN/export)."""
    run_dir, path = Path(run_dir), Path(path)
    export_dir = Path(export_dir) if export_dir is not None else ExportArtifact.in_run(run_dir).folder
    if export_summary is None:
        summary = (ExportArtifact(export_dir).manifest() or {}).get("summary", {})
    else:
        summary = export_summary
    source = run_source(run_dir)
    rep = HtmlReport(f"dlrecon run {run_dir.resolve().name}")
    rep.paragraph(f"input: {source}   dlrecon {__version__}", note=True)

    _viewer_section(rep, run_dir, export_dir, viewer_points)

    rep.heading("Stages")
    rep.table(["stage", "status", "wall time (s)", "peak memory (MB)", "finished"], _stage_rows(run_dir, export_summary))

    rep.heading("Trajectory")
    if not _ground_truth_section(rep, run_dir):
        traj = _trajectory_picture(run_dir)
        if traj is not None:
            rep.images([("camera path", traj)], width=traj.shape[1])

    frames = _thumb_frames(run_dir, export_dir, thumbnails)
    if frames:
        rep.heading("Keyframes")
        _picture_rows(rep, run_dir, export_dir, frames)

    rep.heading("Removed dynamic objects")
    dynamic = MapArtifact.in_run(run_dir).dynamic_objects()
    if dynamic:
        rep.table(["id", "class", "confirmed at keyframe", "Gaussians removed"],
                  [[d.get("id"), d.get("class"), d.get("confirmed_keyframe"), d.get("gaussians_removed")]
                   for d in dynamic])
    else:
        rep.paragraph("none", note=True)

    table = ExportArtifact(export_dir).objects()
    if table is not None:
        rep.heading(f"Objects in the static map ({len(table)})")
        rep.table(["id", "class", "Gaussians"], [[o["id"], o["class"], o["gaussians"]] for o in table])

    if summary:
        rep.heading("Export")
        rep.paragraph(f"{summary.get('gaussians', '?')} Gaussians from {summary.get('map', '?')}; "
                      f"formats {', '.join(summary.get('formats', []))}", note=True)
        timings = summary.get("timings_s", {})
        if timings:
            rep.table(["part", "seconds"], [[k, float(v)] for k, v in timings.items()])
    links = _export_links(path, export_dir)
    if links:
        rep.heading("Files")
        rep.links(links)
    rep.write(path)
    return path

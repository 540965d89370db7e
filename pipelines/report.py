"""The run report: one self-contained HTML page about a run folder (timings, trajectory, pictures, exports).

`write_report` reads the run's artifact folders (never writes into them) and
writes one HTML file; the export stage writes `export/report.html`, and the
CLI writes `RUN/report.html` after the export stage has been renamed into place.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from dlrecon import __version__
from dlrecon.errors import DlreconError
from dlrecon.export.palette import label_image
from dlrecon.export.report import HtmlReport, probability_picture
from dlrecon.io.exr import read_exr_channel
from dlrecon.io.frames import frame_name

log = logging.getLogger("dlrecon")

STAGE_ORDER = ("ingest", "precompute", "track", "map", "refine", "export")
MAX_LINKS_PER_FOLDER = 12


def _manifest(folder: Path) -> Optional[dict]:
    try:
        return json.loads((folder / "manifest.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _read_rgb(path: Path) -> Optional[np.ndarray]:
    if not path.is_file():
        return None
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else img


def _stage_rows(run_dir: Path, export_summary: Optional[dict]) -> list[list]:
    rows = []
    for name in STAGE_ORDER:
        m = _manifest(run_dir / name)
        if name == "export" and export_summary is not None:
            t = sum(export_summary.get("timings_s", {}).values())
            rows.append([name, "running (this report)", round(t, 3), None, ""])
        elif m is not None:
            rows.append([name, m.get("status", "?"), m.get("wall_time_s"), m.get("peak_rss_mb"), m.get("created", "")])
    return rows


def _trajectory_picture(run_dir: Path) -> Optional[np.ndarray]:
    """Top view (x, z) of the estimated camera path with its keyframes, as an RGB image."""
    f = run_dir / "track" / "poses.npz"
    if not f.is_file():
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = np.load(f)
    pos = data["poses"][:, :3, 3]
    fig, ax = plt.subplots(figsize=(5, 4), dpi=100)
    ax.plot(pos[:, 0], pos[:, 2], "-", color="tab:blue", lw=1.2, label="estimated")
    if "keyframes" in data.files and len(data["keyframes"]):
        kf = pos[data["keyframes"]]
        ax.plot(kf[:, 0], kf[:, 2], ".", color="tab:orange", ms=4, label="keyframes")
    ax.plot(pos[:1, 0], pos[:1, 2], "o", color="k", ms=5, label="start")
    ax.set_xlabel("x")
    ax.set_ylabel("z")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    ax.set_title("camera path, top view (own frame)", fontsize=9)
    fig.tight_layout()
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img


def _ground_truth_section(rep: HtmlReport, run_dir: Path) -> bool:
    """ATE and the aligned trajectory against ingest's ground truth (dlrecon.eval); False when there is none."""
    gt_file, est_file = run_dir / "ingest" / "gt_poses.npz", run_dir / "track" / "poses.npz"
    if not (gt_file.is_file() and est_file.is_file()):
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
        picture = _read_rgb(png)
    if picture is not None:
        rep.images([("estimate (aligned) against ground truth", picture)], width=picture.shape[1])
    return True


def _viewer_section(rep: HtmlReport, run_dir: Path, export_dir: Path, max_points: int) -> None:
    """The interactive 3D view (dlrecon.export.viewer): the newest map, the removed objects, the camera path."""
    from dlrecon.export.frame import ExportFrame
    from dlrecon.export.viewer import removed_names, viewer_html, viewer_scene
    from dlrecon.io.gaussians import read_gaussians

    map_file = next((f for f in (run_dir / "refine" / "gaussians.npz", run_dir / "map" / "gaussians.npz")
                     if f.is_file()), None)
    poses_file = run_dir / "track" / "poses.npz"
    if map_file is None or not poses_file.is_file() or max_points <= 0:
        return
    gmap = read_gaussians(map_file)
    poses = np.load(poses_file)["poses"]
    removed_file = run_dir / "map" / "removed_gaussians.npz"
    removed = read_gaussians(removed_file) if removed_file.is_file() else None
    dyn_file = run_dir / "map" / "dynamic_objects.json"
    names = removed_names(json.loads(dyn_file.read_text())) if dyn_file.is_file() else {}
    try:  # the GLB's frame, as the export stage wrote it
        m = np.asarray(json.loads((export_dir / "frame.json").read_text())["files"]["mesh/*.glb"]["file_from_world"])
    except (OSError, KeyError, ValueError):
        m = ExportFrame.estimate(gmap.means[gmap.opacity >= 0.5], poses).file_from_world("y")
    rep.heading("3D view")
    rep.raw(viewer_html(viewer_scene(gmap, poses, m, removed, names, max_points)))
    if removed is None:
        rep.paragraph("no removed objects to show (none were removed, or the map stage predates "
                      "map/removed_gaussians.npz)", note=True)


def _thumb_frames(run_dir: Path, export_dir: Path, count: int) -> list[int]:
    renders = sorted((export_dir / "renders").glob("color_*.png"))
    if renders:
        return [int(p.stem.split("_")[1]) for p in renders][:count]
    f = run_dir / "track" / "poses.npz"
    if f.is_file():
        kf = np.load(f)["keyframes"]
        if len(kf):
            idx = np.unique(np.round(np.linspace(0, len(kf) - 1, min(count, len(kf)))).astype(int))
            return [int(kf[i]) for i in idx]
    return []


def _picture_rows(rep: HtmlReport, run_dir: Path, export_dir: Path, frames: list[int]) -> None:
    def exr_prob(folder: Path, k: int) -> Optional[np.ndarray]:
        p = folder / frame_name(k, "exr")
        return probability_picture(read_exr_channel(p, "P")) if p.is_file() else None

    rows = [
        ("input frames", lambda k: _read_rgb(run_dir / "ingest" / "frames" / frame_name(k, "png"))),
        ("segment labels (precompute)", lambda k: (lambda l: None if l is None else label_image(l))(
            _read_rgb(run_dir / "precompute" / "labels" / frame_name(k, "png")))),
        ("pixel probability P_k (track)", lambda k: exr_prob(run_dir / "track" / "prob", k)),
        ("fused probability P_post (map)", lambda k: exr_prob(run_dir / "map" / "prob_post", k)),
        ("map renders", lambda k: _read_rgb(export_dir / "renders" / f"color_{frame_name(k, 'png')}")),
        ("rendered labels", lambda k: _read_rgb(export_dir / "renders" / f"label_{frame_name(k, 'png')}")),
        ("rendered depth", lambda k: _read_rgb(export_dir / "renders" / f"depth_{frame_name(k, 'png')}")),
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
        if p.name.startswith(".") or p.name in ("manifest.json", report_path.name):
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
    export_dir = Path(export_dir) if export_dir is not None else run_dir / "export"
    if export_summary is None:
        export_summary_m = _manifest(export_dir)
        summary = (export_summary_m or {}).get("summary", {})
    else:
        summary = export_summary
    source = ""
    try:
        source = json.loads((run_dir / "run.json").read_text()).get("source", "")
    except (OSError, json.JSONDecodeError):
        pass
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
    dyn_file = run_dir / "map" / "dynamic_objects.json"
    dynamic = json.loads(dyn_file.read_text()) if dyn_file.is_file() else []
    if dynamic:
        rep.table(["id", "class", "confirmed at keyframe", "Gaussians removed"],
                  [[d.get("id"), d.get("class"), d.get("confirmed_keyframe"), d.get("gaussians_removed")]
                   for d in dynamic])
    else:
        rep.paragraph("none", note=True)

    objects_file = export_dir / "objects" / "objects.json"
    if objects_file.is_file():
        table = json.loads(objects_file.read_text())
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

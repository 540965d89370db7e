"""What eval scores: the map the user gets (refine/gaussians.npz when the refine stage ran, else
map/gaussians.npz), rendered at the run's working resolution from the tracked poses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dlrecon.errors import DlreconError
from dlrecon.gaussians import rasterize
from dlrecon.io.artifacts import IngestArtifact, TrackArtifact, newest_map
from dlrecon.io.frames import FrameSet
from dlrecon.io.gaussians import TRAINABLE
from dlrecon.mapping.keyframes import camera_for


def exported_map(run_dir: Path) -> Path | None:
    """The newest static map of a run folder (refine before map), or None."""
    try:
        return newest_map(run_dir)
    except DlreconError:
        return None


def render_run(run_dir: Path, frames: list[int] | None = None) -> dict[int, np.ndarray]:
    """{frame index: uint8 RGB [H, W, 3]} of the exported map at each frame's tracked pose (default: every
    frame); {} when the run has no map or no poses yet."""
    return {f: color for f, (color, _) in render_run_alpha(run_dir, frames).items()}


def render_run_alpha(run_dir: Path, frames: list[int] | None = None) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """As `render_run`, with the render's accumulated opacity: {frame: (uint8 RGB [H, W, 3], float32 alpha [H, W])}."""
    run_dir = Path(run_dir)
    map_file, track, ingest = exported_map(run_dir), TrackArtifact.in_run(run_dir), IngestArtifact.in_run(run_dir)
    if map_file is None or not track.poses_file.is_file() or not (ingest.folder / ingest.INTRINSICS).is_file():
        return {}
    intr = FrameSet(ingest.folder).intrinsics
    poses = track.trajectory().poses
    g = np.load(map_file)
    t = {k: torch.from_numpy(np.asarray(g[k], np.float32)) for k in TRAINABLE}
    out = {}
    with torch.no_grad():
        for f in range(len(poses)) if frames is None else frames:
            if not len(t["means"]):
                out[f] = (np.zeros((intr.height, intr.width, 3), np.uint8), np.zeros((intr.height, intr.width), np.float32))
                continue
            r = rasterize(t["means"], t["log_scales"], t["quats"], t["opacity_logits"], t["colors"],
                          camera_for(np.asarray(poses[f], np.float64), intr))
            out[f] = ((np.clip(r.color.numpy(), 0.0, 1.0) * 255 + 0.5).astype(np.uint8), r.alpha.numpy())
    return out

"""What eval scores: the map the user gets (refine/gaussians.npz when the refine stage ran, else
map/gaussians.npz), rendered at the run's working resolution from the tracked poses."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from dlrecon.geometry.camera import Intrinsics
from dlrecon.gaussians import rasterize
from dlrecon.mapping.keyframes import camera_for


def exported_map(run_dir: Path) -> Path | None:
    """The newest static map of a run folder (refine before map), or None."""
    for stage in ("refine", "map"):
        f = Path(run_dir) / stage / "gaussians.npz"
        if f.is_file():
            return f
    return None


def render_run(run_dir: Path, frames: list[int] | None = None) -> dict[int, np.ndarray]:
    """{frame index: uint8 RGB [H, W, 3]} of the exported map at each frame's tracked pose (default: every
    frame); {} when the run has no map or no poses yet."""
    run_dir = Path(run_dir)
    map_file, poses_file = exported_map(run_dir), run_dir / "track" / "poses.npz"
    intr_file = run_dir / "ingest" / "intrinsics.json"
    if map_file is None or not poses_file.is_file() or not intr_file.is_file():
        return {}
    intr = Intrinsics.from_dict(json.loads(intr_file.read_text()))
    poses = np.load(poses_file)["poses"]
    g = np.load(map_file)
    t = {k: torch.from_numpy(np.asarray(g[k], np.float32)) for k in ("means", "log_scales", "quats", "opacity_logits",
                                                                      "colors")}
    out = {}
    with torch.no_grad():
        for f in range(len(poses)) if frames is None else frames:
            if not len(t["means"]):
                out[f] = np.zeros((intr.height, intr.width, 3), np.uint8)
                continue
            r = rasterize(t["means"], t["log_scales"], t["quats"], t["opacity_logits"], t["colors"],
                          camera_for(np.asarray(poses[f], np.float64), intr))
            out[f] = (np.clip(r.color.numpy(), 0.0, 1.0) * 255 + 0.5).astype(np.uint8)
    return out

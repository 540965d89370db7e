"""What a map renders where a mover stands in a frame (issue 22, "PSNR now"): the classes of those pixels.

- hole: the map renders little there (accumulated alpha below `hole_alpha`): background never seeded or removed;
- ghost: opaque, and the render is nearer the frame's own colour (the mover's) than the clean plate's, where the
  two differ by more than `differs` (mean absolute, in [0, 1]): Gaussians that carry the mover's colours;
- unseen (a ground-truth diagnostic): the background point behind the mover is in no other view free of every
  mover and of the static scene's own occluders: no view ever saw it, so no map can know it.
"""

from __future__ import annotations

import numpy as np

from dlrecon.eval.image import as_float
from dlrecon.geometry.camera import Intrinsics


def render_classes(render: np.ndarray, alpha: np.ndarray, frame: np.ndarray, clean: np.ndarray, mask: np.ndarray,
                   hole_alpha: float = 0.5, differs: float = 20 / 255) -> dict[str, np.ndarray]:
    """{"hole", "ghost"}: [M] bool over the M pixels of mask [H, W]. render, frame (the input, mover in it), clean
    (the clean plate): [H, W, 3] uint8 or float in [0, 1]; alpha: [H, W] the render's accumulated opacity."""
    mask = np.asarray(mask, bool)
    for name, a in (("render", render), ("frame", frame), ("clean", clean)):
        if np.shape(a)[:2] != mask.shape:
            raise ValueError(f"render_classes: {name} is {np.shape(a)}, mask {mask.shape}")
    r, f, c = as_float(render)[mask], as_float(frame)[mask], as_float(clean)[mask]
    hole = np.asarray(alpha)[mask] < hole_alpha
    to_frame, to_clean = np.abs(r - f).mean(1), np.abs(r - c).mean(1)
    ghost = ~hole & (np.abs(f - c).mean(1) > differs) & (to_frame < to_clean)
    return {"hole": hole, "ghost": ghost}


def free_view_counts(points: np.ndarray, views: list[tuple], intr: Intrinsics, tol: float = 0.03,
                     tol_abs: float = 0.02) -> np.ndarray:
    """[M] int: for world points [M, 3] of the static scene, the number of views that see each one free: in the
    image, in front, its depth within tol x depth + tol_abs (metres) of both the static scene's depth there (not
    behind a static occluder) and the view's own depth (no mover in front), and not on a mover's pixel.
    views: (c2w [4, 4], static depth [H, W], depth [H, W], mover mask [H, W] bool) per view, true poses and depths."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    count = np.zeros(len(points), np.int64)
    for c2w, static_depth, depth, movers in views:
        w2c = np.linalg.inv(c2w)
        p = points @ w2c[:3, :3].T + w2c[:3, 3]
        z = p[:, 2]
        ok = z > 1e-6
        zs = np.where(ok, z, 1.0)
        u = np.round(intr.fx * p[:, 0] / zs + intr.cx).astype(np.int64)
        v = np.round(intr.fy * p[:, 1] / zs + intr.cy).astype(np.int64)
        ok &= (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
        u, v = np.clip(u, 0, intr.width - 1), np.clip(v, 0, intr.height - 1)
        near = tol * z + tol_abs
        count += ok & (np.abs(static_depth[v, u] - z) < near) & (np.abs(depth[v, u] - z) < near) & ~movers[v, u]
    return count


def background_points(static_depth: np.ndarray, c2w: np.ndarray, intr: Intrinsics, mask: np.ndarray) -> np.ndarray:
    """[M, 3] world points of the static scene behind the pixels of mask [H, W] (static_depth [H, W], metres;
    c2w [4, 4] the true pose)."""
    v, u = np.nonzero(np.asarray(mask, bool))
    z = np.asarray(static_depth, np.float64)[v, u]
    cam = np.stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z], 1)
    return cam @ c2w[:3, :3].T + c2w[:3, 3]

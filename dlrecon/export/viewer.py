"""The report's interactive 3D view: the map's points, the removed objects and the camera path, in one HTML block.

`viewer_scene` subsamples a map into what the page needs (positions in the export's +Y-up frame,
8-bit colours, a point size from each Gaussian's extent), `viewer_html` returns the block: a
canvas, its check boxes, the scene as base64 in a JSON script element and the viewer itself
(viewer.js, ~250 lines, no network and no library: WebGL, or a 2D canvas where WebGL is missing).
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from dlrecon.export.frame import transform_points
from dlrecon.io.gaussians import GaussianArrays
from dlrecon.io.pictures import label_colors

VIEWER_JS = Path(__file__).with_name("viewer.js")
MIN_OPACITY = 0.3   # ours: fainter Gaussians are left out of the view (they read as noise as opaque points)


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def _points(gmap: GaussianArrays, m: np.ndarray, limit: int, rng: np.random.Generator) -> dict:
    """Positions [n*3] float32 (file frame), colours [n*3] uint8 and sizes [n] float32 (world diameter) of up to
    `limit` of the map's Gaussians at least MIN_OPACITY opaque, chosen at random."""
    idx = np.flatnonzero(gmap.opacity >= MIN_OPACITY)
    if len(idx) > limit:
        idx = np.sort(rng.choice(idx, limit, replace=False))
    pos = transform_points(m, gmap.means[idx]).astype(np.float32) if len(idx) else np.zeros((0, 3), np.float32)
    col = np.round(np.clip(gmap.colors[idx], 0, 1) * 255).astype(np.uint8)
    # a flat Gaussian shows its two larger axes: 2 sigma of their mean as the point's diameter
    two = np.sort(gmap.log_scales[idx], axis=1)[:, 1:] if len(idx) else np.zeros((0, 2), np.float32)
    size = (2.0 * np.exp(two.mean(1))).astype(np.float32)
    return {"pos": _b64(pos.ravel()), "col": _b64(col.ravel()), "size": _b64(size), "count": int(len(idx)),
            "_pos": pos}


def viewer_scene(gmap: GaussianArrays, poses_c2w: np.ndarray, file_from_world: np.ndarray,
                 removed: Optional[GaussianArrays] = None, names: Optional[dict[int, str]] = None,
                 max_points: int = 60000, seed: int = 0) -> dict:
    """The JSON scene of the view: the static map, each removed object (by label), the camera path [M, 3].

    file_from_world [4, 4]: the export's +Y-up frame (ExportFrame.file_from_world("y")); names: label -> class.
    """
    m = np.asarray(file_from_world, np.float64)
    rng = np.random.default_rng(seed)
    static = _points(gmap, m, max_points, rng)
    objects = []
    if removed is not None and len(removed):
        for label in np.unique(removed.label):
            part = removed.subset(removed.label == label)
            # in the object's palette colour (as map_semantic.ply): a removed object must stand out from the room
            tint = label_colors(np.array([label]))[0]
            part.colors[:] = 0.25 * part.colors + 0.75 * tint
            points = _points(part, m, max(1000, max_points // 4), rng)
            if points["count"]:
                name = f"{int(label)} {(names or {}).get(int(label), 'unknown')}"
                swatch = "#" + "".join(f"{int(round(v * 255)):02x}" for v in tint)
                objects.append({"id": int(label), "name": name, "swatch": swatch, **points})
    path = transform_points(m, np.asarray(poses_c2w, np.float64)[:, :3, 3]).astype(np.float32)
    pts = static["_pos"] if static["count"] else path
    center = np.median(pts, axis=0) if len(pts) else np.zeros(3)
    radius = float(np.percentile(np.linalg.norm(pts - center, axis=1), 80)) if len(pts) else 1.0
    start = path[0] - center if len(path) else np.array([0.0, 0.0, 1.0])
    for part in [static] + objects:
        part.pop("_pos")
    return {"map": static, "removed": objects, "path": _b64(path.ravel()), "center": [float(v) for v in center],
            "radius": max(radius, 1e-6), "yaw": float(np.degrees(np.arctan2(start[0], start[2])))}


def viewer_html(scene: dict, height: int = 560) -> str:
    """The view's HTML block (self-contained: the scene and the script are inline)."""
    data = json.dumps(scene, separators=(",", ":")).replace("</", "<\\/")
    counts = f"{scene['map']['count']} map points, {len(scene['removed'])} removed objects"
    return (f'<div id="dlrecon-viewer" style="position:relative">'
            f'<canvas style="width:100%;height:{height}px;display:block;background:#1f2126;cursor:grab"></canvas>'
            f'<div class="controls" style="display:flex;flex-wrap:wrap;gap:1em;margin:.4em 0"></div>'
            f'<p class="note">{html.escape(counts)}. Drag to turn, shift-drag (or right-drag) to pan, wheel to zoom; '
            f"+Y up, the floor levelled (export/frame.json). The camera path is orange, its start white.</p>"
            f'<script type="application/json" id="dlrecon-scene">{data}</script>'
            f"<script>{VIEWER_JS.read_text(encoding='utf-8')}</script></div>")


def removed_names(dynamic: Sequence[dict]) -> dict[int, str]:
    """label -> class from map/dynamic_objects.json entries."""
    return {int(d["id"]): str(d.get("class") or "unknown") for d in dynamic if "id" in d}

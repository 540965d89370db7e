"""Volumes of the moving and moved objects per frame (`dynamic_poses.json`) and point-in-volume tests.

File layout:
    {"timestamps": [N floats],
     "objects": {"<id>": {"class", "motion",
                          "frames": [{"aabb": [[xmin, ymin, zmin], [xmax, ymax, zmax]],
                                      "parts": [{"shape": "ellipsoid" | "box" | "cylinder",
                                                 "T": 4x4 part-to-world (row lists),
                                                 "size": radii | half extents [3], metres}]}]}}}
A part's volume in its own frame is |q / size|^2 <= 1 (ellipsoid), |q_k| <= size_k (box) or
hypot(q_x, q_y) <= size_0, |q_z| <= size_2 (cylinder; size = radius, radius, half height).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dlrecon.errors import DlreconError
from dlrecon.scenes.shapes import Box, Cylinder, Ellipsoid


def _part_record(prim) -> dict:
    T = np.eye(4)
    T[:3, :3] = prim.rot
    T[:3, 3] = prim.centre
    if isinstance(prim, Ellipsoid):
        shape, size = "ellipsoid", prim.radii
    elif isinstance(prim, Box):
        shape, size = "box", prim.half
    elif isinstance(prim, Cylinder):
        shape, size = "cylinder", prim.size
    else:
        raise TypeError(f"no volume record for {type(prim).__name__}")
    return {"shape": shape, "T": np.round(T, 6).tolist(), "size": np.round(size, 6).tolist()}


def dynamic_records(scene) -> dict:
    """The `dynamic_poses.json` content for a Scene (see module docstring)."""
    objects = {}
    for mover in scene.movers:
        obj = scene.objects[mover.obj_id]
        objects[str(mover.obj_id)] = {"class": obj.cls, "motion": obj.motion, "frames": []}
    for i in range(scene.frames):
        per = {}
        for prim in scene.dynamic_prims(i):
            per.setdefault(prim.obj_id, []).append(prim)
        for oid, prims in per.items():
            corners = np.concatenate([p.corners() for p in prims])
            objects[str(oid)]["frames"].append({
                "aabb": [np.round(corners.min(0), 6).tolist(), np.round(corners.max(0), 6).tolist()],
                "parts": [_part_record(p) for p in prims]})
    return {"timestamps": [round(1.0 + i / scene.fps, 6) for i in range(scene.frames)], "objects": objects}


def load_dynamic(scene_dir_or_data) -> dict:
    """Accept a scene folder, a path to dynamic_poses.json, or the already loaded dict."""
    if isinstance(scene_dir_or_data, dict):
        return scene_dir_or_data
    path = Path(scene_dir_or_data)
    if path.is_dir():
        path = path / "dynamic_poses.json"
    if not path.is_file():
        raise DlreconError(f"no dynamic_poses.json at {path}")
    return json.loads(path.read_text())


def _inside_part(points: np.ndarray, part: dict, margin: float) -> np.ndarray:
    T = np.asarray(part["T"], float)
    size = np.asarray(part["size"], float) + margin
    q = (points - T[:3, 3]) @ T[:3, :3]
    if part["shape"] == "ellipsoid":
        return np.einsum("ij,ij->i", q / size, q / size) <= 1.0
    if part["shape"] == "cylinder":  # size: radius, radius, half height (local z is the axis)
        return (np.hypot(q[:, 0], q[:, 1]) <= size[0]) & (np.abs(q[:, 2]) <= size[2])
    return np.all(np.abs(q) <= size, axis=1)


def points_inside_dynamic(points: np.ndarray, scene_dir_or_data, frame: int | None = None,
                          margin: float = 0.02) -> np.ndarray:
    """Which world points [N, 3] (metres) lie inside a moving or moved object's volume.

    frame=None: inside any such object at any frame of the sequence; else at that frame index.
    margin (metres) inflates every part (radii / half extents). Returns bool [N].
    """
    points = np.asarray(points, float).reshape(-1, 3)
    data = load_dynamic(scene_dir_or_data)
    inside = np.zeros(len(points), bool)
    for obj in data["objects"].values():
        frames = obj["frames"] if frame is None else [obj["frames"][frame]]
        for rec in frames:
            lo = np.asarray(rec["aabb"][0]) - margin
            hi = np.asarray(rec["aabb"][1]) + margin
            cand = np.nonzero(~inside & np.all((points >= lo) & (points <= hi), axis=1))[0]
            if cand.size == 0:
                continue
            hit = np.zeros(cand.size, bool)
            for part in rec["parts"]:
                hit |= _inside_part(points[cand], part, margin)
            inside[cand[hit]] = True
    return inside

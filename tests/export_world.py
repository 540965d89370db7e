"""A box room with known geometry, as a Gaussian map, and a run folder of fake earlier stages around it.

Room: x in [-2, 2], y in [-1.25, 1.25] (y down, the floor at y = +1.25), z in [-2, 2];
inside it a table box and a chair box standing on the floor. Every surface carries
flat, nearly opaque Gaussians (thin axis along the normal) on a regular grid.
Labels: 1 wall, 2 floor, 3 table, 7 chair, 0 ceiling (no object).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from dlrecon.geometry.camera import Intrinsics
from dlrecon.io.artifacts import frame_name
from dlrecon.io.exr import write_exr
from dlrecon.io.gaussians import GaussianArrays, write_gaussians
from pipelines.runner import RunFolder, Stage

ROOM_LO = np.array([-2.0, -1.25, -2.0])
ROOM_HI = np.array([2.0, 1.25, 2.0])
# object id -> (class, centre, half extents)
BOXES = {3: ("table", np.array([0.9, 0.85, 0.9]), np.array([0.35, 0.4, 0.3])),
         7: ("chair", np.array([-0.9, 0.95, 0.8]), np.array([0.25, 0.3, 0.25]))}
OBJECTS = {"1": {"class": "wall"}, "2": {"class": "floor"}, "3": {"class": "table"}, "7": {"class": "chair"},
           "9": {"class": "person"}}


def _quat_wxyz_for_normal(normal: np.ndarray) -> np.ndarray:
    """The (w, x, y, z) rotation that takes the local z axis to `normal`."""
    rot, _ = Rotation.align_vectors([normal], [[0.0, 0.0, 1.0]])
    x, y, z, w = rot.as_quat()
    return np.array([w, x, y, z])


def _face(center: np.ndarray, u: np.ndarray, v: np.ndarray, su: float, sv: float, spacing: float):
    """Grid points on the rectangle center + a u + b v, |a| <= su, |b| <= sv."""
    a = np.arange(-su + spacing / 2, su, spacing)
    b = np.arange(-sv + spacing / 2, sv, spacing)
    aa, bb = np.meshgrid(a, b, indexing="ij")
    return center + aa.reshape(-1, 1) * u + bb.reshape(-1, 1) * v, aa.ravel(), bb.ravel()


def _box_faces(c: np.ndarray, h: np.ndarray, inward: bool, skip_bottom: bool):
    """(centre, normal, u, v, half_u, half_v) of the six faces of an axis-aligned box."""
    faces = []
    eye = np.eye(3)
    for axis in range(3):
        for sign in (-1.0, 1.0):
            if skip_bottom and axis == 1 and sign > 0:  # y down: +y is the face on the floor
                continue
            n = sign * eye[axis]
            u_ax, v_ax = [a for a in range(3) if a != axis]
            faces.append((c + n * h[axis], -n if inward else n, eye[u_ax], eye[v_ax], h[u_ax], h[v_ax], axis, sign))
    return faces


def box_room(spacing: float = 0.06, seed: int = 0) -> GaussianArrays:
    """The room and its two boxes as Gaussians (about 72 m^2 / spacing^2 of them)."""
    rng = np.random.default_rng(seed)
    parts = []
    room_c, room_h = (ROOM_LO + ROOM_HI) / 2, (ROOM_HI - ROOM_LO) / 2
    surfaces = [(f, 0) for f in _box_faces(room_c, room_h, inward=True, skip_bottom=False)]
    surfaces += [(f, oid) for oid, (_, c, h) in BOXES.items() for f in _box_faces(c, h, False, True)]
    for (c, n, u, v, su, sv, axis, sign), oid in surfaces:
        pts, a, b = _face(c, u, v, su, sv, spacing)
        if oid:
            label = oid
        elif axis == 1:
            label = 2 if sign > 0 else 0  # floor (+y, down) / ceiling
        else:
            label = 1
        checker = ((np.floor(a / 0.25) + np.floor(b / 0.25)) % 2)[:, None]
        base = rng.uniform(0.2, 0.8, 3)
        colors = np.clip(base * (0.6 + 0.4 * checker), 0, 1)
        m = len(pts)
        parts.append(dict(
            means=pts, log_scales=np.log(np.tile([0.75 * spacing, 0.75 * spacing, 0.1 * spacing], (m, 1))),
            quats=np.tile(_quat_wxyz_for_normal(n), (m, 1)), opacity_logits=np.full(m, 4.0),
            colors=colors, prob=rng.uniform(0, 0.2, m), label=np.full(m, label), created_kf=rng.integers(0, 5, m)))
    return GaussianArrays(**{k: np.concatenate([p[k] for p in parts]) for k in parts[0]})


def surface_distance(points: np.ndarray) -> np.ndarray:
    """Distance [M] of points [M, 3] to the nearest true surface (room walls or a box)."""
    room_c, room_h = (ROOM_LO + ROOM_HI) / 2, (ROOM_HI - ROOM_LO) / 2
    d = np.abs(np.abs(points - room_c) - room_h).min(1)
    inside = (np.abs(points - room_c) <= room_h).all(1)
    d = np.where(inside, (room_h - np.abs(points - room_c)).min(1), d)
    for _, c, h in BOXES.values():
        q = np.abs(points - c) - h
        sdf = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
        d = np.minimum(d, np.abs(sdf))
    return d


def box_distance(points: np.ndarray, oid: int) -> np.ndarray:
    """Distance [M] of points [M, 3] to the surface of box `oid`."""
    _, c, h = BOXES[oid]
    q = np.abs(points - c) - h
    return np.abs(np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0))


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world [4, 4] (OpenCV: x right, y down, z forward) at `eye` looking at `target`, y-down up vector."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


def room_poses(n: int = 8) -> np.ndarray:
    """n camera-to-world poses [n, 4, 4] circling the room's centre, looking outwards and slightly down."""
    poses = []
    for i in range(n):
        a = 2 * np.pi * i / n
        eye = np.array([0.4 * np.cos(a), -0.2, 0.4 * np.sin(a)])
        target = eye + np.array([np.cos(a + 0.6), 0.35, np.sin(a + 0.6)])
        poses.append(look_at(eye, target))
    return np.array(poses)


def room_intrinsics(width: int = 96, height: int = 72) -> Intrinsics:
    f = 0.5 * width / np.tan(np.radians(75) / 2)
    return Intrinsics(f, f * 1.01, (width - 1) / 2 + 0.7, (height - 1) / 2 - 0.4, width, height, "dataset")


@dataclass
class World:
    gmap: GaussianArrays
    poses: np.ndarray
    intrinsics: Intrinsics
    keyframes: np.ndarray


def make_world(spacing: float = 0.06, frames: int = 8, width: int = 96, height: int = 72) -> World:
    return World(box_room(spacing), room_poses(frames), room_intrinsics(width, height), np.arange(0, frames, 2))


def _write_png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else img)


def fake_stages(world: World) -> list[Stage]:
    """Stand-ins for ingest, precompute, track and map that write the world's artifacts in the documented layout."""
    from dlrecon.export.views import render_views

    n = len(world.poses)
    k = world.intrinsics
    renders = list(render_views(world.gmap, world.poses, k))

    def ingest(ctx):
        for i, v in enumerate(renders):
            _write_png(ctx.out / "frames" / frame_name(i, "png"), np.round(v.color * 255).astype(np.uint8))
        stamps = [1.0 + i / 10 for i in range(n)]
        (ctx.out / "frames.json").write_text(json.dumps({"count": n, "width": k.width, "height": k.height,
                                                         "timestamps": stamps, "names": [f"{i}.png" for i in range(n)]}))
        (ctx.out / "intrinsics.json").write_text(json.dumps(k.to_dict()))
        np.savez(ctx.out / "gt_poses.npz", poses=world.poses, valid=np.ones(n, bool), timestamps=np.array(stamps))
        return {"frames": n, "ground_truth": True}

    def precompute(ctx):
        for i, v in enumerate(renders):
            _write_png(ctx.out / "labels" / frame_name(i, "png"), v.label.astype(np.uint16))
        (ctx.out / "objects.json").write_text(json.dumps(OBJECTS))

    def track(ctx):
        stamps = np.array([1.0 + i / 10 for i in range(n)])
        np.savez(ctx.out / "poses.npz", poses=world.poses, timestamps=stamps, keyframes=world.keyframes, metric=True)
        (ctx.out / "prob").mkdir()
        for kf in world.keyframes:
            yy, xx = np.mgrid[0:k.height, 0:k.width]
            write_exr(ctx.out / "prob" / frame_name(int(kf), "exr"),
                      {"P": ((xx * 7 + yy * 3 + int(kf)) % 97 / 96.0).astype(np.float32)})

    def mapping(ctx):
        write_gaussians(ctx.out / "gaussians.npz", world.gmap)
        (ctx.out / "dynamic_objects.json").write_text(json.dumps(
            [{"id": 9, "class": "person", "confirmed_keyframe": 2, "gaussians_removed": 1234}]))
        (ctx.out / "prob_post").mkdir()
        for kf in world.keyframes:
            write_exr(ctx.out / "prob_post" / frame_name(int(kf), "exr"),
                      {"P": np.full((k.height, k.width), 0.25 + 0.01 * int(kf), np.float32)})

    return [Stage("ingest", (), ("ingest",), ingest), Stage("precompute", ("ingest",), ("precompute",), precompute),
            Stage("track", ("ingest", "precompute"), ("track",), track),
            Stage("map", ("ingest", "precompute", "track"), ("map",), mapping)]


def make_run(run_dir: Path, world: World, source: Path) -> tuple[RunFolder, list[Stage]]:
    """A run folder whose ingest..map stages are done (through the real runner) with the world's artifacts."""
    from dlrecon.config import Config
    from pipelines import export

    stages = fake_stages(world)
    stages.append(export.make_stage(s.name for s in stages))
    folder = RunFolder(run_dir, stages)
    folder.create()
    config = Config()
    with folder.lock():
        folder.set_source(source)
        folder.save_config(config)
        for stage in stages[:-1]:
            folder.run_stage(stage, config)
    return folder, stages

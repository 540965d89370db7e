"""The generated room: layout, presets, animated objects (walkers, a carried box), camera path.

World frame: metres, z up, floor at z = 0, room centre at x = y = 0. Camera poses are
camera-to-world 4x4 with OpenCV camera axes (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dlrecon.errors import DlreconError
from dlrecon.scenes import textures as tx
from dlrecon.scenes.shapes import Box, Ellipsoid, RoomShell, rot_y, rot_z

PRESETS = ("walk", "moved_box", "crowd", "static")
PATHS = ("arc", "handheld", "walk", "fast")  # camera path presets; "arc" is the original path
WORLDS = ("room", "hall")  # "room": the original textured room; "hall": see dlrecon/scenes/hall.py
ROOM_LO = np.array([-3.5, -3.0, 0.0])
ROOM_HI = np.array([3.5, 3.0, 2.7])
LIGHT_POS = np.array([0.3, 0.2, 2.55])  # point light under the ceiling, metres
GOLDEN = 0.6180339887


@dataclass
class SceneObject:
    obj_id: int
    cls: str
    motion: str  # "static" | "moving" | "moved"


@dataclass
class LoopPath:
    """A closed floor path (ellipse) walked at constant speed; direction +1 or -1."""

    centre: tuple[float, float]
    radii: tuple[float, float]
    speed: float  # m/s
    phase: float  # radians at t = 0
    direction: float = 1.0

    def __post_init__(self):
        a = np.linspace(0.0, 2 * np.pi, 2049)
        pts = np.stack([self.centre[0] + self.radii[0] * np.cos(a), self.centre[1] + self.radii[1] * np.sin(a)], 1)
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        self._angles = a
        self._arclen = np.concatenate([[0.0], np.cumsum(seg)])

    def at(self, t: float):
        """(x, y) position and heading (radians) at time t seconds."""
        perimeter = self._arclen[-1]
        s0 = np.interp(self.phase % (2 * np.pi), self._angles, self._arclen)
        s = (s0 + self.direction * self.speed * t) % perimeter
        a = np.interp(s, self._arclen, self._angles)
        pos = np.array([self.centre[0] + self.radii[0] * np.cos(a), self.centre[1] + self.radii[1] * np.sin(a)])
        tangent = np.array([-self.radii[0] * np.sin(a), self.radii[1] * np.cos(a)]) * self.direction
        return pos, float(np.arctan2(tangent[1], tangent[0]))


class Walker:
    """A person of ellipsoids (torso, head, two legs, two arms) walking a LoopPath, never stopping."""

    STRIDE_M = 1.3  # distance covered by one full gait cycle

    def __init__(self, obj_id: int, path: LoopPath, rng: np.random.Generator, hue: float, height: float = 1.0):
        self.obj_id = obj_id
        self.path = path
        self.scale = height
        self.shirt = tx.clothing(rng, hue, stripes=True)
        self.trousers = tx.clothing(rng, hue + 0.5, stripes=False)
        self.head = tx.skin(rng, hue)

    def parts(self, t: float) -> list[Ellipsoid]:
        pos, heading = self.path.at(t)
        s = self.scale
        swing = 0.45 * np.sin(2 * np.pi * self.path.speed * t / self.STRIDE_M)
        body = rot_z(heading)
        base = np.array([pos[0], pos[1], 0.0])
        bob = 0.02 * np.abs(np.cos(2 * np.pi * self.path.speed * t / self.STRIDE_M))

        def world(local):
            return base + body @ (np.asarray(local, float) * s)

        out = []
        for side, sign in ((0.1, 1.0), (-0.1, -1.0)):  # legs swing in opposite phase
            rot = body @ rot_y(sign * swing)
            hip = world([0.0, side, 0.88 + bob])
            out.append(Ellipsoid(hip + rot @ np.array([0, 0, -0.43 * s]), rot, np.array([0.085, 0.085, 0.44]) * s,
                                 self.obj_id, self.trousers, uv_offset=side))
        for side, sign in ((0.27, -1.0), (-0.27, 1.0)):  # arms opposite to the legs
            rot = body @ rot_y(sign * 0.7 * swing)
            shoulder = world([0.0, side, 1.42 + bob])
            out.append(Ellipsoid(shoulder + rot @ np.array([0, 0, -0.3 * s]), rot, np.array([0.06, 0.06, 0.32]) * s,
                                 self.obj_id, self.shirt, uv_offset=side))
        out.append(Ellipsoid(world([0.0, 0.0, 1.17 + bob]), body, np.array([0.14, 0.22, 0.33]) * s,
                             self.obj_id, self.shirt))
        out.append(Ellipsoid(world([0.02, 0.0, 1.63 + bob]), body, np.array([0.1, 0.09, 0.12]) * s,
                             self.obj_id, self.head))
        return out


def smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


class CarriedBox:
    """A box that rests, is carried along a smooth lifted arc between t_start and t_end, then rests again."""

    def __init__(self, obj_id: int, rng, hue: float, start, end, half, yaw0: float, yaw1: float,
                 t_start: float, t_end: float, lift: float = 0.4):
        self.obj_id = obj_id
        self.start, self.end = np.asarray(start, float), np.asarray(end, float)
        self.half = np.asarray(half, float)
        self.yaw0, self.yaw1 = yaw0, yaw1
        self.t_start, self.t_end, self.lift = t_start, t_end, lift
        self.texture = tx.cardboard(rng, hue)

    def parts(self, t: float) -> list[Box]:
        s = smoothstep((t - self.t_start) / (self.t_end - self.t_start))
        centre = self.start + (self.end - self.start) * s
        centre[2] += self.lift * np.sin(np.pi * s)
        yaw = self.yaw0 + (self.yaw1 - self.yaw0) * s
        return [Box(centre, rot_z(yaw), self.half, self.obj_id, self.texture)]


def look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world 4x4, OpenCV axes, z towards the target, image up close to world +z."""
    z = target - position
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = position
    return pose


def camera_pose(s: float) -> np.ndarray:
    """Camera at normalised time s in [0, 1]: a 90 degree arc of radius 2.3 m (3.6 m of travel)
    through the south-west of the room, looking at a target that drifts around the centre
    (yaw and pitch both change)."""
    ang = np.deg2rad(200.0 + 90.0 * s)
    pos = np.array([2.3 * np.cos(ang), 2.3 * np.sin(ang), 1.45 + 0.15 * np.sin(1.6 * np.pi * s)])
    target = np.array([0.5 * np.sin(2 * np.pi * s) + 0.3, 0.4 * np.cos(1.5 * np.pi * s) + 0.3,
                       0.85 + 0.3 * np.sin(np.pi * s)])
    return look_at(pos, target)


def _rot_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation [3, 3] about a unit axis by angle radians."""
    k = np.asarray(axis, float)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def _shake(t: float, seed: int, amp: float, freqs=(0.7, 1.3, 2.1, 3.4)) -> np.ndarray:
    """A smooth pseudo-random signal [3] in [-amp, amp] at time t seconds: sums of sines with seeded phases."""
    phases = np.random.default_rng([seed, 11]).uniform(0, 2 * np.pi, (3, len(freqs)))
    w = np.array([1.0, 0.6, 0.35, 0.2])[: len(freqs)]
    return amp * (w[None] * np.sin(2 * np.pi * np.asarray(freqs)[None] * t + phases)).sum(1) / w.sum()


def path_pose(path: str, s: float, t: float, seed: int) -> np.ndarray:
    """Camera-to-world pose of a path preset at normalised time s in [0, 1] and t seconds.

    handheld: the arc plus hand shake (position +-1.2 cm, rotation +-1.2 degrees, 0.7-3.4 Hz).
    walk: the arc walked on foot: 1.8 steps/s with 3 cm of vertical bob, 2 cm of sway, 2.5 degrees of yaw sway.
    fast: a 150 degree arc (5.9 m) covered in bursts (speed 0.15x to 1.85x its mean), with the view
        swinging +-40 degrees in yaw (2.4 s period, up to 105 deg/s) and +-10 degrees in pitch.
    """
    if path == "handheld":
        pose = camera_pose(s)
        pose[:3, 3] += _shake(t, seed, 0.012)
        rv = np.deg2rad(_shake(t + 17.0, seed + 1, 1.2))
        pose[:3, :3] = pose[:3, :3] @ _rot_axis(rv / (np.linalg.norm(rv) + 1e-12), float(np.linalg.norm(rv)))
        return pose
    if path == "walk":
        pose = camera_pose(s)
        phase = 2 * np.pi * 1.8 * t  # one step per half period of the bob
        right = pose[:3, 0]
        pose[:3, 3] += np.array([0, 0, 0.03 * (np.abs(np.sin(phase / 2)) - 0.5)]) + 0.02 * np.sin(phase / 4) * right
        pose[:3, :3] = _rot_axis(np.array([0.0, 0.0, 1.0]), np.deg2rad(2.5) * np.sin(phase / 4 + 0.5)) @ pose[:3, :3]
        return pose
    if path == "fast":
        n = 4.0  # bursts over the sequence
        u = s + 0.85 * np.sin(2 * np.pi * n * s) / (2 * np.pi * n)  # monotonic: du/ds in [0.15, 1.85]
        ang = np.deg2rad(185.0 + 150.0 * u)
        pos = np.array([2.3 * np.cos(ang), 2.3 * np.sin(ang), 1.4 + 0.2 * np.sin(2.2 * np.pi * u)])
        target = np.array([0.3 + 0.4 * np.sin(2 * np.pi * u), 0.3, 0.9])
        pose = look_at(pos, target)
        ph = np.random.default_rng([seed, 12]).uniform(0, 2 * np.pi, 2)
        yaw = np.deg2rad(40.0) * np.sin(2 * np.pi * t / 2.4 + ph[0])
        pitch = np.deg2rad(10.0) * np.sin(2 * np.pi * t / 3.1 + ph[1])
        pose[:3, :3] = _rot_axis(np.array([0.0, 0.0, 1.0]), yaw) @ pose[:3, :3] @ _rot_axis(np.array([1.0, 0, 0]), pitch)
        return pose
    raise DlreconError(f"unknown camera path {path!r}; choose one of {', '.join(PATHS)}")


@dataclass
class Scene:
    """Everything needed to render frame i; built by `build_scene`."""

    preset: str
    width: int
    height: int
    frames: int
    fps: float
    seed: int
    K: np.ndarray  # [3, 3] pixels
    static_prims: list
    movers: list  # Walker | CarriedBox
    objects: dict[int, SceneObject]
    light: np.ndarray = field(default_factory=lambda: LIGHT_POS.copy())
    path: str = "arc"  # one of PATHS
    path_seed: int = 0  # phases of the handheld shake and of the fast path's turns
    light_rgb: np.ndarray | None = None  # [3] colour of the light; None: white (the original shading, bit for bit)
    world: str = "room"

    def time(self, i: int) -> float:
        return i / self.fps

    def camera(self, i: int) -> np.ndarray:
        return self.camera_at(float(i))

    def camera_at(self, f: float) -> np.ndarray:
        """Camera-to-world pose at a (fractional) frame index f: sub-frame times serve motion blur and
        rolling shutter."""
        s = f / max(self.frames - 1, 1)
        if self.path == "arc":
            return camera_pose(s)
        return path_pose(self.path, s, f / self.fps, self.path_seed)

    def dynamic_prims(self, i: int) -> list:
        out = []
        for m in self.movers:
            out.extend(m.parts(self.time(i)))
        return out

    def dynamic_prims_at(self, t: float) -> list:
        """The movers' primitives at time t seconds."""
        out = []
        for m in self.movers:
            out.extend(m.parts(t))
        return out


def intrinsics(width: int, height: int, fov_deg: float | None = None) -> np.ndarray:
    """Pinhole K, square pixels, centre at the image middle. fov_deg: horizontal field of view in degrees;
    None: fx = fy = 0.8 W (the original camera, 64.0 degrees)."""
    f = 0.8 * width if fov_deg is None else 0.5 * width / np.tan(np.deg2rad(fov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def _furniture(add, rng, hue_of):
    """Static furniture: tables (top + legs), shelves (sides, back, boards), boxes. Positions in metres."""

    def table(cls, centre_xy, size_xy, height, yaw):
        oid = add(cls, "static")
        tex = tx.wood(rng, hue_of(oid))
        r = rot_z(yaw)
        c = np.array([centre_xy[0], centre_xy[1], 0.0])
        top_t = 0.04
        parts = [Box(c + [0, 0, height - top_t / 2], r, np.array([size_xy[0] / 2, size_xy[1] / 2, top_t / 2]), oid, tex)]
        for sx in (-1, 1):
            for sy in (-1, 1):
                off = r @ np.array([sx * (size_xy[0] / 2 - 0.06), sy * (size_xy[1] / 2 - 0.06), 0.0])
                parts.append(Box(c + off + [0, 0, (height - top_t) / 2], r, np.array([0.03, 0.03, (height - top_t) / 2]),
                                 oid, tex, uv_offset=0.3 * (sx + 2 * sy)))
        return parts

    def shelf(centre_xy, size, yaw, boards=4):
        oid = add("shelf", "static")
        tex = tx.wood(rng, hue_of(oid))
        r = rot_z(yaw)
        w, d, h = size
        c = np.array([centre_xy[0], centre_xy[1], 0.0])
        th = 0.025
        parts = []
        for sx in (-1, 1):
            parts.append(Box(c + r @ np.array([sx * (w / 2 - th / 2), 0, h / 2]), r, np.array([th / 2, d / 2, h / 2]), oid, tex))
        parts.append(Box(c + r @ np.array([0, d / 2 - th / 2, h / 2]), r, np.array([w / 2, th / 2, h / 2]), oid, tex, 0.5))
        for k in range(boards):
            z = th / 2 + k * (h - th) / (boards - 1)
            parts.append(Box(c + r @ np.array([0, 0, z]), r, np.array([w / 2 - th, d / 2, th / 2]), oid, tex, 0.2 * k))
        return parts

    def box(centre, half, yaw):
        oid = add("box", "static")
        return [Box(np.asarray(centre, float), rot_z(yaw), np.asarray(half, float), oid, tx.cardboard(rng, hue_of(oid)))]

    prims = []
    prims += table("table", (1.9, 1.9), (1.2, 0.7), 0.75, 0.2)
    prims += table("table", (-1.6, 1.95), (1.0, 0.6), 0.72, -0.3)
    prims += shelf((0.3, 2.8), (1.4, 0.38, 1.8), 0.0)
    prims += shelf((3.28, -0.4), (1.2, 0.38, 1.6), -np.pi / 2, boards=5)
    prims += box((2.7, 0.9, 0.25), (0.3, 0.25, 0.25), 0.5)
    prims += box((-2.9, 0.9, 0.2), (0.25, 0.3, 0.2), -0.2)
    prims += box((-2.9, 0.95, 0.55), (0.18, 0.18, 0.15), 0.3)
    prims += box((2.0, 1.8, 0.75 + 0.11), (0.12, 0.15, 0.11), 0.9)
    prims += box((2.8, -2.3, 0.3), (0.35, 0.3, 0.3), 0.15)
    # shelf contents: a few small boxes on the boards (same shelf-side objects get own ids)
    prims += box((0.0, 2.82, 0.025 + 0.59 + 0.1), (0.14, 0.12, 0.1), 0.0)
    prims += box((0.6, 2.8, 0.025 + 1.18 + 0.12), (0.12, 0.12, 0.12), 0.1)
    return prims


def _walker_paths(preset: str, rng) -> list[LoopPath]:
    def jitter() -> float:
        return float(rng.uniform(-0.3, 0.3))

    if preset in ("walk", "moved_box"):
        return [LoopPath((0.6, 0.5), (1.2, 0.8), speed=0.8, phase=np.pi + jitter())]
    if preset == "crowd":
        return [
            LoopPath((0.4, 0.4), (1.3, 0.9), speed=0.85, phase=np.pi + jitter()),
            LoopPath((0.3, 0.3), (0.6, 0.5), speed=0.7, phase=0.0 + jitter(), direction=-1.0),
            LoopPath((0.0, -0.2), (1.6, 1.45), speed=0.9, phase=4.0 + jitter(), direction=-1.0),
            LoopPath((0.2, 0.0), (1.6, 1.45), speed=0.9, phase=2.5 + jitter()),
            LoopPath((0.6, 0.5), (1.0, 0.75), speed=0.75, phase=1.0 + jitter(), direction=-1.0),
        ]
    return []


class ObjectTable:
    """The instances of a scene in order of creation (ids 1, 2, ...), each with a base hue: golden-ratio
    spacing from hue0 gives every object a distinct one."""

    def __init__(self, hue0: float):
        self.hue0 = hue0
        self.objects: dict[int, SceneObject] = {}

    def add(self, cls: str, motion: str) -> int:
        oid = len(self.objects) + 1
        self.objects[oid] = SceneObject(oid, cls, motion)
        return oid

    def hue_of(self, oid: int) -> float:
        return (self.hue0 + oid * GOLDEN) % 1.0


def walkers(preset: str, rng: np.random.Generator, table: ObjectTable) -> list:
    """The preset's walkers (class "person", moving), each on its loop, with ids from table."""
    out = []
    for loop in _walker_paths(preset, rng):
        oid = table.add("person", "moving")
        out.append(Walker(oid, loop, rng, table.hue_of(oid), height=float(rng.uniform(0.93, 1.07))))
    return out


def build_scene(preset: str, width: int = 320, height: int = 240, frames: int = 100, fps: float = 15.0,
                seed: int = 0, world: str = "room", path: str = "arc", fov_deg: float | None = None) -> Scene:
    """Build the world, its furniture and the preset's moving objects, seeded and deterministic.

    world: one of WORLDS; path: one of PATHS; fov_deg: horizontal field of view (None: 64 degrees)."""
    if preset not in PRESETS:
        raise DlreconError(f"unknown scene preset {preset!r}; choose one of {', '.join(PRESETS)}")
    if width < 8 or height < 8 or frames < 1 or fps <= 0:
        raise DlreconError("scene size must be at least 8x8 with >= 1 frame and fps > 0")
    if path not in PATHS:
        raise DlreconError(f"unknown camera path {path!r}; choose one of {', '.join(PATHS)}")
    if world not in WORLDS:
        raise DlreconError(f"unknown world {world!r}; choose one of {', '.join(WORLDS)}")
    if fov_deg is not None and not 10.0 <= fov_deg <= 150.0:
        raise DlreconError(f"field of view must lie in 10..150 degrees, got {fov_deg}")
    if world != "room":
        from dlrecon.scenes.hall import build_hall
        return build_hall(preset, width, height, frames, fps, seed, path, fov_deg)
    rng = np.random.default_rng(seed)
    table = ObjectTable(float(rng.random()))
    objects, add, hue_of = table.objects, table.add, table.hue_of

    size = ROOM_HI - ROOM_LO
    face_ids, face_tex = [], []
    for name, w_m, h_m in (("wall", size[1], size[2]), ("wall", size[1], size[2]), ("wall", size[0], size[2]),
                           ("wall", size[0], size[2]), ("floor", size[0], size[1]), ("ceiling", size[0], size[1])):
        oid = add(name, "static")
        face_ids.append(oid)
        if name == "wall":
            face_tex.append(tx.wall_paper(rng, w_m, h_m, hue_of(oid), n_posters=int(rng.integers(1, 4))))
        elif name == "floor":
            face_tex.append(tx.floor_tiles(rng, w_m, h_m, hue_of(oid)))
        else:
            face_tex.append(tx.ceiling_panels(rng, w_m, h_m, hue_of(oid)))
    static = [RoomShell(ROOM_LO.copy(), ROOM_HI.copy(), face_ids, face_tex)]
    static += _furniture(add, rng, hue_of)

    movers = walkers(preset, rng, table)
    duration = frames / fps
    if preset == "moved_box":
        oid = add("box", "moved")
        movers.append(CarriedBox(oid, rng, hue_of(oid), start=(1.6, 1.75, 0.75 + 0.15), end=(-0.5, 1.9, 0.15),
                                 half=(0.2, 0.15, 0.15), yaw0=0.2, yaw1=-0.6,
                                 t_start=0.3 * duration, t_end=0.62 * duration))
    return Scene(preset, width, height, frames, fps, seed, intrinsics(width, height, fov_deg), static, movers, objects,
                 path=path, path_seed=seed)

"""Analytic ray-cast primitives: the room shell (seen from inside), oriented boxes, ellipsoids.

All rays of one view share the camera centre `origin` [3]; directions `dirs` [M, 3] are
world-frame and not normalised (their camera-frame z is 1), so the hit parameter t is the
z-depth in metres. Each primitive answers `hit` (t, inf on a miss) and `surface` (normal,
albedo and instance id at given hit points); `corners` bound it for screen-space culling.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dlrecon.scenes.textures import Texture

EPS_T = 1e-4  # metres; hits closer than this are ignored


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _box_corners(centre: np.ndarray, rot: np.ndarray, half: np.ndarray) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    return centre[None] + (signs * half[None]) @ rot.T


@dataclass
class RoomShell:
    """Axis-aligned room seen from inside; faces: 0 x-lo, 1 x-hi, 2 y-lo, 3 y-hi, 4 floor, 5 ceiling."""

    lo: np.ndarray  # [3] metres
    hi: np.ndarray  # [3] metres
    ids: list[int]  # [6] instance id per face
    textures: list[Texture]  # [6]

    def corners(self) -> np.ndarray | None:
        return None  # always covers the whole view

    def hit(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = np.where(dirs > 0, self.hi.astype(np.float32), self.lo.astype(np.float32))
            t = (bound - origin.astype(np.float32)) / dirs
        t = np.where(np.isfinite(t) & (t > 0), t, np.inf)
        return t.min(axis=-1)

    def surface(self, points: np.ndarray, dirs: np.ndarray):
        lo, hi = self.lo.astype(np.float32), self.hi.astype(np.float32)
        # distances to the 6 faces in face order (x-lo, x-hi, y-lo, y-hi, z-lo, z-hi)
        dist = np.abs(np.stack([points - lo[None], points - hi[None]], axis=2)).reshape(len(points), 6)
        face = dist.argmin(axis=1)
        normal = np.zeros_like(points)
        albedo = np.empty_like(points)
        ids = np.empty(len(points), np.int32)
        size = self.hi - self.lo
        for f in range(6):
            sel = np.nonzero(face == f)[0]
            if sel.size == 0:
                continue
            axis, side = f // 2, f % 2
            normal[sel, axis] = -1.0 if side else 1.0  # pointing into the room
            p = points[sel] - self.lo[None]
            if axis == 0:  # walls at x: u along y, v down from the ceiling
                u, v = (p[:, 1] if side else size[1] - p[:, 1]), size[2] - p[:, 2]
            elif axis == 1:
                u, v = (size[0] - p[:, 0] if side else p[:, 0]), size[2] - p[:, 2]
            else:
                u, v = p[:, 0], p[:, 1]
            albedo[sel] = self.textures[f].sample(u, v)
            ids[sel] = self.ids[f]
        return normal, albedo, ids


@dataclass
class Box:
    """Oriented box: centre [3], rotation [3, 3] (box-to-world), half extents [3], metres."""

    centre: np.ndarray
    rot: np.ndarray
    half: np.ndarray
    obj_id: int
    texture: Texture
    uv_offset: float = 0.0  # metres; shifts the texture so similar parts look different

    def corners(self) -> np.ndarray:
        return _box_corners(self.centre, self.rot, self.half)

    def hit(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        o = (self.rot.T @ (origin - self.centre)).astype(np.float32)
        d = dirs @ self.rot.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
            h = self.half.astype(np.float32)
            t1 = (-h - o) * inv
            t2 = (h - o) * inv
        tmin = np.minimum(t1, t2).max(axis=-1)
        tmax = np.maximum(t1, t2).min(axis=-1)
        t = np.where(tmin > EPS_T, tmin, tmax)  # tmax: the camera is inside the box
        return np.where((tmax >= tmin) & (t > EPS_T), t, np.inf)

    def surface(self, points: np.ndarray, dirs: np.ndarray):
        q = (points - self.centre[None]) @ self.rot
        rel = np.abs(q) / self.half[None]
        axis = rel.argmax(axis=1)
        n_local = np.zeros_like(q)
        n_local[np.arange(len(q)), axis] = np.sign(q[np.arange(len(q)), axis])
        normal = n_local @ self.rot.T
        qq = q + self.half[None]
        u = np.where(axis == 0, qq[:, 1], qq[:, 0])
        v = np.where(axis == 2, qq[:, 1], self.half[2] * 2 - qq[:, 2])
        u = u + self.uv_offset + axis * 0.37  # each face looks at another part of the texture
        albedo = self.texture.sample(u, v)
        return normal, albedo, np.full(len(points), self.obj_id, np.int32)

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        q = (points - self.centre[None]) @ self.rot
        return np.all(np.abs(q) <= self.half[None] + margin, axis=1)


@dataclass
class Ellipsoid:
    """Ellipsoid: centre [3], rotation [3, 3] (local-to-world), radii [3], metres."""

    centre: np.ndarray
    rot: np.ndarray
    radii: np.ndarray
    obj_id: int
    texture: Texture
    uv_offset: float = 0.0

    def corners(self) -> np.ndarray:
        return _box_corners(self.centre, self.rot, self.radii)

    def hit(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        o = (self.rot.T @ (origin - self.centre) / self.radii).astype(np.float32)
        d = (dirs @ self.rot.astype(np.float32)) / self.radii.astype(np.float32)
        a = np.einsum("ij,ij->i", d, d)
        b = d @ o
        c = float(o @ o) - 1.0
        disc = b * b - a * c
        root = np.sqrt(np.maximum(disc, 0.0))
        t = (-b - root) / a
        t = np.where(t > EPS_T, t, (-b + root) / a)
        return np.where((disc >= 0) & (t > EPS_T), t, np.inf)

    def surface(self, points: np.ndarray, dirs: np.ndarray):
        q = (points - self.centre[None]) @ self.rot  # local, metres
        normal = (q / self.radii[None] ** 2) @ self.rot.T
        normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
        ang = np.arctan2(q[:, 1], q[:, 0])
        u = (ang + np.pi) * 0.5 * (self.radii[0] + self.radii[1]) + self.uv_offset
        v = self.radii[2] - q[:, 2]
        return normal, self.texture.sample(u, v), np.full(len(points), self.obj_id, np.int32)

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        q = (points - self.centre[None]) @ self.rot / (self.radii[None] + margin)
        return np.einsum("ij,ij->i", q, q) <= 1.0


@dataclass
class Cylinder:
    """Capped cylinder: centre [3], rotation [3, 3] (local-to-world; local z is the axis), radius and
    half height, metres."""

    centre: np.ndarray
    rot: np.ndarray
    radius: float
    half_height: float
    obj_id: int
    texture: Texture
    uv_offset: float = 0.0

    @property
    def size(self) -> np.ndarray:
        return np.array([self.radius, self.radius, self.half_height])

    def corners(self) -> np.ndarray:
        return _box_corners(self.centre, self.rot, self.size)

    def hit(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        o = (self.rot.T @ (origin - self.centre)).astype(np.float32)
        d = dirs @ self.rot.astype(np.float32)
        r, hh = np.float32(self.radius), np.float32(self.half_height)
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = d[:, 0] * o[0] + d[:, 1] * o[1]
        c = o[0] ** 2 + o[1] ** 2 - r * r
        disc = b * b - a * c
        with np.errstate(divide="ignore", invalid="ignore"):
            t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
            z_side = o[2] + t_side * d[:, 2]
            side_ok = (disc >= 0) & (a > 1e-12) & (t_side > EPS_T) & (np.abs(z_side) <= hh)
            t_cap = np.where(d[:, 2] > 0, -hh - o[2], hh - o[2]) / d[:, 2]  # the cap that faces the origin
            x_cap, y_cap = o[0] + t_cap * d[:, 0], o[1] + t_cap * d[:, 1]
            cap_ok = (np.abs(d[:, 2]) > 1e-12) & (t_cap > EPS_T) & (x_cap ** 2 + y_cap ** 2 <= r * r)
        t = np.where(side_ok, t_side, np.inf)
        return np.where(cap_ok & (t_cap < t), t_cap, t).astype(np.float32)

    def surface(self, points: np.ndarray, dirs: np.ndarray):
        q = (points - self.centre[None]) @ self.rot
        on_cap = np.abs(np.abs(q[:, 2]) - self.half_height) < 1e-3 * max(1.0, self.half_height)
        on_cap &= q[:, 0] ** 2 + q[:, 1] ** 2 < (self.radius * (1 - 1e-3)) ** 2
        n_local = np.where(on_cap[:, None], np.stack([0 * q[:, 0], 0 * q[:, 0], np.sign(q[:, 2])], 1),
                           np.stack([q[:, 0], q[:, 1], 0 * q[:, 0]], 1) / self.radius)
        normal = n_local @ self.rot.T
        ang = np.arctan2(q[:, 1], q[:, 0])
        u = np.where(on_cap, q[:, 0] + self.radius, (ang + np.pi) * self.radius) + self.uv_offset
        v = np.where(on_cap, q[:, 1] + self.radius, self.half_height - q[:, 2])
        return normal.astype(np.float32), self.texture.sample(u, v), np.full(len(points), self.obj_id, np.int32)

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        q = (points - self.centre[None]) @ self.rot
        return (q[:, 0] ** 2 + q[:, 1] ** 2 <= (self.radius + margin) ** 2) & (np.abs(q[:, 2]) <= self.half_height + margin)

"""The second world, `hall`: a world that looks unlike the room, for tuning on one and reporting on the other.

Texture families the room never uses: high-contrast checkers and bold stripes (repeating patterns),
nearly plain paint, photographic 1/f noise, marble. Other shapes: columns (capped cylinders), plinths,
a cart on wheels rolling its own loop (preset moved_box: walker, carried box and cart). A warm light
placed elsewhere. The same ground truth as the room (poses, depth, instance labels, clean plates,
dynamic volumes), the same presets and camera paths.
"""

from __future__ import annotations

import numpy as np

from dlrecon.scenes import textures as tx
from dlrecon.scenes.layout import CarriedBox, LoopPath, ObjectTable, Scene, intrinsics, walkers
from dlrecon.scenes.shapes import Box, Cylinder, RoomShell, rot_z

HALL_LO = np.array([-4.0, -3.2, 0.0])
HALL_HI = np.array([4.0, 3.4, 3.1])
HALL_LIGHT = np.array([-0.8, 0.9, 2.95])
HALL_LIGHT_RGB = np.array([1.1, 0.97, 0.8])  # warm


def _rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


class Cart:
    """A cart (tub, handle, four wheels) rolling a LoopPath, heading along it; one instance id."""

    def __init__(self, obj_id: int, path: LoopPath, rng, hue: float):
        self.obj_id = obj_id
        self.path = path
        self.body = tx.stripes(rng, 1.0, 1.0, hue, period_m=0.1, vertical=False)
        self.metal = tx.plain(rng, 0.6, 0.6, hue + 0.5, val=0.35)

    def parts(self, t: float) -> list:
        pos, heading = self.path.at(t)
        r = rot_z(heading)
        base = np.array([pos[0], pos[1], 0.0])
        out = [Box(base + r @ np.array([0.0, 0.0, 0.5]), r, np.array([0.4, 0.26, 0.2]), self.obj_id, self.body),
               Box(base + r @ np.array([-0.44, 0.0, 0.85]), r, np.array([0.03, 0.24, 0.03]), self.obj_id, self.metal)]
        spin = self.path.speed * t / 0.1  # wheel radius 0.1 m: rolls without slipping
        wheel_rot = r @ _rot_x(np.pi / 2) @ rot_z(spin)
        for sx in (-0.3, 0.3):
            for sy in (-0.24, 0.24):
                out.append(Cylinder(base + r @ np.array([sx, sy, 0.1]), wheel_rot, 0.1, 0.025, self.obj_id, self.metal))
        return out


def build_hall(preset: str, width: int, height: int, frames: int, fps: float, seed: int, path: str,
               fov_deg: float | None) -> Scene:
    """The hall world for a preset (arguments as layout.build_scene, already checked)."""
    rng = np.random.default_rng([seed, 2024])
    table = ObjectTable(float(rng.random()))
    objects, add, hue_of = table.objects, table.add, table.hue_of

    size = HALL_HI - HALL_LO
    # faces: x-lo, x-hi, y-lo, y-hi walls, floor, ceiling; each family once
    makers = [lambda h: tx.checker(rng, size[1], size[2], h, cell_m=0.3),
              lambda h: tx.stripes(rng, size[1], size[2], h, period_m=0.2),
              lambda h: tx.plain(rng, size[0], size[2], h),
              lambda h: tx.photo_noise(rng, size[0], size[2], h),
              lambda h: tx.marble(rng, size[0], size[1], h),
              lambda h: tx.plain(rng, size[0], size[1], h, val=0.85)]
    face_ids, face_tex = [], []
    for name, make in zip(("wall", "wall", "wall", "wall", "floor", "ceiling"), makers):
        oid = add(name, "static")
        face_ids.append(oid)
        face_tex.append(make(hue_of(oid)))
    static: list = [RoomShell(HALL_LO.copy(), HALL_HI.copy(), face_ids, face_tex)]

    for k, (x, y) in enumerate(((-3.0, 2.4), (2.9, 2.3), (-0.6, 2.8), (3.2, -2.0))):  # floor-to-ceiling columns
        oid = add("column", "static")
        tex = tx.marble(rng, 1.6, size[2], hue_of(oid)) if k % 2 else tx.photo_noise(rng, 1.6, size[2], hue_of(oid))
        static.append(Cylinder(np.array([x, y, size[2] / 2]), np.eye(3), 0.22, size[2] / 2, oid, tex))

    def plinth(xy, half, yaw, maker):
        oid = add("plinth", "static")
        static.append(Box(np.array([xy[0], xy[1], half[2]]), rot_z(yaw), np.asarray(half, float), oid, maker(hue_of(oid))))

    plinth((1.6, 1.95), (0.35, 0.3, 0.375), 0.1, lambda h: tx.photo_noise(rng, 0.8, 0.8, h))
    plinth((-2.6, -1.6), (0.3, 0.3, 0.45), 0.4, lambda h: tx.checker(rng, 0.8, 0.8, h, cell_m=0.1))
    plinth((3.3, 0.4), (0.25, 0.6, 0.3), 0.0, lambda h: tx.plain(rng, 1.3, 1.3, h, val=0.6))
    for xy, half, yaw in (((2.4, -2.7, 0.25), (0.25, 0.25, 0.25), 0.3), ((-3.5, 0.3, 0.3), (0.3, 0.35, 0.3), -0.2),
                          ((0.9, 3.0, 0.2), (0.2, 0.2, 0.2), 0.7)):
        oid = add("box", "static")
        static.append(Box(np.array(xy), rot_z(yaw), np.array(half), oid,
                          tx.stripes(rng, 0.8, 0.8, hue_of(oid), period_m=0.08, vertical=bool(oid % 2))))

    movers = walkers(preset, rng, table)
    duration = frames / fps
    if preset == "moved_box":
        oid = add("box", "moved")
        box = CarriedBox(oid, rng, hue_of(oid), start=(1.6, 1.9, 0.75 + 0.15), end=(-0.3, 2.1, 0.15),
                         half=(0.2, 0.15, 0.15), yaw0=0.1, yaw1=-0.7, t_start=0.3 * duration, t_end=0.62 * duration)
        box.texture = tx.photo_noise(rng, 0.8, 0.8, hue_of(oid))
        movers.append(box)
        oid = add("cart", "moving")
        movers.append(Cart(oid, LoopPath((-2.1, 0.95), (0.65, 0.55), speed=0.6, phase=float(rng.uniform(0, 2 * np.pi)),
                                         direction=-1.0), rng, hue_of(oid)))
    return Scene(preset, width, height, frames, fps, seed, intrinsics(width, height, fov_deg), static, movers, objects,
                 light=HALL_LIGHT.copy(), path=path, path_seed=seed, light_rgb=HALL_LIGHT_RGB.copy(), world="hall")

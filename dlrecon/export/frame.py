"""The frame that exported files are written in: the room's up as the file's up, the floor levelled.

The run's world frame is the first camera's (OpenCV axes: x right, y down, z forward). Viewers
assume otherwise: glTF is +Y up and right-handed, Blender is +Z up, MeshLab and most splat
viewers +Y up. `ExportFrame` maps world points into a file's frame in two steps:

1. levelling (a rigid motion): the floor -- the dominant plane under the camera path, found by
   RANSAC on the map's points below the cameras -- becomes the plane y = 0 of an OpenCV-like
   frame, its normal pointing to -y (up); without a floor the cameras' mean "up" axis is used and
   the origin stays. The first camera's heading is kept (the smallest rotation that levels).
2. axes: `y` (+Y up: x, -y, -z, a 180 degree turn about x), `z` (+Z up: x, z, -y) or
   `opencv` (the world frame itself, no levelling: the COLMAP model's and the TUM files' frame).

`file_from_world(up)` is the 4x4 of the whole map; `frame.json` beside the exports records it
(and the floor) so that a file's points can be taken back to the run's frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from dlrecon.io.gaussians import GaussianArrays

UP_CHOICES = ("y", "z", "opencv")

# levelled (OpenCV-like, y down) -> file axes
AXES = {
    "opencv": np.eye(3),
    "y": np.diag([1.0, -1.0, -1.0]),                                   # glTF / MeshLab: +Y up, right-handed
    "z": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),  # Blender: +Z up, y forward
}
DESCRIPTION = {
    "opencv": "the run's world frame: the first camera's OpenCV axes (x right, y down, z forward), not levelled",
    "y": "+Y up (the room's up, floor levelled at y = 0), right-handed: the glTF convention",
    "z": "+Z up (the room's up, floor levelled at z = 0), right-handed, +Y forward: the Blender convention",
}

FLOOR_MAX_TILT_DEG = 30.0   # ours: a floor candidate's normal within this angle of the cameras' up
FLOOR_MIN_SHARE = 0.15      # ours: inliers needed, share of the points below the cameras (sample: 0.42)
FLOOR_MIN_POINTS = 50
FLOOR_TOLERANCE = 0.01      # ours: inlier distance, share of the points' median distance to the cameras
RANSAC_ITERS = 400


@dataclass
class Floor:
    normal: np.ndarray   # [3] unit, world frame, pointing up (towards the cameras)
    offset: float        # plane: normal . x + offset = 0
    inliers: int
    candidates: int      # points below the cameras that were considered


def camera_up(poses_c2w: np.ndarray) -> np.ndarray:
    """The cameras' mean up direction [3] (minus their mean y axis: OpenCV cameras have y down)."""
    down = np.asarray(poses_c2w, np.float64)[:, :3, 1].mean(0)
    n = np.linalg.norm(down)
    return -down / n if n > 1e-9 else np.array([0.0, -1.0, 0.0])


def find_floor(points: np.ndarray, poses_c2w: np.ndarray, seed: int = 0) -> Optional[Floor]:
    """The dominant plane under the camera path among `points` [N, 3] (world), or None.

    Candidates are the points below the cameras' mean height (along `camera_up`); RANSAC keeps the
    plane within FLOOR_MAX_TILT_DEG of that up with the most points within the tolerance, refined
    by a least-squares fit to its inliers. The plane must lie below every camera.
    """
    points = np.asarray(points, np.float64)
    poses = np.asarray(poses_c2w, np.float64)
    if len(points) < FLOOR_MIN_POINTS or len(poses) == 0:
        return None
    up = camera_up(poses)
    centres = poses[:, :3, 3]
    height = (points - centres.mean(0)) @ up
    cand = points[height < 0]
    if len(cand) < FLOOR_MIN_POINTS:
        return None
    tol = FLOOR_TOLERANCE * float(np.median(np.linalg.norm(points - centres.mean(0), axis=1)))
    rng = np.random.default_rng(seed)
    sample = cand if len(cand) <= 50000 else cand[rng.choice(len(cand), 50000, replace=False)]
    cos_max = np.cos(np.radians(FLOOR_MAX_TILT_DEG))
    best, best_count = None, 0
    for _ in range(RANSAC_ITERS):
        a, b, c = sample[rng.choice(len(sample), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n = n / norm
        if n @ up < 0:
            n = -n
        if n @ up < cos_max:
            continue
        count = int((np.abs((sample - a) @ n) < tol).sum())
        if count > best_count:
            best, best_count = (n, -float(n @ a)), count
    if best is None:
        return None
    n, d = best
    inl = cand[np.abs(cand @ n + d) < tol]
    if len(inl) < max(FLOOR_MIN_POINTS, FLOOR_MIN_SHARE * len(cand)):
        return None
    centre = inl.mean(0)
    n = np.linalg.svd(inl - centre, full_matrices=False)[2][2]  # least-squares normal of the inliers
    n = n if n @ up > 0 else -n
    d = -float(n @ centre)
    if n @ up < cos_max or (centres @ n + d).min() <= 0:  # tilted after the fit, or a camera under the "floor"
        return None
    return Floor(n, d, int(len(inl)), int(len(cand)))


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation [3, 3] taking unit vector a to unit vector b."""
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-12:  # opposite: half a turn about any axis orthogonal to a
        axis = np.cross(a, [1.0, 0.0, 0.0])
        axis = axis if np.linalg.norm(axis) > 1e-6 else np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


@dataclass
class ExportFrame:
    """How world points become file points; see the module docstring."""

    levelled_from_world: np.ndarray  # [4, 4] rigid
    floor: Optional[Floor]
    up_source: str                   # "floor" or "cameras"

    @staticmethod
    def identity() -> "ExportFrame":
        return ExportFrame(np.eye(4), None, "none")

    @staticmethod
    def estimate(points: np.ndarray, poses_c2w: np.ndarray) -> "ExportFrame":
        """Level on the floor under the cameras when found, else on the cameras' mean up axis."""
        floor = find_floor(points, poses_c2w) if len(poses_c2w) else None
        target = np.array([0.0, -1.0, 0.0])  # up in an OpenCV-like frame
        up = floor.normal if floor is not None else camera_up(poses_c2w) if len(poses_c2w) else target
        m = np.eye(4)
        m[:3, :3] = _rotation_between(up / np.linalg.norm(up), target)
        if floor is not None:
            on_floor = -floor.offset * floor.normal
            m[1, 3] = -(m[:3, :3] @ on_floor)[1]  # the floor at y = 0
        return ExportFrame(m, floor, "floor" if floor is not None else "cameras")

    def file_from_world(self, up: str) -> np.ndarray:
        """The 4x4 taking world points to the points of a file written with `up` (one of UP_CHOICES)."""
        if up not in AXES:
            raise ValueError(f"up must be one of {', '.join(UP_CHOICES)}, got {up!r}")
        if up == "opencv":
            return np.eye(4)
        axes = np.eye(4)
        axes[:3, :3] = AXES[up]
        return axes @ self.levelled_from_world

    def to_json(self, ups: dict[str, str]) -> dict:
        """The sidecar: the floor, the levelling, and per file group its up and file_from_world (`ups`: group -> up)."""
        floor = None if self.floor is None else {
            "normal_world": [round(float(v), 6) for v in self.floor.normal], "offset": round(self.floor.offset, 6),
            "inliers": self.floor.inliers, "points_below_cameras": self.floor.candidates}
        return {
            "world": DESCRIPTION["opencv"],
            "levelled_by": self.up_source,
            "floor": floor,
            "levelled_from_world": np.round(self.levelled_from_world, 9).tolist(),
            "files": {group: {"up": up, "frame": DESCRIPTION[up],
                              "file_from_world": np.round(self.file_from_world(up), 9).tolist()}
                      for group, up in ups.items()},
            "undo": "world point = inverse(file_from_world) @ [x, y, z, 1] of a point in the file",
        }


def transform_points(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 to points [N, 3]."""
    p = np.asarray(points, np.float64)
    return p @ m[:3, :3].T + m[:3, 3]


def rotate_quaternions(r: np.ndarray, quats: np.ndarray) -> np.ndarray:
    """Rotation matrix r [3, 3] composed on the left of unit (w, x, y, z) quaternions [N, 4] (r . q)."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(quats, np.float64)
    rot = Rotation.from_matrix(r) * Rotation.from_quat(q[:, [1, 2, 3, 0]])
    out = rot.as_quat()[:, [3, 0, 1, 2]]
    return out * np.where(out[:, :1] < 0, -1.0, 1.0)


def transform_gaussians(m: np.ndarray, gmap: GaussianArrays) -> GaussianArrays:
    """The map with a rigid 4x4 `m` applied: centres moved, rotations turned; scales, colours, labels kept."""
    if np.allclose(m, np.eye(4)):
        return gmap
    r = np.asarray(m, np.float64)[:3, :3]
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-6), "transform_gaussians: m must be rigid"
    fields = gmap.arrays()
    fields["means"] = transform_points(m, gmap.means).astype(np.float32)
    fields["quats"] = rotate_quaternions(r, gmap.quats).astype(np.float32) if len(gmap) else gmap.quats
    return GaussianArrays(**fields)

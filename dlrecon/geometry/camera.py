"""Pinhole intrinsics (OpenCV convention: x right, y down, z forward; pixel centres at integers)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


@dataclass
class Intrinsics:
    fx: float  # pixels
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    source: str = "dataset"  # dataset | user | fov-guess

    @property
    def K(self) -> np.ndarray:
        """The 3x3 calibration matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The same camera at another image size (pixel-centre aware: centres stay centres)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
                          int(width), int(height), self.source)

    @staticmethod
    def from_fov(width: int, height: int, fov_deg: float) -> "Intrinsics":
        """A guess from the horizontal field of view: square pixels, principal point at the centre."""
        f = 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)
        return Intrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0, int(width), int(height), "fov-guess")

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "Intrinsics":
        return Intrinsics(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                          int(d["width"]), int(d["height"]), str(d.get("source", "dataset")))


def project_depth(depth: np.ndarray, K: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v, z), each [h, w]: where the camera motion T (4x4, other <- this camera) takes every pixel of depth
    [h, w] (K 3x3 at that size): its pixel in the other view and its depth there. u, v mean nothing where z is not
    positive: callers mask those with their own test of z."""
    h, w = depth.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    x, y = (xs - cx) / fx * depth, (ys - cy) / fy * depth
    R, t = T[:3, :3].astype(np.float32), T[:3, 3].astype(np.float32)
    cam = [R[r, 0] * x + R[r, 1] * y + R[r, 2] * depth + t[r] for r in range(3)]
    zc = np.where(cam[2] > 1e-12, cam[2], 1.0)
    return fx * cam[0] / zc + cx, fy * cam[1] / zc + cy, cam[2]

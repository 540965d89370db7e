"""A pinhole camera in the OpenCV convention (x right, y down, z forward).

Pixel convention: pixel (u, v) (column u, row v) has its centre at image
coordinates (u + 0.5, v + 0.5), so the image covers [0, width] x [0, height]
(gsplat's convention). Intrinsics calibrated with centres at integers (OpenCV)
translate by cx + 0.5, cy + 0.5.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor


@dataclass
class Camera:
    """World-to-camera pose and intrinsics of one view.

    viewmat: [4, 4] world-to-camera transform (metres); may require grad.
    fx, fy, cx, cy: focal lengths and principal point in pixels.
    width, height: image size in pixels.
    near: Gaussians whose centre has camera z <= near are not drawn (metres).
    """

    viewmat: Tensor  # [4, 4]
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    near: float = 0.01

    def __post_init__(self) -> None:
        if tuple(self.viewmat.shape) != (4, 4):
            raise ValueError(f"viewmat must be [4, 4], got {list(self.viewmat.shape)}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

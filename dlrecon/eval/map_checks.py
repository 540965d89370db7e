"""Checks of an exported static map against what its keyframes observed (benchmarks and tests).

Independent of the map stage's own clean-up (`dlrecon.mapping.cleanup`): a looser rule that a user's
viewer would see, so it can check that clean-up from outside.
"""

from __future__ import annotations

import numpy as np


def seen_within_far_plane(means: np.ndarray, keyframes, intr, far_factor: float = 1.5) -> np.ndarray:
    """[N] bool: centres means [N, 3] (world) that some keyframe has in its image with a camera depth of at
    most far_factor x that keyframe's farthest observed depth. keyframes: objects with `c2w` [4, 4] and
    `depth` [h, w] (metres or map units); intr: their intrinsics (fx, fy, cx, cy, width, height in pixels)."""
    means = np.asarray(means, np.float64).reshape(-1, 3)
    seen = np.zeros(len(means), bool)
    for kf in keyframes:
        w2c = np.linalg.inv(kf.c2w)
        p = means @ w2c[:3, :3].T + w2c[:3, 3]
        z = np.where(p[:, 2] > 1e-6, p[:, 2], np.nan)
        u, v = intr.fx * p[:, 0] / z + intr.cx, intr.fy * p[:, 1] / z + intr.cy
        with np.errstate(invalid="ignore"):
            seen |= (u >= -0.5) & (u < intr.width - 0.5) & (v >= -0.5) & (v < intr.height - 0.5) & \
                (z <= far_factor * float(kf.depth.max()))
    return seen

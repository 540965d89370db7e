"""Pictures of the tracking result: probability maps and the trajectory seen from above."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import cv2
import numpy as np


def probability_png(path: Path, prob: np.ndarray, rgb: Optional[np.ndarray] = None) -> None:
    """P [H, W] in [0, 1] as a colour map (blue static, red dynamic), beside the frame when given."""
    heat = cv2.applyColorMap(np.clip(prob * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_JET)
    if rgb is not None:
        heat = np.concatenate([cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), heat], 1)
    cv2.imwrite(str(path), heat)


def trajectory_png(path: Path, cam_to_world: np.ndarray, keyframes: list[int],
                   ground_truth: Optional[np.ndarray] = None, title: str = "track") -> None:
    """Top view (x-z plane of the first camera: x right, z forward) of camera centres [N, 4, 4],
    keyframes marked, with an already aligned ground truth [N, 4, 4] when given."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = cam_to_world[:, :3, 3]
    fig, ax = plt.subplots(figsize=(6, 6))
    if ground_truth is not None:
        g = ground_truth[:, :3, 3]
        ax.plot(g[:, 0], g[:, 2], "k-", lw=1, label="ground truth (aligned)")
    ax.plot(c[:, 0], c[:, 2], "r-", lw=1, label="estimate")
    ax.plot(c[keyframes, 0], c[keyframes, 2], "r.", ms=5, label="keyframes")
    ax.plot(c[:1, 0], c[:1, 2], "go", label="start")
    ax.set_xlabel("x")
    ax.set_ylabel("z")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"{title}: top view")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)

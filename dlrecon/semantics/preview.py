"""A picture of label maps: a strip of frames with their object ids blended in colour."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from dlrecon.io.frames import FrameSet, frame_name


def id_colours(ids: np.ndarray) -> np.ndarray:
    """uint8 [..., 3] RGB: a fixed, well-spread colour per id (golden-ratio hues); id 0 is black."""
    hue = (ids.astype(np.float64) * 0.61803398875) % 1.0
    hsv = np.stack([hue * 179, np.full_like(hue, 200), np.full_like(hue, 230)], -1).astype(np.uint8)
    rgb = cv2.cvtColor(hsv.reshape(-1, 1, 3), cv2.COLOR_HSV2RGB).reshape(hsv.shape)
    rgb[ids == 0] = 0
    return rgb


def preview_strip(frames: FrameSet, labels_dir: Path, path: Path, count: int = 6, height: int = 160) -> None:
    """Write `path`: `count` evenly spaced frames (top row) and their labels over the frame (bottom row)."""
    picks = np.unique(np.linspace(0, frames.count - 1, min(count, frames.count)).round().astype(int))
    width = max(1, round(frames.width * height / frames.height))
    top, bottom = [], []
    for i in picks:
        rgb = frames.rgb(int(i))
        ids = cv2.imread(str(Path(labels_dir) / frame_name(int(i), "png")), cv2.IMREAD_UNCHANGED)
        over = (0.35 * rgb + 0.65 * id_colours(ids)).astype(np.uint8)
        edges = cv2.morphologyEx(ids, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
        over[edges] = 255
        top.append(cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA))
        bottom.append(cv2.resize(over, (width, height), interpolation=cv2.INTER_NEAREST))
    strip = np.vstack([np.hstack(top), np.hstack(bottom)])
    cv2.imwrite(str(path), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))

"""A picture of label maps: a strip of frames with their object ids blended in colour."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from dlrecon.io.artifacts import PrecomputeArtifact
from dlrecon.io.frames import FrameSet
from dlrecon.io.pictures import label_image, write_png


def preview_strip(frames: FrameSet, labels: PrecomputeArtifact, path: Path, count: int = 6, height: int = 160,
                  frames_shown: Optional[list[int]] = None) -> None:
    """Write `path`: `count` evenly spaced frames (of `frames_shown`, the frames that have labels; default every
    frame) (top row) and their labels over the frame (bottom row)."""
    shown = np.arange(frames.count) if frames_shown is None else np.asarray(frames_shown, int)
    picks = np.unique(shown[np.linspace(0, len(shown) - 1, min(count, len(shown))).round().astype(int)])
    width = max(1, round(frames.width * height / frames.height))
    top, bottom = [], []
    for i in picks:
        rgb = frames.rgb(int(i))
        ids = labels.labels(int(i))
        over = (0.35 * rgb + 0.65 * label_image(ids)).astype(np.uint8)
        edges = cv2.morphologyEx(ids, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
        over[edges] = 255
        top.append(cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA))
        bottom.append(cv2.resize(over, (width, height), interpolation=cv2.INTER_NEAREST))
    strip = np.vstack([np.hstack(top), np.hstack(bottom)])
    write_png(path, strip)

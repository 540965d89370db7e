"""Keyframe selection by flow magnitude against the last keyframe."""

from __future__ import annotations

import numpy as np


def confident_fraction(confidence: np.ndarray, min_confidence: float = 0.5) -> float:
    """The share of pixels whose flow confidence exceeds min_confidence."""
    return float((confidence > min_confidence).mean())


def flow_magnitude(flow: np.ndarray, confidence: np.ndarray, min_confidence: float = 0.5) -> float:
    """The median flow length (pixels) over confident pixels of flow [H, W, 2].

    The median, not the mean: a large object moving alone in front of a still camera moves less
    than half of the image and so does not trigger a keyframe.
    """
    keep = confidence > min_confidence
    if keep.sum() < 0.05 * keep.size:  # flow confident almost nowhere: the view changed a lot
        return float("inf")
    x, y = flow[..., 0], flow[..., 1]
    sq = (x * x + y * y)[keep]   # squared lengths: the middle ones are found first, and only they pay for a root
    n = len(sq)
    mid = [n // 2] if n % 2 else [n // 2 - 1, n // 2]
    return float(np.mean(np.sqrt(np.partition(sq, mid)[mid])))


class KeyframeSelector:
    """A frame becomes a keyframe when its median flow from the last keyframe exceeds `threshold` pixels,
    when the flow is confident on less than `min_fraction` of the image (the view has changed too much
    for the flow to follow), or when `max_gap` frames have passed (so slow scenes still get keyframes)."""

    def __init__(self, threshold: float, max_gap: int, min_fraction: float):
        self.threshold = threshold
        self.max_gap = max_gap
        self.min_fraction = min_fraction

    def is_keyframe(self, frame: int, last_keyframe: int, magnitude: float, fraction: float = 1.0) -> bool:
        return magnitude > self.threshold or fraction < self.min_fraction or frame - last_keyframe >= self.max_gap

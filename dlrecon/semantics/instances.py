"""Instance masks as segmenters return them, and a compact packed form that crosses process boundaries."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Protocol

import numpy as np

UNKNOWN = "unknown"


@dataclass
class Instance:
    """One segment: mask bool [H, W], a class name ("unknown" when the segmenter knows none), a score in [0, 1],
    and the share of its pixels that the segmenter's motion cue saw moving against the camera (0 without a cue)."""

    mask: np.ndarray
    cls: str = UNKNOWN
    score: float = 1.0
    moving: float = 0.0


class Segmenter(Protocol):
    """frame uint8 [H, W, 3] RGB (+ depth float32 [H, W] metres, 0 = none) -> instance masks."""

    def __call__(self, rgb: np.ndarray, depth: Optional[np.ndarray] = None, index: int = 0) -> list[Instance]: ...


@dataclass
class Packed:
    """Instances painted into one map: `labels` uint16 [H, W] with k = instance k-1 (0 = none).

    Overlaps are resolved by score (the higher-scoring instance wins the pixel); an instance left without
    pixels is dropped.
    """

    labels: np.ndarray
    classes: list[str] = field(default_factory=list)
    scores: list[float] = field(default_factory=list)
    moving: list[float] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.classes)


def pack(instances: list[Instance], shape: tuple[int, int]) -> Packed:
    """Paint instances (lowest score first, so the best wins overlaps) into a uint16 map."""
    labels = np.zeros(shape, np.uint16)
    order = sorted(range(len(instances)), key=lambda k: instances[k].score)
    for n, k in enumerate(order):
        m = instances[k].mask
        if m.shape != tuple(shape):
            raise ValueError(f"instance mask has shape {m.shape}, expected {tuple(shape)}")
        labels[m] = n + 1
    present = np.zeros(len(instances) + 1, bool)
    present[np.bincount(labels.ravel(), minlength=len(instances) + 1) > 0] = True
    present[0] = False
    remap = np.zeros(len(instances) + 1, np.uint16)
    classes, scores, moving = [], [], []
    for n, k in enumerate(order):
        if present[n + 1]:
            classes.append(instances[k].cls)
            scores.append(float(instances[k].score))
            moving.append(float(instances[k].moving))
            remap[n + 1] = len(classes)
    return Packed(remap[labels], classes, scores, moving)


def segment_packed(segmenter: Segmenter, rgb: np.ndarray, depth: Optional[np.ndarray] = None,
                   index: int = 0) -> Packed:
    """The segmenter's instances of one frame, packed. A segmenter that computes a label map may give it directly
    through a `packed(rgb, depth, index)` method (no mask per instance); it must equal pack(segmenter(...))."""
    direct = getattr(segmenter, "packed", None)
    if direct is not None:
        return direct(rgb, depth, index)
    return pack(segmenter(rgb, depth, index), rgb.shape[:2])


def unpack(packed: Packed) -> list[Instance]:
    """The instances of a packed map, in label order."""
    return [Instance(packed.labels == k + 1, c, s, m)
            for k, (c, s, m) in enumerate(zip(packed.classes, packed.scores, packed.moving))]

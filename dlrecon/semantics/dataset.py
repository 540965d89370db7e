"""The label maps that came with the input (ingest's `labels/`), used as they are."""

from __future__ import annotations

from typing import Optional

import numpy as np

from dlrecon.errors import DlreconError
from dlrecon.io.frames import FrameSet
from dlrecon.semantics.instances import UNKNOWN, Instance


def class_table(frames: FrameSet) -> dict[int, str]:
    """Dataset id -> class name from ingest's objects.json ("unknown" where it names none)."""
    table = {}
    for key, value in (frames.objects() or {}).items():
        try:
            table[int(key)] = str(value.get("class", UNKNOWN)) if isinstance(value, dict) else str(value)
        except ValueError:
            continue
    return table


class DatasetSegmenter:
    """Instances from the dataset's label map; ids are the dataset's, so no association is needed."""

    def __init__(self, frames: FrameSet):
        if not frames.has_labels:
            raise DlreconError("precompute.segmenter=dataset: the input has no labels/ folder "
                               "(use segmenter=graph, or onnx with a model)")
        self.frames = frames
        self.classes = class_table(frames)

    def ids(self, index: int) -> np.ndarray:
        """uint16 [H, W] dataset ids of frame `index`."""
        label = self.frames.label(index)
        if label is None:
            raise DlreconError(f"labels/ has no readable label map for frame {index}")
        return label.astype(np.uint16)

    def __call__(self, rgb: np.ndarray, depth: Optional[np.ndarray] = None, index: int = 0) -> list[Instance]:
        label = self.ids(index)
        return [Instance(label == i, self.classes.get(int(i), UNKNOWN), 1.0) for i in np.unique(label) if i > 0]

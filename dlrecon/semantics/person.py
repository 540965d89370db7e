"""Person masks from mediapipe's bundled selfie-segmentation model, over the default segments.

mediapipe ships the model inside its wheel (nothing is downloaded) but pins numpy<2 and protobuf<5, so it is an
optional extra: `pip install "dlrecon[person]"` in an environment that can take numpy 1.x. Each connected
person blob becomes an instance of class "person"; the base segmenter's regions keep what the persons leave.
"""

from __future__ import annotations

from typing import Optional

import cv2
import numpy as np

from dlrecon.errors import DlreconError
from dlrecon.semantics.instances import Instance, Segmenter


class PersonSegmenter:
    def __init__(self, base: Segmenter, threshold: float = 0.5, min_area: float = 0.002):
        try:
            import mediapipe as mp  # optional extra, imported only when this segmenter is chosen
        except ImportError:
            raise DlreconError("precompute.segmenter=person needs mediapipe, which is not installed: "
                               "pip install 'dlrecon[person]' (it pins numpy<2; see README)") from None
        self._seg = mp.solutions.selfie_segmentation.SelfieSegmentation(model_selection=1)
        self.base = base
        self.threshold = threshold
        self.min_area = min_area

    def __call__(self, rgb: np.ndarray, depth: Optional[np.ndarray] = None, index: int = 0) -> list[Instance]:
        prob = self._seg.process(np.ascontiguousarray(rgb)).segmentation_mask  # float [H, W] in [0, 1]
        person = prob > self.threshold
        min_px = self.min_area * person.size
        n, cc = cv2.connectedComponents(person.astype(np.uint8))
        out = []
        for k in range(1, n):
            m = cc == k
            if m.sum() >= min_px:
                out.append(Instance(m, "person", float(prob[m].mean())))
        taken = np.zeros(person.shape, bool)
        for inst in out:
            taken |= inst.mask
        for inst in self.base(rgb, depth, index):  # person masks win where they overlap the default segments
            rest = inst.mask & ~taken
            if rest.sum() >= min_px:
                out.append(Instance(rest, inst.cls, min(inst.score, 0.5), inst.moving))
        return out

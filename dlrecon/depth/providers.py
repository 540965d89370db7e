"""Depth providers: frame -> float32 [H, W] metres (0 = unknown), or no depth at all.

- `dataset`: the ingest's sensor depth.
- `onnx`: a user's monocular metric depth model. Input [1, 3, h, w] float RGB in [0, 1] with no mean/std
  normalisation (bake any normalisation into the exported graph); h, w are the model's fixed input size when it
  declares one, else the frame's size rounded down to a multiple of 32 (`onnx_multiple`). Output [1, 1, h', w'],
  [1, h', w'] or [h', w'] in metres, resized back to the frame bilinearly.
- `none`: no depth (the map is then up to scale).
"""

from __future__ import annotations

from typing import Callable, Optional

import cv2
import numpy as np

from dlrecon.errors import DlreconError
from dlrecon.io.frames import FrameSet
from dlrecon.models.onnx import OnnxModel, image_tensor

DepthFn = Callable[[int, np.ndarray], np.ndarray]


class OnnxDepth:
    OPTION = "precompute.depth_model"

    def __init__(self, model_path: Optional[str], multiple: int = 32, threads: int = 1):
        self.model = OnnxModel(model_path, self.OPTION, threads)
        self.multiple = multiple

    def __call__(self, index: int, rgb: np.ndarray) -> np.ndarray:
        H, W = rgb.shape[:2]
        size = self.model.fixed_hw()
        if size is None:
            size = (max(self.multiple, H // self.multiple * self.multiple), max(self.multiple, W // self.multiple * self.multiple))
        x = rgb if size == (H, W) else cv2.resize(rgb, (size[1], size[0]), interpolation=cv2.INTER_AREA)
        raw = np.asarray(self.model.run(image_tensor(x))[0], np.float32)
        y = np.squeeze(raw)
        if y.ndim != 2:
            raise DlreconError(f"{self.OPTION}: {self.model.path.name} returned shape {raw.shape}, "
                               f"expected [1, 1, H, W] or [1, H, W] metres")
        if y.shape != (H, W):
            y = cv2.resize(y, (W, H), interpolation=cv2.INTER_LINEAR)
        y = np.where(np.isfinite(y) & (y > 0), y, 0.0).astype(np.float32)
        return y


def resolve_depth_kind(kind: str, frames: FrameSet) -> str:
    """`auto` -> `dataset` when the ingest has depth, else `none`; `dataset` without depth is an error."""
    if kind == "auto":
        return "dataset" if frames.has_depth else "none"
    if kind == "dataset" and not frames.has_depth:
        raise DlreconError("precompute.depth=dataset: the input has no depth images (use auto, onnx or none)")
    return kind


def make_depth(kind: str, frames: FrameSet, model_path: Optional[str] = None, threads: int = 1) -> Optional[DepthFn]:
    """A function (index, rgb) -> depth [H, W] metres for a resolved kind, or None for `none`."""
    if kind == "none":
        return None
    if kind == "dataset":
        return lambda index, rgb: frames.depth(index)
    if kind == "onnx":
        return OnnxDepth(model_path, threads=threads)
    raise DlreconError(f"precompute.depth: unknown provider '{kind}'")

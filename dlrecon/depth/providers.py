"""Depth providers: frame -> float32 [H, W] metres (0 = unknown), or no depth at all.

- `dataset`: the ingest's sensor depth.
- `onnx`: a user's monocular metric depth model. Input [1, 3, h, w] float RGB in [0, 1] with no mean/std
  normalisation (bake any normalisation into the exported graph); h, w are the model's fixed input size when it
  declares one, else the frame's size rounded down to a multiple of 32 (`onnx_multiple`). Output [1, 1, h', w'],
  [1, h', w'] or [h', w'] in metres, resized back to the frame bilinearly.
- `none`: no depth (the map is then up to scale).

Invalid depth (0, negative, NaN, inf) is "no measurement" wherever depth enters: `valid_depth` turns it into 0.
A frame whose depth has fewer than `MIN_VALID_SHARE` valid pixels gets no depth at all (None), and when no
sampled frame of the ingest has enough, `resolve_depth_kind` treats the input as having no depth, with a
warning (so an all-zero depth never makes the track stage call its poses metric).
"""

from __future__ import annotations

import logging
from typing import Callable, Optional

import cv2
import numpy as np

from dlrecon.errors import DlreconError
from dlrecon.io.frames import FrameSet
from dlrecon.models.onnx import OnnxModel, image_tensor

log = logging.getLogger("dlrecon")

DepthFn = Callable[[int, np.ndarray], Optional[np.ndarray]]

MIN_VALID_SHARE = 0.05   # ours (issue 19): a depth map with fewer valid pixels than this share is no depth
SAMPLE_FRAMES = 16       # frames of the ingest looked at to decide whether its depth is usable at all


def valid_depth(depth: np.ndarray) -> np.ndarray:
    """float32 [H, W] metres with every invalid value (0, negative, NaN, inf) as 0 = no measurement."""
    d = np.asarray(depth, np.float32)
    return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)


def valid_share(depth: np.ndarray) -> float:
    d = np.asarray(depth)
    return float(np.mean(np.isfinite(d) & (d > 0))) if d.size else 0.0


def usable_depth(depth: Optional[np.ndarray], min_share: float = MIN_VALID_SHARE) -> Optional[np.ndarray]:
    """valid_depth(depth), or None when less than min_share of its pixels is valid (or there is none)."""
    if depth is None or valid_share(depth) < min_share:
        return None
    return valid_depth(depth)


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
        return valid_depth(y)


def resolve_depth_kind(kind: str, frames: FrameSet) -> str:
    """`auto` -> `dataset` when the ingest has usable depth, else `none`; `dataset` without depth is an error,
    `dataset` whose depth has (almost) no valid pixel is treated as `none`, with a warning."""
    if kind == "dataset" and not frames.has_depth:
        raise DlreconError("precompute.depth=dataset: the input has no depth images (use auto, onnx or none)")
    if kind in ("auto", "dataset") and frames.has_depth:
        picks = sorted({round(i) for i in np.linspace(0, frames.count - 1, min(SAMPLE_FRAMES, frames.count))})
        best = max(valid_share(frames.depth(i)) for i in picks)
        if best < MIN_VALID_SHARE:
            log.warning("precompute: the input's depth is treated as absent: at most %.1f%% of its pixels are valid "
                        "(0, NaN, inf and negative are no measurement; %.0f%% needed)", 100 * best,
                        100 * MIN_VALID_SHARE)
            return "none"
        return "dataset"
    return "none" if kind == "auto" else kind


def make_depth(kind: str, frames: FrameSet, model_path: Optional[str] = None, threads: int = 1) -> Optional[DepthFn]:
    """A function (index, rgb) -> depth [H, W] metres for a resolved kind, or None for `none`."""
    if kind == "none":
        return None
    if kind == "dataset":
        return lambda index, rgb: usable_depth(frames.depth(index))
    if kind == "onnx":
        model = OnnxDepth(model_path, threads=threads)
        return lambda index, rgb: usable_depth(model(index, rgb))
    raise DlreconError(f"precompute.depth: unknown provider '{kind}'")

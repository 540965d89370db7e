"""Input that no tracker can reconstruct: too few frames, no texture, a camera that does not move.

Each check measures one thing on a few frames at a small size and raises `DlreconError` with the measured
value and the threshold, so the track stage stops with a one-line reason instead of inventing motion (the
monocular start fixes |t| = 1 between the first two keyframes whatever the flow says, and a map seeded from
such poses is garbage that looks confident).

- too few frames: fewer than `min_frames` (two views are the least that has a baseline);
- no texture: in the median sampled frame, less than `min_texture` of the pixels has a grey-level gradient of
  at least `TEXTURE_GRADIENT` (all-black, all-white, a flat wall);
- static camera: the largest median flow magnitude from the first sampled frame to any later one is under
  `min_motion_px` (pixels at `CHECK_LONG_SIDE`). A static camera gets this one-line error, not a result:
  with no baseline there is no depth to build a map from (docs/RELIABILITY.md).
"""

from __future__ import annotations

from typing import Callable

import cv2
import numpy as np

from dlrecon.errors import DlreconError

CHECK_LONG_SIDE = 160     # the checks run on frames resized to this longest side
TEXTURE_GRADIENT = 4.0    # grey levels per pixel (Scharr / 32, at CHECK_LONG_SIDE) that count as texture
SAMPLES = 12              # frames sampled, evenly over the sequence


def _gray(rgb: np.ndarray) -> np.ndarray:
    h, w = rgb.shape[:2]
    s = CHECK_LONG_SIDE / max(h, w)
    if s < 1:
        rgb = cv2.resize(rgb, (max(8, round(w * s)), max(8, round(h * s))), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb.astype(np.uint8)


def texture_share(gray: np.ndarray) -> float:
    """Share of pixels whose grey-level gradient magnitude reaches TEXTURE_GRADIENT."""
    g = gray.astype(np.float32)
    gx = cv2.Scharr(g, cv2.CV_32F, 1, 0) / 32.0
    gy = cv2.Scharr(g, cv2.CV_32F, 0, 1) / 32.0
    return float(np.mean(np.hypot(gx, gy) >= TEXTURE_GRADIENT))


def median_motion(a: np.ndarray, b: np.ndarray) -> float:
    """Median dense-flow magnitude (pixels) from grey image a to b."""
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    flow = dis.calc(a, b, None)
    return float(np.median(np.hypot(flow[..., 0], flow[..., 1])))


def check_trackable(count: int, rgb: Callable[[int], np.ndarray], min_frames: int, min_texture: float,
                    min_motion_px: float) -> dict:
    """Raise DlreconError when the frames cannot give a camera path; else the measured values."""
    if count < min_frames:
        raise DlreconError(f"track: too few frames ({count}; at least {min_frames} are needed for a camera path): "
                           f"use a longer input or a smaller ingest.stride")
    picks = sorted({round(i) for i in np.linspace(0, count - 1, min(SAMPLES, count))})
    grays = [_gray(rgb(i)) for i in picks]
    texture = float(np.median([texture_share(g) for g in grays]))
    if texture < min_texture:
        raise DlreconError(f"track: the frames have no texture to track ({texture:.2%} of the pixels has an edge, "
                           f"at least {min_texture:.2%} is needed): is the video black, blank or out of focus?")
    motion = max(median_motion(grays[0], g) for g in grays[1:])
    if motion < min_motion_px:
        raise DlreconError(f"track: the camera does not move (median flow {motion:.2f} px at most, at least "
                           f"{min_motion_px} px is needed): a reconstruction needs views from different places")
    return {"texture_share": round(texture, 4), "motion_px": round(motion, 3)}

"""The change cue: what a keyframe saw that a keyframe far away in time did not (issue 21).

The flow cue of the after-track pass (dlrecon/semantics/posed.py) compares a keyframe with frames 2-4 away: a box
at rest does not move in it, so its segment is a wall's or the floor's in every keyframe but the 1-2 where it is
carried. Over a long baseline it is different: keyframe k's surface (its BA depth), carried into keyframe j by the
track stage's poses, lands where j sees something else when the box was picked up or put down between the two.

For each pair (k, j) at least `min_gap` frames apart, every pixel u of k with depth z is taken to j (pixel u',
depth z'); j's depth there is D_j(u') and its colour I_j(u'):
- j's depth clearly nearer (log D_j(u') < log z' - `occluded`): something stands in front at j's time (a walker,
  a static object k's view did not hide it behind): j says nothing about u;
- else, when the colours disagree (local means over `blur` px, after a gain per channel for the pair's exposure,
  against the range of j's within `search_px` of u': a pixel of misregistration is not change) by more than max(`colour_min`,
  `relative` x the pair's median), and j's depth lies at least `through` beyond z' (j sees through k's surface;
  `through` -inf: the depth only has to be not nearer), what k saw at u was not there at j's time: changed.
The cue of pixel u is the share of the keyframes that saw u (not out of view, not occluded) in which it changed.
A box at rest before it is carried changes in every keyframe after the pick-up; at rest after it is put down, in
every keyframe before; a static surface only where a mover stood in j (few of the j's) or where the BA depth is
wrong on a textured surface (colour decides there: a plain one agrees at any depth).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dlrecon.geometry.camera import project_depth

CHANGED = "unknown (changed)"  # the association's class of a part found by the cue (written out as "unknown"): it
# matches only its own kind, so a box at rest is never grouped into the walker whose region held it while carried


@dataclass
class ChangeParams:
    min_gap: int = 10          # frames: keyframes at least this far apart in time are compared
    max_pairs: int = 8         # ... at most this many per keyframe, spread over both sides in time
    occluded: float = 0.15     # log-depth: j's depth nearer than the projected one by this: occluded there
    through: float = -np.inf   # log-depth: j's depth beyond the projected one by at least this for a change (-inf:
    # not occluded is enough)
    colour_min: float = 20.0   # 8-bit units: smallest colour difference (max over channels) that is a change
    relative: float = 3.0      # ... or this x the pair's median difference, when larger
    search_px: int = 1         # j's colour range within this many px of the projection (misregistration)
    blur: float = 1.5          # px: both colours are local means (Gaussian sigma): a texture's pixels overlap in colour
    min_seen: int = 2          # a pixel seen by fewer compared keyframes gets no cue


def _warp_to(k_depth: np.ndarray, K: np.ndarray, T: np.ndarray):
    """(map_x, map_y float32 [h, w]: where each pixel of depth k_depth [h, w] lands in the other view; z' float32
    [h, w] its depth there, NaN behind the camera) for T 4x4 (other <- this camera), K 3x3 at this size."""
    u, v, z = project_depth(k_depth.astype(np.float32), K, T)
    front = z > 1e-6
    mx = np.where(front, u, -1e6).astype(np.float32)
    my = np.where(front, v, -1e6).astype(np.float32)
    return mx, my, np.where(front, z, np.nan).astype(np.float32)


def local_colour(rgb: np.ndarray, blur: float) -> np.ndarray:
    """float32 [h, w, 3]: rgb uint8 [h, w, 3] smoothed by a Gaussian of sigma `blur` px (0: as it is)."""
    b = rgb.astype(np.float32)
    return cv2.GaussianBlur(b, (0, 0), blur) if blur > 0 else b


def colour_range(rgb: np.ndarray, search_px: int, blur: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(local colour, its minimum, its maximum within `search_px` px) float32 [h, w, 3] of rgb uint8 [h, w, 3]."""
    b = local_colour(rgb, blur)
    kernel = np.ones((2 * search_px + 1,) * 2, np.uint8)
    return b, cv2.erode(b, kernel), cv2.dilate(b, kernel)


def pair_change(rgb_k: np.ndarray, depth_k: np.ndarray, range_j: tuple[np.ndarray, np.ndarray, np.ndarray],
                depth_j: np.ndarray, K: np.ndarray, T: np.ndarray, p: ChangeParams) -> tuple[np.ndarray, np.ndarray]:
    """(seen bool [h, w]: k's pixels that j sees, in view and not occluded; changed bool [h, w]: those whose colour
    j contradicts, the module docstring) for keyframes k and j: rgb_k uint8 [h, w, 3], j's `colour_range`, and
    depths float32 [h, w] (positive, one scale) each at the same size, K 3x3 there, T 4x4 the camera motion j <- k."""
    h, w = depth_k.shape
    mx, my, zp = _warp_to(depth_k, K, T)
    inside = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1) & np.isfinite(zp)
    logd_j = cv2.remap(np.log(depth_j.astype(np.float32)), mx, my, cv2.INTER_LINEAR, borderValue=np.nan)
    gap = logd_j - np.log(np.where(inside, zp, 1.0))
    seen = inside & np.isfinite(gap) & (gap > -p.occluded)
    if not seen.any():
        return seen, np.zeros_like(seen)
    a = local_colour(rgb_k, p.blur)
    mid, lo, hi = (cv2.remap(c, mx, my, cv2.INTER_LINEAR) for c in range_j)
    gain = np.median(a[seen], axis=0) / np.maximum(np.median(mid[seen], axis=0), 1.0)  # the pair's exposure
    diff = np.max(np.maximum(np.maximum(a - gain * hi, gain * lo - a), 0.0), axis=2)
    thr = max(p.colour_min, p.relative * float(np.median(diff[seen])))
    changed = seen & (diff > thr) & (gap >= p.through)
    return seen, changed


def pick_pairs(frames: list[int], i: int, min_gap: int, max_pairs: int) -> list[int]:
    """Indices into `frames` (keyframe frame numbers, ascending) of the keyframes compared with frames[i]: those at
    least `min_gap` frames away, at most `max_pairs`, spread evenly over them (both ends kept)."""
    far = [j for j, f in enumerate(frames) if abs(f - frames[i]) >= min_gap]
    if len(far) <= max_pairs:
        return far
    pick = np.unique(np.round(np.linspace(0, len(far) - 1, max_pairs)).astype(int))
    return [far[j] for j in pick]


def change_cue(rgbs: list[np.ndarray], depths: list[np.ndarray], frames: list[int], poses: np.ndarray, K: np.ndarray,
               p: ChangeParams = ChangeParams()) -> list[np.ndarray]:
    """Per keyframe, float32 [h, w]: the share of the compared keyframes that saw a pixel in which it changed (the
    module docstring; 0 where fewer than `min_seen` saw it).

    rgbs uint8 [h, w, 3] and depths float32 [h, w] (positive, one scale for all) per keyframe at one size, frames
    their frame numbers (ascending), poses [N, 4, 4] camera-to-world of those keyframes in that order, K 3x3 at
    that size."""
    if not (len(rgbs) == len(depths) == len(frames) == len(poses)):
        raise ValueError("change_cue: rgbs, depths, frames and poses must be one per keyframe")
    poses = np.asarray(poses, np.float64)
    ranges = [colour_range(rgb, p.search_px, p.blur) for rgb in rgbs]
    out = []
    for i in range(len(frames)):
        seen = np.zeros(depths[i].shape, np.int32)
        changed = np.zeros(depths[i].shape, np.int32)
        for j in pick_pairs(frames, i, p.min_gap, p.max_pairs):
            s, c = pair_change(rgbs[i], depths[i], ranges[j], depths[j], K, np.linalg.inv(poses[j]) @ poses[i], p)
            seen += s
            changed += c
        out.append(np.where(seen >= p.min_seen, changed / np.maximum(seen, 1), 0.0).astype(np.float32))
    return out


def changed_objects(cue: np.ndarray, share: float, keep_out: np.ndarray, min_px: int, max_share: float,
                    open_px: int = 1) -> list[np.ndarray]:
    """The connected parts (bool [h, w] each) of the pixels whose change cue (float [h, w], `change_cue`) is at
    least `share`, opened by a disk of `open_px` (lone pixels are noise), less `keep_out` (bool [h, w]: the pixels
    of regions the flow cue sees moving, which their own regions hold), each of `min_px` pixels up to `max_share`
    of the image (larger: a walker's trail or a wrong depth over a wall, not one object at rest)."""
    h, w = cue.shape
    m = (cue >= share) & ~keep_out
    if open_px > 0:
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * open_px + 1,) * 2)
        m = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_OPEN, disk).astype(bool)
    n, comp, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=8)
    area = stats[:, cv2.CC_STAT_AREA]
    return [comp == k for k in range(1, n) if min_px <= area[k] <= max_share * h * w]

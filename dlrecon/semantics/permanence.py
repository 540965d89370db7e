"""Object permanence: an object once seen moving keeps a segment of its own after it stops (issue 21).

A carried box has a motion cue only while it is carried. Standing on a table or the floor it is a few hundred
pixels of colour that the graph segmentation merges into the surface it touches (docs/BENCH_PRECOMPUTE.md: the
box's best segment is, in most keyframes, a wall or floor region of 20,000-70,000 px). Here a small region seen
moving becomes a kept object:

1. Its mask is carried to the next frame by optical flow (a backward lookup with the flow from the new frame to
   the last). While the object is carried the flow follows it; once it is put down it is static and the flow is
   the camera's own motion, so the mask stays on it.
2. Along its outline, in a band of `band_px`, a pixel belongs to it when its colour is nearer the object's mean
   than the mean of the ring outside; where the two are alike (a box on a table of its colour), the carried mask
   decides.
3. While the cue sees it moving, the moving region it overlaps most within `reach_px` (and the moving regions
   mostly inside that reach) replace the carried mask, unless they hold more than `grow` times its pixels (a
   walker passing the box he put down): the flow of a small object carried fast lags behind it. A moving region
   overlapping a carried mask at `same_iou` takes its place (seen again more fully).
4. The kept masks are cut out of the frame's regions as segments of their own where their object is not seen
   moving (there the segmenter's moving regions hold it already), less the pixels of the regions seen moving (a
   walker in front of the box keeps his); the regions they were cut from keep the rest. The association then
   gives a kept object the same id frame after frame (its mask overlaps its flow-warped previous self).

Run over the frames in both directions (`kept_masks` on the reversed sequence), the box is also cut out before it
was first seen moving: a static object at rest before it is carried is as rigid as after. Opt-in
(`segment.permanence`): on held-out scenes it halved the box's static leak but hardly moved its IoU
(docs/BENCH_PRECOMPUTE.md, "object permanence").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from dlrecon.flow.dis import warp
from dlrecon.semantics.instances import Packed

Flow = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass
class PermanenceParams:
    max_share: float = 0.05    # regions seen moving and smaller than this share of the image become kept objects
    min_px: int = 30           # ... with at least this many pixels at the working size; a smaller kept mask is dropped
    moving_share: float = 0.5  # share of a region's pixels seen moving for it to count as moving
    band_px: int = 2           # colour refinement band along a carried mask's outline, px at the working size
    colour_margin: float = 10.0  # Lab units: in the band, colour decides only where it is this much nearer one side
    reach_px: int = 8          # a region seen moving within this many px of a carried mask renews it (the flow lags a
    # small object carried fast: 12 px between keyframes)
    grow: float = 2.0          # ... unless those regions hold more than this many times the carried mask's pixels
    partial: float = 0.7       # a moving region smaller than this share of the carried mask is united with it
    same_iou: float = 0.3      # two kept masks overlapping at this IoU are one object (the older stays; forward and
    # backward ones are united)


def _disk(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    return np.count_nonzero(a & b) / union if union else 0.0


def refine(mask: np.ndarray, lab: np.ndarray, band_px: int, margin: float) -> np.ndarray:
    """bool [h, w]: `mask` (bool [h, w]) with each pixel of its outline band (`band_px` either side) given to the
    nearer colour (lab float32 [h, w, 3], smoothed: a pixel's colour, not its texture's noise) of the two: the
    mask's inner mean or the mean of the ring outside the band; where neither is `margin` nearer, the mask keeps
    its own say. Works on the mask's bounding box."""
    ys, xs = np.nonzero(mask)
    if band_px <= 0 or not len(ys):
        return mask
    h, w = mask.shape
    r = 2 * band_px + 3
    y0, y1, x0, x1 = max(ys.min() - r, 0), min(ys.max() + r + 1, h), max(xs.min() - r, 0), min(xs.max() + r + 1, w)
    m8 = mask[y0:y1, x0:x1].astype(np.uint8)
    inner = cv2.erode(m8, _disk(band_px)).astype(bool)
    outer = cv2.dilate(m8, _disk(band_px)).astype(bool)
    ring = cv2.dilate(m8, _disk(2 * band_px + 2)).astype(bool) & ~outer
    if not inner.any() or not ring.any():
        return mask
    crop = lab[y0:y1, x0:x1]
    d_in = np.linalg.norm(crop - crop[inner].mean(0), axis=2)
    d_out = np.linalg.norm(crop - crop[ring].mean(0), axis=2)
    decide = outer & ~inner & (np.abs(d_in - d_out) > margin)
    out = mask.copy()
    out[y0:y1, x0:x1][decide] = (d_in < d_out)[decide]
    return out


def kept_masks(grays: list[np.ndarray], labs: list[np.ndarray], regions: list[np.ndarray], moving: list[np.ndarray],
               p: PermanenceParams, flow: Flow) -> tuple[list[dict[int, np.ndarray]], list[set[int]]]:
    """(per frame, in the order given, the kept objects' masks {object: bool [h, w]} (the module docstring, 1-3);
    per frame, the objects among them seen moving there: their masks are the segmenter's own moving regions).

    grays uint8 [h, w] and labs float32 [h, w, 3] per frame at the working size; regions uint16 [h, w] (the
    segmenter's packed labels there, 0 = background, k = region k); moving float [n + 1] the share of each region's
    pixels seen moving (moving[0] = 0); flow(a, b) float32 [h, w, 2] from grey image a to b."""
    out: list[dict[int, np.ndarray]] = []
    seen: list[set[int]] = []
    objects: dict[int, np.ndarray] = {}
    next_k = 0
    prev = None
    for gray, lab, reg, mov in zip(grays, labs, regions, moving):
        h, w = gray.shape
        lab = cv2.GaussianBlur(lab, (0, 0), 1.0)  # (for `refine`)
        n = len(mov) - 1
        area = np.bincount(reg.ravel(), minlength=n + 1)[: n + 1]
        is_moving = (np.asarray(mov) > p.moving_share) & (area >= p.min_px) & (area <= p.max_share * h * w)
        is_moving[0] = False
        kept: dict[int, np.ndarray] = {}
        claimed = np.zeros(n + 1, bool)
        renewed: set[int] = set()  # kept objects seen moving in this frame
        if prev is not None and objects:
            back = flow(gray, prev)  # this frame -> the last one: each pixel looks up where it was
            for k, m in objects.items():
                carried = np.nan_to_num(warp(m.astype(np.float32)[..., None], back)[..., 0]) > 0.5
                near = cv2.dilate(carried.astype(np.uint8), _disk(p.reach_px)).astype(bool)
                inside = np.bincount(reg[near].ravel(), minlength=n + 1)[: n + 1]
                near_ids = is_moving & ~claimed & (inside > 0)
                fresh_ids = near_ids & (inside > 0.5 * area)
                if near_ids.any():
                    fresh_ids[int(np.argmax(np.where(near_ids, inside, -1)))] = True
                if fresh_ids.any() and area[fresh_ids].sum() <= p.grow * np.count_nonzero(carried):
                    # seen moving now: the region it overlaps most and those mostly inside its reach, unless they
                    # are much larger than it (a walker passing by the box he put down)
                    claimed |= fresh_ids
                    renewed.add(k)
                    m = fresh_ids[reg]
                    if np.count_nonzero(m) < p.partial * np.count_nonzero(carried):  # seen moving in part only
                        m |= refine(carried, lab, p.band_px, p.colour_margin)  # (it starts or stops moving)
                else:
                    m = refine(carried, lab, p.band_px, p.colour_margin)
                if p.min_px <= np.count_nonzero(m) <= p.max_share * h * w and \
                        not any(_iou(m, have) >= p.same_iou for have in kept.values()):
                    kept[k] = m
        first_new = next_k
        for r in np.flatnonzero(is_moving & ~claimed).tolist():
            rm = reg == r
            # seen again more fully (it grew past `grow` in one frame): the region takes the carried mask's place
            again = [k for k, m in kept.items() if k not in renewed and _iou(rm, m) >= p.same_iou]
            if again:
                kept[again[0]] = rm
                renewed.add(again[0])
                continue
            if any(np.count_nonzero(rm & m) > 0.5 * area[r] for m in kept.values()):
                continue
            kept[next_k] = rm
            next_k += 1
        objects = kept
        out.append(kept)
        seen.append(renewed | set(range(first_new, next_k)))
        prev = gray
    return out, seen


def both_ways(grays: list[np.ndarray], labs: list[np.ndarray], regions: list[np.ndarray], moving: list[np.ndarray],
              p: PermanenceParams, flow: Flow) -> list[list[np.ndarray]]:
    """Per frame, the masks [bool [h, w]] to cut out: those of `kept_masks` run forward and backward over the
    frames where their object is not seen moving (where it is, the segmenter's regions already hold it), less the
    pixels of the regions seen moving there (a walker in front of the box he put down keeps his pixels). A
    backward mask overlapping a forward one at `same_iou` is united with it, the rest are added."""
    fwd, fwd_seen = kept_masks(grays, labs, regions, moving, p, flow)
    bwd, bwd_seen = kept_masks(grays[::-1], labs[::-1], regions[::-1], moving[::-1], p, flow)
    bwd, bwd_seen = bwd[::-1], bwd_seen[::-1]
    out = []
    for f, fs, b, bs, reg, mov in zip(fwd, fwd_seen, bwd, bwd_seen, regions, moving):
        in_motion = (np.asarray(mov) > p.moving_share)[reg]
        masks = [m & ~in_motion for k, m in f.items() if k not in fs]
        for m in (m & ~in_motion for k, m in b.items() if k not in bs):
            for i, have in enumerate(masks):
                if _iou(m, have) >= p.same_iou:
                    masks[i] = have | m
                    break
            else:
                masks.append(m)
        out.append([m for m in masks if np.count_nonzero(m) >= p.min_px])
    return out


def cut_out(packed: Packed, masks: list[np.ndarray]) -> Packed:
    """`packed` (labels uint16 [H, W]) with each mask (bool [h, w] at any size, upsampled) painted in as a
    segment of its own (a later mask wins an overlap); the regions cut keep their other pixels, a region left
    without pixels is dropped. A new segment's moving share is the pixel mean of the regions it was cut from."""
    if not masks:
        return packed
    H, W = packed.labels.shape
    n = len(packed)
    labels = packed.labels.astype(np.int64)
    share_px = np.asarray([0.0] + list(packed.moving), np.float64)[labels]
    new_moving = []
    for i, m in enumerate(masks):
        if m.shape != (H, W):
            m = cv2.resize(m.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST).astype(bool)
        if m.any():
            labels[m] = n + 1 + i
        new_moving.append(float(share_px[m].mean()) if m.any() else 0.0)
    classes = list(packed.classes) + ["unknown"] * len(masks)
    scores = list(packed.scores) + [1.0] * len(masks)
    moving = list(packed.moving) + new_moving
    counts = np.bincount(labels.ravel(), minlength=n + len(masks) + 1)
    present = np.flatnonzero(counts[1:]) + 1
    lut = np.zeros(len(counts), np.uint16)
    lut[present] = np.arange(1, len(present) + 1)
    keep = (present - 1).tolist()
    return Packed(lut[labels], [classes[k] for k in keep], [scores[k] for k in keep], [moving[k] for k in keep])

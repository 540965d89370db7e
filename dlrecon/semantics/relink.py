"""Re-identification over the whole clip: the pieces of one moved object joined under one id (issue 21).

The after-track pass (dlrecon/semantics/posed.py) associates its keyframes in order, by flow-warped overlap and
appearance. A box that rests at A, is carried and rests at B is three pieces to it: the change cue's part at A
(before the pick-up), the region that moves with the walker, and the change cue's part at B (after the set-down);
nothing overlaps from one to the next, so each starts an id of its own. Offline all keyframes are known, so the
pieces are linked afterwards, as tracklets:

- a piece is a candidate when it can be a moved object: the caller says which ids are (a change part, or a region
  seen moving), it is small (`min_share` to `max_share` of the image), and its colour stands out from the ring around it by
  `min_contrast` (the floor where the box stood also changes once the box is gone, but looks like the floor
  around it);
- piece X links to piece Y when X's last keyframe lies before Y's first (its span: the keyframes where it has
  `span_share` of its median area, so that a remnant does not stretch it) (one object is not in two places at once:
  a static part of the box's colour, seen in the keyframes where the box is, never takes its id), at most
  `max_gap` keyframes before it, their median colours lie within `max_colour` Lab units and their median areas
  within a factor `max_area_ratio`;
- links are taken nearest in time first (then by colour distance), each piece with at most one piece before and
  one after it, so that a linked object is a chain of pieces in time (A, carried, B: not A to B past the carry).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class RelinkParams:
    max_share: float = 0.05      # pieces larger than this share of the image (median over their keyframes) never link
    min_share: float = 0.002     # ... nor smaller ones (the change cue's specks on textured static surfaces)
    min_px: int = 30             # a piece counts in a keyframe where it has at least this many pixels (working size)
    span_share: float = 0.5      # ... and its time span is the keyframes where it has this share of its median area
    min_contrast: float = 15.0   # Lab units (8-bit scale): its median colour against that of its ring
    ring_px: int = 4             # width of that ring, px
    max_colour: float = 12.0     # Lab units: largest distance between two linked pieces' median colours
    max_area_ratio: float = 2.5  # ... and largest ratio of their median areas
    max_gap: int = 12            # keyframes: largest gap between one piece's last keyframe and the next one's first


@dataclass
class Piece:
    """One id's summary over the keyframes where it has `min_px` pixels."""

    first: int                   # index of the first keyframe of its span (`span_share`; in the order given)
    last: int                    # ... and of the last
    area: float                  # median pixels
    colour: np.ndarray           # [3] median Lab
    contrast: float              # median Lab distance of its colour from its ring's


def pieces(ids: list[np.ndarray], labs: list[np.ndarray], candidates: set[int], p: RelinkParams) -> dict[int, Piece]:
    """{id: Piece} of the candidate ids in id maps ids (int [h, w] per keyframe, 0 none) over the keyframes' Lab
    images labs (float32 [h, w, 3], `graph._lab`), for those small enough (`max_share`)."""
    seen: dict[int, list] = {}
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * p.ring_px + 1,) * 2)
    for i, (m, lab) in enumerate(zip(ids, labs)):
        h, w = m.shape
        area = np.bincount(m.ravel())
        for k in np.flatnonzero(area >= p.min_px):
            if k == 0 or int(k) not in candidates or area[k] > p.max_share * h * w:
                continue
            ys, xs = np.nonzero(m == k)
            y0, y1 = max(ys.min() - p.ring_px, 0), min(ys.max() + p.ring_px + 1, h)
            x0, x1 = max(xs.min() - p.ring_px, 0), min(xs.max() + p.ring_px + 1, w)
            inside = m[y0:y1, x0:x1] == k
            ring = cv2.dilate(inside.astype(np.uint8), disk).astype(bool) & ~inside
            crop = lab[y0:y1, x0:x1]
            colour = np.median(crop[inside], axis=0)
            contrast = float(np.linalg.norm(colour - np.median(crop[ring], axis=0))) if ring.any() else 0.0
            seen.setdefault(int(k), []).append((i, float(area[k]), colour, contrast))
    out = {}
    for k, rows in seen.items():
        area = float(np.median([r[1] for r in rows]))
        span = [r[0] for r in rows if r[1] >= p.span_share * area]  # a remnant of it does not stretch its time
        out[k] = Piece(span[0], span[-1], area,
                       np.median(np.stack([r[2] for r in rows]), axis=0), float(np.median([r[3] for r in rows])))
    return out


def links(found: dict[int, Piece], p: RelinkParams, size: int) -> list[tuple[int, int]]:
    """The (earlier id, later id) pairs linked (the module docstring), nearest in time first; size: the pixels of
    an image at the working size."""
    ok = {k: q for k, q in found.items() if q.contrast >= p.min_contrast and q.area >= p.min_share * size}
    pairs = []
    for a, x in ok.items():
        for b, y in ok.items():
            gap = y.first - x.last
            if not 0 < gap <= p.max_gap:
                continue
            dist = float(np.linalg.norm(x.colour - y.colour))
            ratio = max(x.area, y.area) / max(min(x.area, y.area), 1.0)
            if dist <= p.max_colour and ratio <= p.max_area_ratio:
                pairs.append((gap, dist, a, b))
    after, before, out = set(), set(), []
    for _, _, a, b in sorted(pairs):
        if a in after or b in before:
            continue
        after.add(a)
        before.add(b)
        out.append((a, b))
    return out


def relink(ids: list[np.ndarray], labs: list[np.ndarray], candidates: set[int], p: RelinkParams = RelinkParams(),
           size: int = 0) -> np.ndarray:
    """int64 [size or max id + 1]: the id of every id once the linked pieces are one object (each chain under its
    oldest, i.e. smallest, id); ids, labs and candidates as `pieces`."""
    top = max([int(m.max()) for m in ids] + [size - 1, 0])
    lut = np.arange(top + 1, dtype=np.int64)
    for a, b in links(pieces(ids, labs, candidates, p), p, ids[0].size if ids else 0):
        ra, rb = lut[a], lut[b]
        keep, gone = min(ra, rb), max(ra, rb)
        lut[lut == gone] = keep
    return lut

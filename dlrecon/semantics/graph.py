"""The weights-free default segmenter: graph segmentation on colour (+ depth), merged into object-sized regions.

1. OpenCV's graph segmentation (Felzenszwalb-Huttenlocher) runs at a reduced working size on CIELAB colour and,
   when depth is given, on log-depth scaled so that a relative depth step weighs like a colour step: depth edges
   separate objects whose colours match their background.
2. A region adjacency graph merges neighbours whose shared boundary is weak (small colour and depth jumps across
   it, and similar region means), so the result is a handful of object-sized regions, not superpixel confetti.
3. Regions under `min_area` of the image join the neighbour they share the weakest boundary with.
4. Optionally (`motion`), a region whose pixels move against the camera's motion (DIS flow to a later frame minus
   the homography that fits the camera's motion) is split from the regions around it, which keeps a walker from
   being merged into the floor.

Every pixel belongs to exactly one region; all regions have class "unknown".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import cv2
import numpy as np

from dlrecon.semantics.instances import Instance


@dataclass
class GraphParams:
    long_side: int = 320          # working size of the segmentation, pixels (labels are upsampled to the frame)
    sigma: float = 0.8            # Gaussian pre-smoothing of the graph segmentation, pixels
    k: float = 400.0              # graph segmentation scale: larger -> larger initial regions
    min_size: int = 60            # graph segmentation minimum region size at the working size, pixels
    depth_scale: float = 120.0    # log-depth -> colour units (a 10 % depth step ~ 11 Lab units)
    normal_scale: float = 30.0    # unit-normal difference -> colour units (a right angle ~ 42)
    colour_weight: float = 0.5    # weight of colour in the merge cost without depth
    depth_colour_weight: float = 0.25  # weight of colour in the merge cost with depth (geometry decides more)
    merge_threshold: float = 20.0  # boundary cost under which two neighbours merge (Lab units)
    min_area: float = 0.002       # regions smaller than this share of the image join a neighbour
    motion_threshold: float = 3.0  # px at the working size: flow residual that marks a pixel as moving


def _lab(rgb: np.ndarray) -> np.ndarray:
    """float32 [h, w, 3] CIELAB through the 8-bit conversion (L*255/100, a+128, b+128), the fast path."""
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB).astype(np.float32)


def _fill_holes(depth: np.ndarray) -> Optional[np.ndarray]:
    """depth float32 [h, w] metres with holes (0) filled by the nearest valid value; None if none is valid."""
    valid = depth > 0
    if not valid.any():
        return None
    if valid.all():
        return depth.astype(np.float32)
    idx = cv2.distanceTransformWithLabels((~valid).astype(np.uint8), cv2.DIST_L2, 3,
                                          labelType=cv2.DIST_LABEL_PIXEL)[1]
    ys, xs = np.nonzero(valid)
    lut = np.zeros(idx.max() + 1, np.float32)
    lut[idx[ys, xs]] = depth[ys, xs]
    return lut[idx]


def _normals(depth: np.ndarray, fov_deg: float = 65.0) -> np.ndarray:
    """float32 [h, w, 3] unit surface normals from depth [h, w] metres (focal length from a nominal field of view:
    only normal differences matter here)."""
    h, w = depth.shape
    f = 0.5 * w / np.tan(np.radians(fov_deg) / 2)
    z = cv2.GaussianBlur(depth, (0, 0), 1.5)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    pts = np.dstack([(xs - w / 2) / f * z, (ys - h / 2) / f * z, z]).astype(np.float32)
    dx = cv2.Sobel(pts, cv2.CV_32F, 1, 0, ksize=3)
    dy = cv2.Sobel(pts, cv2.CV_32F, 0, 1, ksize=3)
    n = np.cross(dx, dy)
    return n / np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-9)


def _relabel(labels: np.ndarray) -> tuple[np.ndarray, int]:
    """Consecutive labels 0..n-1."""
    uniq, inv = np.unique(labels, return_inverse=True)
    return inv.reshape(labels.shape).astype(np.int32), len(uniq)


def _boundaries(labels: np.ndarray, feat: np.ndarray, n: int):
    """Adjacent region pairs (a < b) with boundary length and mean feature jump across the boundary."""
    pairs, jumps = [], []
    for la, lb, fa, fb in ((labels[:, :-1], labels[:, 1:], feat[:, :-1], feat[:, 1:]),
                           (labels[:-1], labels[1:], feat[:-1], feat[1:])):
        diff = la != lb
        a, b = la[diff].astype(np.int64), lb[diff].astype(np.int64)
        pairs.append(np.minimum(a, b) * n + np.maximum(a, b))
        jumps.append(np.linalg.norm(fa[diff] - fb[diff], axis=1))
    codes = np.concatenate(pairs)
    jump = np.concatenate(jumps)
    uniq, inv, length = np.unique(codes, return_inverse=True, return_counts=True)
    mean_jump = np.bincount(inv, jump, len(uniq)) / length
    return uniq // n, uniq % n, length, mean_jump


def _region_means(labels: np.ndarray, feat: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    flat = labels.ravel()
    area = np.bincount(flat, minlength=n).astype(np.float64)
    means = np.stack([np.bincount(flat, feat[..., c].ravel(), n) for c in range(feat.shape[2])], 1)
    return means / np.maximum(area, 1)[:, None], area


def _find(parent: np.ndarray, i: int) -> int:
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


def merge_regions(labels: np.ndarray, region_feat: np.ndarray, edge_feat: np.ndarray, threshold: float,
                  min_area: int, moving: Optional[np.ndarray] = None, rounds: int = 3) -> np.ndarray:
    """Merge adjacent regions of `labels` int [h, w] whose boundary cost is under `threshold`, then absorb
    regions smaller than `min_area` pixels.

    cost(a, b) = |mean region_feat(a) - mean region_feat(b)| + mean |edge_feat(p) - edge_feat(q)| over the pixel
    pairs (p, q) straddling their boundary; region_feat [h, w, C1], edge_feat [h, w, C2] float32.
    `moving` bool [n] (per input region) forbids merging moving with static regions.
    Returns consecutive int32 labels."""
    labels, n = _relabel(labels)
    move = None if moving is None else np.asarray(moving, bool)
    for r in range(rounds + 1):
        if n <= 1:
            break
        a, b, length, jump = _boundaries(labels, edge_feat, n)
        means, area = _region_means(labels, region_feat, n)
        cost = jump + np.linalg.norm(means[a] - means[b], axis=1)
        if move is not None:
            cost = np.where(move[a] != move[b], np.inf, cost)
        parent = np.arange(n)
        if r < rounds:  # threshold merging, cheapest boundaries first
            for i in np.argsort(cost):
                if cost[i] >= threshold:
                    break
                ra, rb = _find(parent, a[i]), _find(parent, b[i])
                if ra != rb:
                    parent[max(ra, rb)] = min(ra, rb)
        else:  # small regions join the neighbour with the cheapest boundary (longest if tied)
            small = area < min_area
            if not small.any():
                break
            key = cost - 1e-6 * length
            best = np.full(n, -1)
            best_key = np.full(n, np.inf)
            for i in np.argsort(key)[::-1]:  # cheapest last, so it wins
                for s, o in ((a[i], b[i]), (b[i], a[i])):
                    if small[s] and np.isfinite(key[i]) and key[i] <= best_key[s]:
                        best[s], best_key[s] = o, key[i]
            for s in np.nonzero(small & (best >= 0))[0]:
                rs, ro = _find(parent, s), _find(parent, best[s])
                if rs != ro:
                    parent[max(rs, ro)] = min(rs, ro)
        roots = np.array([_find(parent, i) for i in range(n)])
        if move is not None:
            move = np.array([move[roots == i].any() for i in np.unique(roots)]) if len(roots) else move
        labels, n = _relabel(roots[labels])
    return labels


def motion_mask(gray: np.ndarray, gray_next: np.ndarray, threshold: float) -> np.ndarray:
    """bool [h, w]: pixels whose DIS flow to a later frame departs from the camera's homography by > threshold px."""
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
    flow = dis.calc(gray, gray_next, None)
    h, w = gray.shape
    ys, xs = np.mgrid[0:h:8, 0:w:8]
    src = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)
    dst = src + flow[ys.ravel(), xs.ravel()]
    H, _ = cv2.findHomography(src, dst, cv2.RANSAC, 1.0)
    if H is None:
        return np.zeros((h, w), bool)
    gy, gx = np.mgrid[0:h, 0:w].astype(np.float32)
    pts = np.stack([gx, gy], -1).reshape(-1, 1, 2)
    pred = cv2.perspectiveTransform(pts, H).reshape(h, w, 2)
    residual = np.linalg.norm(np.stack([gx, gy], -1) + flow - pred, axis=-1)
    return residual > threshold


class GraphSegmenter:
    """Weights-free instance segmentation of any frame (see the module docstring).

    `next_frame(index)` (optional) returns the RGB frame used for the motion cue, or None.
    """

    def __init__(self, params: GraphParams = GraphParams(),
                 next_frame: Optional[Callable[[int], Optional[np.ndarray]]] = None):
        self.p = params
        self.next_frame = next_frame
        self._gs = cv2.ximgproc.segmentation.createGraphSegmentation(params.sigma, params.k, params.min_size)

    def label_map(self, rgb: np.ndarray, depth: Optional[np.ndarray] = None, index: int = 0) -> np.ndarray:
        """int32 [H, W] region labels 0..n-1 for rgb uint8 [H, W, 3] (+ depth float32 [H, W] metres)."""
        H, W = rgb.shape[:2]
        s = min(1.0, self.p.long_side / max(H, W))
        w, h = max(1, round(W * s)), max(1, round(H * s))
        small = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA) if s < 1 else rgb
        dsmall = None
        if depth is not None:
            dsmall = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST) if s < 1 else depth
        lab = _lab(small)
        geo = None
        if dsmall is not None:
            filled = _fill_holes(dsmall)
            if filled is not None:
                geo = (np.log(np.maximum(filled, 1e-3)) * self.p.depth_scale)[..., None]
        feat = lab if geo is None else np.dstack([lab, geo])
        labels = self._gs.processImage(feat)
        moving = None
        if self.next_frame is not None:
            nxt = self.next_frame(index)
            if nxt is not None:
                g0 = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)
                g1 = cv2.cvtColor(cv2.resize(nxt, (w, h), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)
                mv = motion_mask(g0, g1, self.p.motion_threshold)
                labels, n = _relabel(labels)
                frac = np.bincount(labels.ravel(), mv.ravel(), n) / np.maximum(np.bincount(labels.ravel(), minlength=n), 1)
                moving = frac > 0.5
        lab_s = cv2.GaussianBlur(lab, (0, 0), 1.0)
        if geo is None:
            region_feat = edge_feat = lab_s * self.p.colour_weight
        else:
            colour = lab_s * self.p.depth_colour_weight
            # normals compare as region means (planes keep one normal; creases blur out pixel to pixel)
            region_feat = np.dstack([colour, _normals(filled) * self.p.normal_scale])
            edge_feat = np.dstack([cv2.GaussianBlur(geo, (0, 0), 1.0)[..., None], colour])
        merged = merge_regions(labels, region_feat, edge_feat, self.p.merge_threshold,
                               int(self.p.min_area * w * h), moving)
        if s < 1:
            merged = cv2.resize(merged.astype(np.uint16), (W, H), interpolation=cv2.INTER_NEAREST).astype(np.int32)
        return merged

    def __call__(self, rgb: np.ndarray, depth: Optional[np.ndarray] = None, index: int = 0) -> list[Instance]:
        labels = self.label_map(rgb, depth, index)
        return [Instance(labels == k) for k in range(int(labels.max()) + 1) if (labels == k).any()]

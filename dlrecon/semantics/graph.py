"""The weights-free default segmenter: graph segmentation on colour (+ depth), merged into object-sized regions.

1. Graph segmentation (Felzenszwalb-Huttenlocher: OpenCV contrib's algorithm, run by our C++ library that sorts
   the edges by counting; OpenCV's own where no compiler is found) runs at a reduced working size on CIELAB colour and,
   when depth is given, on log-depth scaled so that a relative depth step weighs like a colour step: depth edges
   separate objects whose colours match their background.
2. A region adjacency graph merges neighbours whose shared boundary is weak (small colour and depth jumps across
   it, and similar region means), so the result is a handful of object-sized regions, not superpixel confetti.
   Geometry comes before colour: two regions whose boundary has a mean log-depth jump over `depth_edge` never
   merge, however alike their colours (a box lifted off a table of its colour).
3. Regions under `min_area` of the image join the neighbour they share the weakest boundary with.
4. With a motion cue, a region whose pixels move against the camera's motion is kept apart from the still
   regions around it (a walker is not merged into the floor), and adjacent moving regions at a continuous depth
   are merged (a walker's head, torso and legs become one object). Two cues:
   - `rigid` (needs depth and intrinsics): the camera's motion to the next frame from DIS flow and the depth by
     robust PnP; a pixel moves when its flow departs from the rigid prediction of its 3D point. Parallax is
     part of the prediction, so near still objects do not look like movers;
   - `homography` (monocular, no depth): the flow to a frame `gap` ahead against up to `planes` homographies
     fitted one after another by RANSAC (a room is walls, floor and furniture faces: each plane's parallax is
     one homography), a pixel's residual being its distance to the best of them. The threshold is relative to
     the frame's median residual (the parallax no plane explains), so a translating camera does not make the
     whole scene move. The residual also enters the graph segmentation as a feature and every region is cut
     along the moving pixels, so that a walker in front of a wall of its own colour is cut from it; adjacent
     moving regions with alike mean flows are one object. (Opt-in, `precompute.motion=homography`: measured on
     the generator it cost more ids than it gave; docs/BENCH_PRECOMPUTE.md.)
5. A region (not seen moving) that covers more than `max_share` of the image is background: label -1, id 0
   downstream, never an object the tracker could call dynamic.

Every pixel belongs to exactly one region or to the background; all regions have class "unknown".
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Callable, Optional

import cv2
import numpy as np

from dlrecon.flow.dis import DisFlow
from dlrecon.native import SharedLibrary
from dlrecon.semantics.instances import UNKNOWN, Instance, Packed

FELZENSZWALB = SharedLibrary("felzenszwalb", Path(__file__).parent / "csrc" / "felzenszwalb.cpp", "graph segmentation")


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
    motion_share: float = 0.5     # share of moving pixels that makes a region moving
    motion_depth_jump: float = 12.0  # adjacent moving regions merge under this mean boundary log-depth jump (colour units)
    # --- the monocular (homography) cue and the geometry rules (not in the paper)
    planes: int = 4               # homographies fitted one after another to the static scene's flow
    plane_threshold: float = 1.0  # RANSAC inlier distance of each homography, px at the working size
    mono_threshold: float = 1.5   # px at the working size: smallest residual that marks a pixel as moving
    mono_relative: float = 2.5    # ... or this many times the frame's median residual, when larger (parallax)
    motion_scale: float = 12.0    # residual / threshold (clipped to 2) -> colour units in the graph segmentation
    comoving_flow: float = 3.0    # px at the working size: adjacent moving regions with closer mean flows merge
    depth_edge: float = 9.0       # mean boundary log-depth jump (colour units: ~8 % step) that forbids a merge
    max_share: float = 0.3        # a still region larger than this share of the image is background


# _pair_sums counts region pairs in a table of n^2 bins up to this size (64 MB of int64), else sorts them
BINCOUNT_CODES = 1 << 23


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


@lru_cache(maxsize=4)
def _pixel_grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """(ys, xs) float32 [h, w] pixel coordinates, read-only, cached per size."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    ys.setflags(write=False)
    xs.setflags(write=False)
    return ys, xs


def _normals(depth: np.ndarray, fov_deg: float = 65.0) -> np.ndarray:
    """float32 [h, w, 3] unit surface normals from depth [h, w] metres (focal length from a nominal field of view:
    only normal differences matter here): the cross product of the 3D points' Sobel derivatives along x and y."""
    h, w = depth.shape
    f = 0.5 * w / np.tan(np.radians(fov_deg) / 2)
    z = cv2.GaussianBlur(depth, (0, 0), 1.5)
    ys, xs = _pixel_grid(h, w)
    pts = np.empty((h, w, 3), np.float32)
    np.multiply((xs - w / 2) / f, z, out=pts[..., 0])
    np.multiply((ys - h / 2) / f, z, out=pts[..., 1])
    pts[..., 2] = z
    dx = cv2.Sobel(pts, cv2.CV_32F, 1, 0, ksize=3)
    dy = cv2.Sobel(pts, cv2.CV_32F, 0, 1, ksize=3)
    n = np.empty_like(dx)
    for c, (i, j) in enumerate(((1, 2), (2, 0), (0, 1))):  # n = dx x dy, as np.cross computes it
        np.subtract(dx[..., i] * dy[..., j], dx[..., j] * dy[..., i], out=n[..., c])
    norm = np.sqrt(n[..., 0] * n[..., 0] + n[..., 1] * n[..., 1] + n[..., 2] * n[..., 2])
    n /= np.maximum(norm, 1e-9)[..., None]
    return n


def felzenszwalb(feat: np.ndarray, sigma: float, k: float, min_size: int) -> np.ndarray:
    """int32 [h, w] region labels 0..n-1 (numbered in raster order of their first pixel) of feat [h, w] or
    [h, w, C]: Gaussian smoothing by `sigma` px, then the 4-connected Felzenszwalb-Huttenlocher segmentation with
    scale `k` and minimum region size `min_size`, as OpenCV's ximgproc GraphSegmentation computes it (the same
    partition up to the order of equal edge weights). Needs the C++ library (FELZENSZWALB.available)."""
    lib = FELZENSZWALB.load()
    smooth = cv2.GaussianBlur(np.asarray(feat, np.float32), (0, 0), sigma, sigmaY=sigma)
    smooth = np.ascontiguousarray(smooth.reshape(feat.shape[0], feat.shape[1], -1))
    h, w, c = smooth.shape
    out = np.empty((h, w), np.int32)
    lib.dl_felzenszwalb(smooth.ctypes.data_as(ctypes.c_void_p), ctypes.c_int(h), ctypes.c_int(w), ctypes.c_int(c),
                        ctypes.c_float(k), ctypes.c_int(min_size), out.ctypes.data_as(ctypes.c_void_p))
    return out


def _relabel(labels: np.ndarray) -> tuple[np.ndarray, int]:
    """Consecutive labels 0..n-1 (labels >= 0), in the order of the old values: np.unique's inverse, found by
    counting instead of sorting."""
    present = np.bincount(labels.ravel()) > 0
    lut = (np.cumsum(present) - 1).astype(np.int32)
    return lut[labels], int(present.sum())


def _jumps(feat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """|feat(p) - feat(q)| for every horizontal and every vertical pixel pair of feat [h, w, C]."""
    return np.linalg.norm(feat[:, :-1] - feat[:, 1:], axis=2), np.linalg.norm(feat[:-1] - feat[1:], axis=2)


def _pair_sums(labels: np.ndarray, jumps: tuple[np.ndarray, np.ndarray], n: int):
    """Adjacent region pairs (a < b, in increasing a * n + b) with boundary length (pixel pairs straddling it) and
    the sum of the feature jumps across it (`jumps`: `_jumps` of the feature)."""
    pairs, along = [], []
    for la, lb, jump in ((labels[:, :-1], labels[:, 1:], jumps[0]), (labels[:-1], labels[1:], jumps[1])):
        diff = la != lb
        a, b = la[diff].astype(np.int64), lb[diff].astype(np.int64)
        pairs.append(np.minimum(a, b) * n + np.maximum(a, b))
        along.append(jump[diff])
    codes = np.concatenate(pairs)
    jump = np.concatenate(along)
    if n * n <= BINCOUNT_CODES:  # counting over every possible pair beats sorting the boundary pixels
        counts = np.bincount(codes, minlength=n * n)
        uniq = np.flatnonzero(counts)
        length = counts[uniq]
        jump_sum = np.bincount(codes, jump, n * n)[uniq]
    else:
        uniq, inv, length = np.unique(codes, return_inverse=True, return_counts=True)
        jump_sum = np.bincount(inv, jump, len(uniq))
    return uniq // n, uniq % n, length, jump_sum


def _boundaries(labels: np.ndarray, jumps: tuple[np.ndarray, np.ndarray], n: int):
    """Adjacent region pairs (a < b) with boundary length and mean feature jump across the boundary
    (`jumps`: `_jumps` of the feature)."""
    a, b, length, jump_sum = _pair_sums(labels, jumps, n)
    return a, b, length, jump_sum / length


def _planes(feat: np.ndarray) -> list[np.ndarray]:
    """The channels of feat [h, w, C] as contiguous float64 rows, the weights np.bincount wants."""
    return [np.ascontiguousarray(feat[..., c], dtype=np.float64).ravel() for c in range(feat.shape[2])]


def _roots(parent: np.ndarray) -> np.ndarray:
    """The root of every node of a union-find forest whose parents have lower indices (pointer jumping)."""
    roots = parent.copy()
    while True:
        nxt = roots[roots]
        if np.array_equal(nxt, roots):
            return roots
        roots = nxt


def _find(parent: list[int], i: int) -> int:
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


def merge_regions(labels: np.ndarray, region_feat: np.ndarray, edge_feat: np.ndarray, threshold: float,
                  min_area: int, moving: Optional[np.ndarray] = None, rounds: int = 3,
                  barrier_feat: Optional[np.ndarray] = None, barrier: float = np.inf) -> np.ndarray:
    """Merge adjacent regions of `labels` int [h, w] whose boundary cost is under `threshold`, then absorb
    regions smaller than `min_area` pixels.

    cost(a, b) = |mean region_feat(a) - mean region_feat(b)| + mean |edge_feat(p) - edge_feat(q)| over the pixel
    pairs (p, q) straddling their boundary; region_feat [h, w, C1], edge_feat [h, w, C2] float32.
    `moving` bool [n] (per input region) forbids merging moving with static regions; two regions whose boundary
    has a mean jump of `barrier_feat` [h, w, C3] (log-depth) above `barrier` never merge (a depth edge).
    The pixels are read once: a merged region's feature sums, area and boundaries are the sums over its parts.
    Returns consecutive int32 labels."""
    labels, n = _relabel(labels)
    move = None if moving is None else np.asarray(moving, bool)
    flat = labels.ravel()
    area = np.bincount(flat, minlength=n).astype(np.float64)
    sums = np.stack([np.bincount(flat, plane, n) for plane in _planes(region_feat)], 1)
    a, b, length, jump_sum = _pair_sums(labels, _jumps(edge_feat), n)
    wall_sum = None if barrier_feat is None else _pair_sums(labels, _jumps(barrier_feat), n)[3]
    region = np.arange(n)  # the current region of every input region
    for r in range(rounds + 1):
        if n <= 1:
            break
        means = sums / np.maximum(area, 1)[:, None]
        cost = jump_sum / length + np.linalg.norm(means[a] - means[b], axis=1)
        if move is not None:
            cost = np.where(move[a] != move[b], np.inf, cost)
        if wall_sum is not None:
            cost = np.where(wall_sum / length > barrier, np.inf, cost)
        parent = list(range(n))  # Python ints: the loops below index scalars
        if r < rounds:  # threshold merging, cheapest boundaries first
            order = np.argsort(cost)
            order = order[cost[order] < threshold]
            for ai, bi in zip(a[order].tolist(), b[order].tolist()):
                ra, rb = _find(parent, ai), _find(parent, bi)
                if ra != rb:
                    parent[max(ra, rb)] = min(ra, rb)
        else:  # small regions join the neighbour with the cheapest boundary (longest if tied)
            small = area < min_area
            if not small.any():
                break
            key = cost - 1e-6 * length
            best = np.full(n, -1)
            best_key = np.full(n, np.inf)
            order = np.argsort(key)[::-1]  # cheapest last, so it wins
            order = order[np.isfinite(key[order]) & (small[a[order]] | small[b[order]])]
            for ai, bi, ki in zip(a[order].tolist(), b[order].tolist(), key[order].tolist()):
                for s, o in ((ai, bi), (bi, ai)):
                    if small[s] and ki <= best_key[s]:
                        best[s], best_key[s] = o, ki
            joining = np.nonzero(small & (best >= 0))[0]
            for s, o in zip(joining.tolist(), best[joining].tolist()):
                rs, ro = _find(parent, s), _find(parent, o)
                if rs != ro:
                    parent[max(rs, ro)] = min(rs, ro)
        roots = _roots(np.asarray(parent))
        if move is not None and len(roots):
            # a merged region moves when any of its parts did
            move = (np.bincount(roots, move, n) > 0)[np.bincount(roots, minlength=n) > 0]
        new, m = _relabel(roots)  # in the order of the roots, the lowest index of each merged region
        area = np.bincount(new, area, m)
        sums = np.stack([np.bincount(new, sums[:, c], m) for c in range(sums.shape[1])], 1)
        a, b = np.minimum(new[a], new[b]), np.maximum(new[a], new[b])
        inside = a == b
        codes = (a * m + b)[~inside]
        uniq, inv = np.unique(codes, return_inverse=True)
        length = np.bincount(inv, length[~inside], len(uniq)).astype(np.int64)
        jump_sum = np.bincount(inv, jump_sum[~inside], len(uniq))
        if wall_sum is not None:
            wall_sum = np.bincount(inv, wall_sum[~inside], len(uniq))
        a, b = uniq // m, uniq % m
        region = new[region]
        n = m
    return region[labels].astype(np.int32)


def planar_residual(flow: np.ndarray, planes: int = 4, threshold: float = 1.0, step: int = 8,
                    min_support: float = 0.15) -> Optional[np.ndarray]:
    """float32 [h, w]: distance (pixels) of each pixel's flow [h, w, 2] from the best of up to `planes`
    homographies of the camera's motion, fitted one after another by RANSAC (inlier distance `threshold` px) on
    a grid of every `step`-th pixel, each on the points the ones before left over; a homography must hold at
    least `min_support` of the grid. None when not even one is found.

    A homography is the camera's motion exactly for a plane (or a pure rotation): a room's walls, floor and
    furniture faces are each one, so the residual left is the movers' plus the parallax of what is not planar.
    A mover that is itself planar and large (a walker seen side-on, a pushed box's face) would be explained by a
    homography of its own, as a static plane at another depth would (from two frames the two cannot be told
    apart): `min_support` keeps planes to what is larger than such a mover."""
    h, w = flow.shape[:2]
    ys, xs = np.mgrid[step // 2:h:step, step // 2:w:step]
    src = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)
    dst = src + flow[ys.ravel(), xs.ravel()]
    left = np.ones(len(src), bool)
    gy, gx = _pixel_grid(h, w)
    at = np.dstack([gx + flow[..., 0], gy + flow[..., 1]])
    pts = np.dstack([gx, gy]).reshape(-1, 1, 2)
    best = None
    for _ in range(planes):
        if left.sum() < max(8, min_support * len(src)):
            break
        H, inl = cv2.findHomography(src[left], dst[left], cv2.USAC_FAST, threshold)
        if H is None or inl is None or inl.sum() < max(8, min_support * len(src)):
            break
        idx = np.flatnonzero(left)
        left[idx[inl.ravel() > 0]] = False
        d = at - cv2.perspectiveTransform(pts, H).reshape(h, w, 2)
        r = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])
        best = r if best is None else np.minimum(best, r)
    return best


def rigid_motion_residual(flow: np.ndarray, depth: np.ndarray, K: np.ndarray,
                          step: int = 6, threshold: float = 1.5) -> Optional[np.ndarray]:
    """float32 [h, w]: how far each pixel's flow to the next frame departs from where the camera's motion
    takes its 3D point (pixels); None when the motion cannot be found (too few points with depth or inliers).

    flow float32 [h, w, 2] pixels to the next frame; depth float32 [h, w] metres (0 = none); K 3x3 at this
    size. The camera's motion is robust PnP (RANSAC, `threshold` px) on a grid of every `step`-th pixel,
    refined on its inliers: moving pixels are the outliers of one rigid motion."""
    h, w = flow.shape[:2]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    ys, xs = np.mgrid[0:h:step, 0:w:step]
    ys, xs = ys.ravel(), xs.ravel()
    z = depth[ys, xs]
    ok = z > 0
    if ok.sum() < 12:
        return None
    pts = np.stack([(xs - cx) / fx * z, (ys - cy) / fy * z, z], 1)[ok].astype(np.float64)
    uv = (np.stack([xs, ys], 1)[ok] + flow[ys[ok], xs[ok]]).astype(np.float64)
    found, rvec, tvec, inl = cv2.solvePnPRansac(pts, uv, K, None, reprojectionError=threshold, iterationsCount=300,
                                                confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    if not found or inl is None or len(inl) < max(12, 0.2 * len(pts)):
        return None
    _, rvec, tvec = cv2.solvePnP(pts[inl[:, 0]], uv[inl[:, 0]], K, None, rvec, tvec, True, cv2.SOLVEPNP_ITERATIVE)
    R = cv2.Rodrigues(rvec)[0].astype(np.float32)
    t = tvec.ravel().astype(np.float32)
    gy, gx = _pixel_grid(h, w)
    valid = depth > 0
    z = np.where(valid, depth, 1.0).astype(np.float32)
    x, y = (gx - cx) / fx * z, (gy - cy) / fy * z
    cam = [R[r, 0] * x + R[r, 1] * y + R[r, 2] * z + t[r] for r in range(3)]
    zc = np.maximum(cam[2], 1e-6)
    du = gx + flow[..., 0] - (fx * cam[0] / zc + cx)
    dv = gy + flow[..., 1] - (fy * cam[1] / zc + cy)
    return np.where(valid & (cam[2] > 1e-6), np.sqrt(du * du + dv * dv), 0.0).astype(np.float32)


def moving_regions(labels: np.ndarray, moving_px: np.ndarray, share: float) -> np.ndarray:
    """bool [n]: regions of `labels` int [h, w] (0..n-1) more than `share` of whose pixels are in moving_px."""
    n = int(labels.max()) + 1
    frac = np.bincount(labels.ravel(), moving_px.ravel(), n) / np.maximum(np.bincount(labels.ravel(), minlength=n), 1)
    return frac > share


def merge_moving(labels: np.ndarray, moving: np.ndarray, geo: Optional[np.ndarray], max_jump: float,
                 flow: Optional[np.ndarray] = None, max_flow: float = np.inf) -> np.ndarray:
    """Merge adjacent moving regions (moving: bool [n] per label of `labels` int [h, w], labels 0..n-1) whose
    boundary has a mean jump of `geo` [h, w, 1] (log-depth in colour units) under `max_jump` (no depth: None),
    and, with `flow` [h, w, 2], whose mean flows differ by less than `max_flow` px (two walkers stay two)."""
    n = int(labels.max()) + 1
    if moving.sum() < 2:
        return labels
    if geo is None:
        geo = np.zeros(labels.shape + (1,), np.float32)
    a, b, _, jump = _boundaries(labels, _jumps(geo), n)
    parent = list(range(n))
    pick = moving[a] & moving[b] & (jump < max_jump)
    if flow is not None:
        flat = labels.ravel()
        count = np.maximum(np.bincount(flat, minlength=n), 1)
        mean = np.stack([np.bincount(flat, flow[..., c].ravel(), n) / count for c in range(2)], 1)
        pick &= np.linalg.norm(mean[a] - mean[b], axis=1) < max_flow
    for ai, bi in zip(a[pick].tolist(), b[pick].tolist()):
        ra, rb = _find(parent, ai), _find(parent, bi)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    return _relabel(_roots(np.asarray(parent))[labels])[0]


class GraphSegmenter:
    """Weights-free instance segmentation of any frame (see the module docstring).

    `next_frame(index)` (optional) returns the RGB frame used for the motion cue, or None; with `K` (3x3, pixels
    of the input frames) and depth, the cue is `rigid`, else `homography`.
    """

    def __init__(self, params: GraphParams = GraphParams(),
                 next_frame: Optional[Callable[[int], Optional[np.ndarray]]] = None,
                 K: Optional[np.ndarray] = None):
        self.p = params
        self.next_frame = next_frame
        self.K = None if K is None else np.asarray(K, np.float64)
        # built once per segmenter (a worker process), not per frame: the rigid cue wants the finer flow
        self._rigid_flow = DisFlow("medium")
        self._homography_flow = DisFlow("fast")
        self._gs = None
        if not FELZENSZWALB.available("OpenCV's graph segmentation (slower)"):
            self._gs = cv2.ximgproc.segmentation.createGraphSegmentation(params.sigma, params.k, params.min_size)

    def _initial(self, feat: np.ndarray) -> np.ndarray:
        if self._gs is not None:
            return self._gs.processImage(feat)
        return felzenszwalb(feat, self.p.sigma, self.p.k, self.p.min_size)

    def label_map(self, rgb: np.ndarray, depth: Optional[np.ndarray] = None, index: int = 0) -> np.ndarray:
        """int32 [H, W] region labels 0..n-1 for rgb uint8 [H, W, 3] (+ depth float32 [H, W] metres)."""
        return self.segment(rgb, depth, index)[0]

    def segment(self, rgb: np.ndarray, depth: Optional[np.ndarray] = None, index: int = 0,
                motion: Optional[tuple[np.ndarray, np.ndarray]] = None) -> tuple[np.ndarray, Optional[np.ndarray]]:
        """(labels int32 [H, W]: regions 0..n-1 and -1 for the background (module docstring, 5), float [n] share
        of each region's pixels seen moving, None without a motion cue) for rgb uint8 [H, W, 3] (+ depth float32
        [H, W] metres).

        `motion` (optional) is a cue from outside in place of the segmenter's own: (soft [H, W] float, the
        residual over its threshold clipped to [0, 2] (a pixel moves above 1), flow [H, W, 2] pixels to a
        neighbour frame), used as the homography cue's residual is (a feature, a cut along the moving pixels,
        co-moving merges), or with flow None as the rigid cue's moving pixels are (soft > 1): the rigid cue of
        the track stage's poses and depth (dlrecon/semantics/posed.py)."""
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
        if motion is None:
            mv, flow, res_feat = self._motion(small, dsmall, index, W, H)
        else:
            mv, flow, res_feat = self._given_motion(motion, w, h, W)
        feat = lab if geo is None else np.dstack([lab, geo])
        if res_feat is not None:  # the motion residual cuts regions where colour (and depth) cannot
            feat = np.dstack([feat, res_feat])
        labels = self._initial(feat)
        moving = None
        if mv is not None:
            if flow is not None:  # monocular: cut every region along the (opened) moving pixels' outline
                hard = cv2.morphologyEx((mv > self.p.motion_share).astype(np.uint8), cv2.MORPH_OPEN,
                                        cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
                labels = labels.astype(np.int64) * 2 + hard  # (a label's pieces need not be connected)
            labels = _relabel(labels)[0]
            moving = moving_regions(labels, mv, self.p.motion_share)
        lab_s = cv2.GaussianBlur(lab, (0, 0), 1.0)
        if geo is None:
            region_feat = edge_feat = lab_s * self.p.colour_weight
        else:
            colour = lab_s * self.p.depth_colour_weight
            # normals compare as region means (planes keep one normal; creases blur out pixel to pixel)
            region_feat = np.dstack([colour, _normals(filled) * self.p.normal_scale])
            edge_feat = np.dstack([cv2.GaussianBlur(geo, (0, 0), 1.0)[..., None], colour])
        merged = merge_regions(labels, region_feat, edge_feat, self.p.merge_threshold,
                               int(self.p.min_area * w * h), moving, barrier_feat=geo, barrier=self.p.depth_edge)
        if mv is not None:
            blur = None if geo is None else cv2.GaussianBlur(geo, (0, 0), 1.0)[..., None]
            merged = merge_moving(merged, moving_regions(merged, mv, self.p.motion_share), blur,
                                  self.p.motion_depth_jump if blur is not None else np.inf,
                                  flow, self.p.comoving_flow)
        n = int(merged.max()) + 1
        area = np.bincount(merged.ravel(), minlength=n)
        share = None
        if mv is not None:
            share = np.bincount(merged.ravel(), mv.ravel(), n) / np.maximum(area, 1)
        # the background: still regions too large to be one object (a wall, or a room colour cannot split)
        background = area > self.p.max_share * merged.size
        if share is not None:
            background &= share <= self.p.motion_share
        keep = ~background
        lut = np.where(keep, np.cumsum(keep), 0).astype(np.int32)  # 1..m for objects, 0 for the background
        out = lut[merged]
        if share is not None:
            share = share[keep]
        if s < 1:
            out = cv2.resize(out.astype(np.uint16), (W, H), interpolation=cv2.INTER_NEAREST).astype(np.int32)
        return out - 1, share

    def _given_motion(self, motion: tuple[np.ndarray, np.ndarray], w: int, h: int, W: int):
        """`_motion`'s triple from a cue given from outside (see `segment`), at the working size w x h."""
        soft, flow = motion
        if soft.shape[:2] != (h, w):
            soft = cv2.resize(soft.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
            if flow is not None:
                flow = cv2.resize(flow.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) * (w / W)
        if flow is None:  # as the rigid cue: moving pixels only (no feature, no cut, no flow test)
            return soft > 1.0, None, None
        soft = np.clip(soft, 0.0, 2.0).astype(np.float32)
        return 0.5 * soft, flow.astype(np.float32), (soft * self.p.motion_scale)[..., None]

    def _motion(self, small: np.ndarray, dsmall: Optional[np.ndarray], index: int, W: int, H: int):
        """(moving pixels bool [h, w], flow [h, w, 2] of the homography cue, its residual as a feature [h, w, 1])
        at the working size; Nones where there is no cue (no next frame) or a part does not apply."""
        if self.next_frame is None:
            return None, None, None
        nxt = self.next_frame(index)
        if nxt is None:
            return None, None, None
        h, w = small.shape[:2]
        g0 = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)
        g1 = cv2.cvtColor(cv2.resize(nxt, (w, h), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)
        if self.K is not None and dsmall is not None:
            Ks = self.K.copy()
            Ks[0] *= w / W
            Ks[1] *= h / H
            res = rigid_motion_residual(self._rigid_flow(g0, g1), dsmall, Ks)
            return (None if res is None else res > self.p.motion_threshold), None, None
        flow = self._homography_flow(g0, g1)
        res = planar_residual(flow, self.p.planes, self.p.plane_threshold)
        if res is None:
            return None, None, None
        # relative to the parallax that no plane explains (the median pixel: the static scene's)
        thr = max(self.p.mono_threshold, self.p.mono_relative * float(np.median(res)))
        soft = np.minimum(res / thr, 2.0)
        # a region moves when its mean residual passes the threshold: half of this soft share (2 = twice it)
        return 0.5 * soft, flow, (soft * self.p.motion_scale)[..., None]

    def __call__(self, rgb: np.ndarray, depth: Optional[np.ndarray] = None, index: int = 0) -> list[Instance]:
        labels, share = self.segment(rgb, depth, index)
        present = np.flatnonzero(np.bincount(labels.ravel() + 1)[1:])
        return [Instance(labels == k, moving=0.0 if share is None else float(share[k])) for k in present.tolist()]

    def packed(self, rgb: np.ndarray, depth: Optional[np.ndarray] = None, index: int = 0,
               motion: Optional[tuple[np.ndarray, np.ndarray]] = None) -> Packed:
        """pack(self(rgb, depth, index)) without a mask per region: the label map renumbered from 1 (0: the
        background); `motion` as in `segment`."""
        labels, share = self.segment(rgb, depth, index, motion)
        counts = np.bincount(labels.ravel() + 1)
        counts[0] = 0
        present = np.flatnonzero(counts)  # a region may vanish in the upsampling
        lut = np.zeros(len(counts), np.uint16)
        lut[present] = np.arange(1, len(present) + 1)
        moving = [0.0] * len(present) if share is None else share[present - 1].astype(float).tolist()
        return Packed(lut[labels + 1], [UNKNOWN] * len(present), [1.0] * len(present), moving)

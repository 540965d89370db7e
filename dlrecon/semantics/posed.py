"""Segmentation after tracking: the rigid motion cue from the track stage's poses and BA depth.

Monocular, the precompute stage has no depth, so its graph segmenter has colour only (docs/BENCH_PRECOMPUTE.md:
held-out mover IoU 0.31-0.34 against 0.62-0.86 with the scene's depth). Once the track stage has run there are
poses for every frame and a dense BA depth per keyframe; this pass segments each keyframe again with them:

1. Depth: the keyframe's BA depth (one value per `track.grid_factor` pixels) is upsampled as log-depth, guided by
   the frame's grey image (a guided filter), so depth edges follow the image's edges. Rays whose depth ran off
   (BA depth far beyond the scene) are clamped to `far_factor` x the `far_quantile` of the keyframe's depths.
2. Motion: for each neighbour frame j (`offsets` frames away), the rigid flow of every pixel is where the BA
   depth and the relative pose T_j<-k take it; the observed flow is DIS flow k -> j. The residual (pixels at
   the working size) is their distance, the smallest over three depths per pixel (the upsampled one and the
   local minimum and maximum of the BA grid around it: a pixel on a depth edge is explained by one side's depth),
   and it counts only where the flow passes its forward-backward check (occlusions are not motion). Each
   neighbour's residual is divided by its threshold, max(`min_px`, `relative` x its median: the parallax the BA
   depth leaves unexplained); the cue is the mean over the neighbours that saw the pixel. The BA fitted each
   mover's depth to its flow along the epipolar lines of the BA's own edges, so one neighbour could explain a
   mover by a wrong depth; several neighbours at different gaps, before and after, cannot all be.
   With `contact` (the segment stage's default), that is a first cue: the keyframe is segmented with it, the
   regions it calls moving take the depth of the surface under them (`contact_depth`: the BA's depth of the floor
   under a walker's feet is 1.1-1.6x his true depth, his own fitted depth 2-4.6x it, walk s2), and the cue is computed again
   on that depth (the same flows); the segmentation below then also gets that depth.
3. Segmentation: the graph segmenter (dlrecon/semantics/graph.py) on colour + that depth, with the cue as its
   motion (a feature, a cut along the moving pixels, moving regions kept from still ones, co-moving neighbours
   merged); depth edges forbid merges there.
   With `permanence` (opt-in), small regions once seen moving keep a segment of their own in the keyframes where
   they are still, carried by flow both ways over the keyframes (dlrecon/semantics/permanence.py: a box put down).
   With `change` (opt-in), the change cue over long baselines (dlrecon/semantics/change.py: keyframe k's surface,
   carried into keyframes >= 10 frames away, contradicted by what they see) finds a moved object at rest before it
   is picked up and after it is put down; its parts where the flow cue sees no motion are cut out as segments.
4. Ids: the keyframes in order through the same temporal association as precompute (flow-warped overlap and
   appearance; its own id bar `tau_sim`, keyframes lying further apart than frames), so ids are stable over the
   keyframes; they are this pass's own, not precompute's.
   With `relink` (opt-in), the change parts keep an id by overlap only, and afterwards the pieces of one moved object
   (its change parts at rest at A and at B, its regions seen moving while carried) are linked under one id over the
   clip (dlrecon/semantics/relink.py: one after the other in time, alike in colour and size).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import cv2
import numpy as np

from dlrecon.config import PrecomputeConfig
from dlrecon.errors import DlreconError
from dlrecon.flow.dis import DisFlow, warp
from dlrecon.geometry.camera import Intrinsics, project_depth
from dlrecon.io.artifacts import TrackArtifact
from dlrecon.semantics.association import AssociationParams, Associator
from dlrecon.semantics.batch import _count, _id_counts, make_embedder
from dlrecon.semantics.change import CHANGED, ChangeParams, change_cue, changed_objects
from dlrecon.semantics.graph import GraphParams, GraphSegmenter, _lab
from dlrecon.semantics.instances import Packed
from dlrecon.semantics.permanence import PermanenceParams, both_ways, cut_out
from dlrecon.semantics.relink import RelinkParams, relink


@dataclass
class PosedParams:
    offsets: tuple[int, ...] = (-4, -2, 2, 4)  # neighbour frames of the motion cue, relative to the keyframe
    min_px: float = 1.5          # px at the working size: smallest residual threshold
    relative: float = 3.0        # ... or this x the neighbour's median residual, when larger
    min_eig: float = 0.0         # pixels whose structure tensor's smaller eigenvalue is under this x the frame's median
    # are left out of the cue (flow along stripes and on plain surfaces is not measured: the aperture problem)
    fb_px: float = 1.0           # forward-backward error (px) over which a pixel's flow to a neighbour is not used
    guide_radius: int = 4        # guided-filter radius of the depth upsampling, px at the working size (0: bilinear)
    guide_eps: float = 1e-3      # guided-filter regulariser (grey in [0, 1], log-depth)
    far_quantile: float = 0.9
    far_factor: float = 3.0
    long_side: int = 320         # working size (that of the graph segmenter)
    carry: float = 0.0           # the previous keyframe's cue, warped by flow, counts at this weight (0: not at all)
    moving_depth_jump: float = np.inf  # adjacent moving regions merge under this mean boundary log-depth jump (colour
    # units, graph.GraphParams.motion_depth_jump); inf: whatever the BA depth between them says
    cut: bool = True             # the cue as the homography cue's is used (a feature, a cut, co-moving merges), else
    # as the rigid cue's (moving pixels only; graph.GraphSegmenter.segment)
    assoc_long_side: int = 160   # working size of the association's flow and overlaps (keyframes lie further apart
    # than frames: a larger size finds their flow better)
    tau_sim: float = 0.5         # fused score to inherit an id in the pass's association (precompute's tau_sim is
    # 0.7 for consecutive frames; keyframes lie 2-4 frames apart, their masks overlap less: on the tuning seeds 0.5
    # took persons' dominant id 0.37 -> 0.48 and switches 23 -> 11 per 100 keyframes, IoU 0.38 -> 0.36)
    contact: bool = False        # a second cue, where the first one's moving regions take the depth of the surface
    # under them (`contact_depth`): the BA fits a mover's depth to its own flow, mostly behind the wall beside it
    contact_share: float = 0.3   # ... regions of the first segmentation with more moving pixels than this share
    contact_behind: float = 0.0  # ... and regions whose median depth is over this x their ring's (a visible
    # surface behind everything around it: a mover the BA explained by a depth behind the wall; 0: off)
    contact_gap: int = 2         # px at the working size under a part's lowest pixels where its contact is read, and
    # where its ring starts (6 in tests/test_segment_posed.py, past a smooth depth step: on the tuning seeds 6 gave
    # persons 0.37 / 0.52 / 15.5 switches / leak 0.095 against 2's 0.36 / 0.48 / 11.2 / 0.067)
    contact_max_share: float = 0.25  # parts larger than this share of the image keep their depth (walls, floors)
    permanence: bool = False     # small regions once seen moving keep a segment of their own, carried by flow over the
    # keyframes both ways (dlrecon/semantics/permanence.py: a carried box after it is put down)
    keep: PermanenceParams = field(default_factory=PermanenceParams)  # ... its settings
    change: bool = False         # the change cue over long baselines: its parts where the flow cue sees no motion are
    # cut out as segments (dlrecon/semantics/change.py: a moved object at rest, before the pick-up, after the set-down;
    # raised into the flow cue instead, the graph and the association merged the box into the walker beside it)
    change_share: float = 0.5    # ... a pixel that changed in this share of the compared keyframes is changed
    change_max_share: float = 0.05  # ... parts larger than this share of the image are not cut out
    changes: ChangeParams = field(default_factory=ChangeParams)  # ... its settings
    relink: bool = False         # the pieces of one moved object (its change parts at rest, its regions seen moving)
    # linked under one id over the clip (dlrecon/semantics/relink.py); change parts then keep an id by overlap only
    relinks: RelinkParams = field(default_factory=RelinkParams)  # ... its settings


def posed_params(cfg) -> PosedParams:
    """The pass's parameters from the config's `segment` section (dlrecon.config.SegmentConfig)."""
    return PosedParams(offsets=tuple(cfg.offsets), min_px=cfg.min_px, relative=cfg.relative, tau_sim=cfg.tau_sim,
                       contact=cfg.contact, contact_behind=cfg.contact_behind, permanence=cfg.permanence,
                       change=cfg.change, change_share=cfg.change_share, relink=cfg.relink)


def _clean_depth(depth: np.ndarray, quantile: float, factor: float) -> Optional[np.ndarray]:
    """BA depth with non-finite and non-positive values set to the median and far rays clamped; None if none is
    valid."""
    d = np.asarray(depth, np.float32)
    ok = np.isfinite(d) & (d > 0)
    if ok.sum() < 4:
        return None
    far = factor * float(np.quantile(d[ok], quantile))
    return np.where(ok, np.minimum(d, far), float(np.median(d[ok]))).astype(np.float32)


def upsample_depth(depth: np.ndarray, gray: np.ndarray, p: PosedParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(guided, local min, local max) depth float32 [h, w] at gray's size from BA depth [h', w'] (cleaned)."""
    h, w = gray.shape
    logd = np.log(depth)
    up = cv2.resize(logd, (w, h), interpolation=cv2.INTER_LINEAR)
    guide = gray.astype(np.float32) / 255.0
    guided = cv2.ximgproc.guidedFilter(guide, up, p.guide_radius, p.guide_eps) if p.guide_radius > 0 else up
    kernel = np.ones((3, 3), np.uint8)
    lo = cv2.resize(cv2.erode(logd, kernel), (w, h), interpolation=cv2.INTER_NEAREST)
    hi = cv2.resize(cv2.dilate(logd, kernel), (w, h), interpolation=cv2.INTER_NEAREST)
    return np.exp(guided), np.exp(lo), np.exp(hi)


def contact_depth(mask: np.ndarray, depth: np.ndarray, gap: int = 2, max_share: float = 0.25) -> np.ndarray:
    """float32 [h, w]: `depth` [h, w] with each connected part of `mask` (bool [h, w]: pixels the first cue calls
    moving, `PosedParams.contact`) clamped from behind to its contact depth: the median depth `gap` px under
    the part's lowest pixel in each of its columns, where that pixel lies outside the mask (the surface it stands on).

    The BA fits a mover's depth to its own flow: on walk s2 it puts the walker at 2-4.6x his true depth, 1.0-1.7x
    behind the wall beside him, while its depth of the floor under his feet is 1.1-1.6x his true depth. A
    part larger than `max_share` of the image, or with nothing under it, keeps its depth."""
    h, w = mask.shape
    out = depth.astype(np.float32).copy()
    n, comp = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    g = max(1, int(gap))
    for k in range(1, n):
        m = comp == k
        if m.sum() > max_share * h * w:
            continue
        cols = np.flatnonzero(m.any(0))
        low = (h - 1) - np.argmax(m[::-1, cols], axis=0)  # each column's lowest pixel of the part
        y = low + g
        keep = y < h
        y, x = y[keep], cols[keep]
        keep = ~mask[y, x]
        if not keep.any():
            continue
        contact = float(np.median(depth[y[keep], x[keep]]))
        out[m] = np.minimum(out[m], contact)
    return out


def behind_ring(labels: np.ndarray, depth: np.ndarray, factor: float, max_share: float = 0.25, gap: int = 6,
                ring_px: int = 6) -> np.ndarray:
    """bool [n]: which regions 0..n-1 of `labels` (int [h, w], -1 none) have a median `depth` over `factor` x the
    median depth of their ring, the pixels `gap` to `gap + ring_px` px outside them (regions over `max_share` of
    the image: never; `factor` 0: none)."""
    n = int(labels.max()) + 1
    out = np.zeros(max(n, 0), bool)
    if factor <= 0 or n <= 0:
        return out
    h, w = labels.shape
    inner = np.ones((2 * gap + 1, 2 * gap + 1), np.uint8)
    outer = np.ones((2 * (gap + ring_px) + 1,) * 2, np.uint8)
    reach = gap + ring_px
    area = np.bincount(labels.ravel() + 1, minlength=n + 1)[1:]
    for k in np.flatnonzero((area > 0) & (area <= max_share * h * w)):
        ys, xs = np.nonzero(labels == k)
        y0, y1 = max(ys.min() - reach, 0), min(ys.max() + reach + 1, h)
        x0, x1 = max(xs.min() - reach, 0), min(xs.max() + reach + 1, w)
        m = labels[y0:y1, x0:x1] == k
        m8 = m.astype(np.uint8)
        ring = cv2.dilate(m8, outer).astype(bool) & ~cv2.dilate(m8, inner).astype(bool)
        if ring.any():
            d = depth[y0:y1, x0:x1]
            out[k] = float(np.median(d[m])) > factor * float(np.median(d[ring]))
    return out


def rigid_flow(depth: np.ndarray, K: np.ndarray, T: np.ndarray) -> np.ndarray:
    """float32 [h, w, 2]: where the camera motion T (4x4, neighbour <- keyframe camera) takes each pixel of depth
    [h, w] (K 3x3 at that size), minus the pixel; pixels behind the neighbour camera get NaN."""
    h, w = depth.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    u, v, z = project_depth(depth, K, T)
    flow = np.stack([u - xs, v - ys], -1)
    flow[~(z > 1e-6 * np.maximum(depth, 1e-6))] = np.nan
    return flow


def rigid_cue(gray: np.ndarray, neighbours: list[tuple[np.ndarray, np.ndarray]], depths: tuple[np.ndarray, ...],
              K: np.ndarray, p: PosedParams, flow: Callable[[np.ndarray, np.ndarray], np.ndarray]):
    """(soft float32 [h, w]: the mean over neighbours of residual / threshold, clipped to [0, 2]; the observed flow
    to the first neighbour [h, w, 2], which should be the nearest) for the keyframe's grey image, its neighbours [(grey, T neighbour <- keyframe)]
    and its depth candidates (`upsample_depth`); None when no neighbour is given."""
    if not neighbours:
        return None
    total = np.zeros(gray.shape, np.float32)
    seen = np.zeros(gray.shape, np.float32)
    textured = None
    if p.min_eig > 0:
        eig = cv2.cornerMinEigenVal(gray, 5, 3)
        textured = eig > p.min_eig * float(np.median(eig))
    first = None
    for g, T in neighbours:  # nearest first
        fwd, bwd = flow(gray, g), flow(g, gray)
        if first is None:
            first = fwd
        back = warp(bwd, fwd)
        fb = np.linalg.norm(fwd + back, axis=2)
        ok = np.isfinite(fb) & (fb < p.fb_px + 0.05 * np.linalg.norm(fwd, axis=2))
        res = None
        for d in depths:
            r = np.linalg.norm(fwd - rigid_flow(d, K, T), axis=2)
            r = np.where(np.isfinite(r), r, np.inf)
            res = r if res is None else np.minimum(res, r)
        ok &= np.isfinite(res)
        if textured is not None:
            ok &= textured
        if ok.sum() < 0.1 * ok.size:
            continue
        thr = max(p.min_px, p.relative * float(np.median(res[ok])))
        total += np.where(ok, np.minimum(res / thr, 2.0), 0.0)
        seen += ok
    if first is None:
        return None
    soft = np.where(seen > 0, total / np.maximum(seen, 1), 0.0).astype(np.float32)
    return soft, first


class PosedSegmenter:
    """Segments keyframes with the rigid cue of known poses and depth (the module docstring, 1-3).

    rgb(frame) -> uint8 [H, W, 3]; poses [N, 4, 4] camera-to-world; K 3x3 at the frames' size H x W."""

    def __init__(self, rgb: Callable[[int], np.ndarray], poses: np.ndarray, K: np.ndarray, count: int,
                 params: PosedParams = PosedParams(), graph: GraphParams = GraphParams()):
        self.rgb, self.poses, self.count = rgb, np.asarray(poses, np.float64), count
        self.K = np.asarray(K, np.float64)
        self.p = params
        self.graph = GraphSegmenter(graph)
        self._flow = DisFlow("medium")
        self._last: Optional[tuple[np.ndarray, np.ndarray]] = None  # the previous keyframe's (grey, soft cue)
        self.seconds = []

    def _small(self, img: np.ndarray) -> np.ndarray:
        H, W = img.shape[:2]
        s = min(1.0, self.p.long_side / max(H, W))
        if s >= 1:
            return img
        return cv2.resize(img, (max(1, round(W * s)), max(1, round(H * s))), interpolation=cv2.INTER_AREA)

    def motion(self, frame: int, depth: np.ndarray) -> tuple[Optional[tuple[np.ndarray, np.ndarray]], np.ndarray]:
        """(the cue (soft, flow) at the working size or None, the upsampled depth [h, w]) of keyframe `frame`
        with BA depth `depth` (its own grid)."""
        rgb = self.rgb(frame)
        H, W = rgb.shape[:2]
        gray = cv2.cvtColor(self._small(rgb), cv2.COLOR_RGB2GRAY)
        h, w = gray.shape
        Ks = self.K.copy()
        Ks[0] *= w / W
        Ks[1] *= h / H
        clean = _clean_depth(depth, self.p.far_quantile, self.p.far_factor)
        if clean is None:
            return None, np.zeros((h, w), np.float32)
        depths = upsample_depth(clean, gray, self.p)
        world_from_k = self.poses[frame]
        neighbours = []
        for o in sorted(self.p.offsets, key=lambda o: (abs(o), -o)):  # nearest first: its flow is the cue's
            j = frame + o
            if 0 <= j < self.count and j != frame:
                T = np.linalg.inv(self.poses[j]) @ world_from_k
                neighbours.append((cv2.cvtColor(self._small(self.rgb(j)), cv2.COLOR_RGB2GRAY), T))
        flows: dict = {}

        def flow(a, b):  # each pair's flow once, though the cue may be computed twice
            key = (id(a), id(b))
            if key not in flows:
                flows[key] = self._flow(a, b)
            return flows[key]

        cue = rigid_cue(gray, neighbours, depths, Ks, self.p, flow)
        if cue is not None and self.p.contact:
            labels, share = self.graph.segment(self._small(rgb), depths[0], frame, (cue[0], cue[1] if self.p.cut else None))
            if share is not None and len(share):
                flagged = (share > self.p.contact_share) | behind_ring(labels, depths[0], self.p.contact_behind,
                                                                       self.p.contact_max_share, self.p.contact_gap)
                mover = np.concatenate([[False], flagged])[labels + 1]
                near = contact_depth(mover, depths[0], self.p.contact_gap, self.p.contact_max_share)
                moved = near < depths[0]  # there the BA's depth (and its grid's extremes) no longer explain the flow
                if moved.any():
                    depths = (near, np.where(moved, np.minimum(depths[1], near), depths[1]),
                              np.where(moved, near, depths[2]))
                    cue = rigid_cue(gray, neighbours, depths, Ks, self.p, flow)
        if cue is not None and self.p.carry > 0:
            if self._last is not None and self._last[0].shape == gray.shape:
                back = warp(self._last[1][..., None], self._flow(gray, self._last[0]))[..., 0]
                cue = (np.maximum(cue[0], self.p.carry * np.nan_to_num(back)), cue[1])
            self._last = (gray, cue[0])
        return cue, depths[0]

    def change_cues(self, keyframes: list[int], ba_depth: Callable[[int], Optional[np.ndarray]]) -> dict[int, np.ndarray]:
        """{keyframe: float32 [h, w] at the working size}: the change cue (dlrecon/semantics/change.py) over the
        keyframes with a BA depth, on their upsampled depths and the track stage's poses."""
        rgbs, depths, frames = [], [], []
        for f in keyframes:
            d = ba_depth(f)
            clean = None if d is None else _clean_depth(d, self.p.far_quantile, self.p.far_factor)
            if clean is None:
                continue
            small = self._small(self.rgb(f))
            rgbs.append(small)
            depths.append(upsample_depth(clean, cv2.cvtColor(small, cv2.COLOR_RGB2GRAY), self.p)[0])
            frames.append(f)
        if not frames:
            return {}
        H, W = self.rgb(frames[0]).shape[:2]
        h, w = depths[0].shape
        Ks = self.K.copy()
        Ks[0] *= w / W
        Ks[1] *= h / H
        cues = change_cue(rgbs, depths, frames, self.poses[frames], Ks, self.p.changes)
        return dict(zip(frames, cues))

    def keep_objects(self, keyframes: list[int], packs: list[Packed]) -> list[Packed]:
        """The keyframes' packed regions with the kept objects of `permanence.both_ways` cut out as segments of
        their own, at the working size."""
        grays, labs, regions = [], [], []
        for f, p in zip(keyframes, packs):
            small = self._small(self.rgb(f))
            h, w = small.shape[:2]
            grays.append(cv2.cvtColor(small, cv2.COLOR_RGB2GRAY))
            labs.append(_lab(small))
            regions.append(cv2.resize(p.labels, (w, h), interpolation=cv2.INTER_NEAREST)
                           if p.labels.shape != (h, w) else p.labels)
        moving = [np.asarray([0.0] + list(p.moving)) for p in packs]
        masks = both_ways(grays, labs, regions, moving, self.p.keep, self._flow)
        return [cut_out(p, m) for p, m in zip(packs, masks)]

    def relinked(self, keyframes: list[int], ids: list[np.ndarray], movable: set[int], size: int) -> np.ndarray:
        """int64 [size]: `relink.relink`'s renaming of the keyframes' id maps (int [H, W] each, ids < size) at the
        working size, for the ids that can be a moved object (`movable`)."""
        smalls = [self._small(self.rgb(f)) for f in keyframes]
        maps = [cv2.resize(m.astype(np.int32), s.shape[1::-1], interpolation=cv2.INTER_NEAREST)
                if m.shape != s.shape[:2] else m for m, s in zip(ids, smalls)]
        return relink([m.astype(np.int64) for m in maps], [_lab(s) for s in smalls], movable, self.p.relinks, size)

    def packed(self, frame: int, depth: np.ndarray, change: Optional[np.ndarray] = None) -> Packed:
        """The keyframe's regions (the graph segmenter's packed label map at the frame's size). With `change` (float
        [h, w] at the working size: the keyframe's `change_cues`), its parts at `change_share` outside the regions
        the flow cue sees moving are cut out as segments of their own kind (`change.CHANGED`, moving share 0), so
        the association never groups a box at rest into the walker whose region held it while he carried it."""
        t = time.perf_counter()
        rgb = self.rgb(frame)
        cue, dsmall = self.motion(frame, depth)
        H, W = rgb.shape[:2]
        dfull = cv2.resize(dsmall, (W, H), interpolation=cv2.INTER_LINEAR) if dsmall.shape != (H, W) else dsmall
        if cue is not None and not self.p.cut:
            cue = (cue[0], None)
        out = self.graph.packed(rgb, dfull if dfull.any() else None, frame, cue)
        if change is not None:
            lab = out.labels if out.labels.shape == change.shape else cv2.resize(
                out.labels, change.shape[::-1], interpolation=cv2.INTER_NEAREST)
            in_motion = (np.asarray([0.0] + list(out.moving)) > self.graph.p.motion_share)[lab]
            parts = changed_objects(change, self.p.change_share, in_motion, self.p.keep.min_px, self.p.change_max_share)
            out = cut_out(out, parts)
            if parts:  # (cut_out puts them last) their own kind, still by construction
                m = len(out) - len(parts)
                out = Packed(out.labels, out.classes[:m] + [CHANGED] * len(parts), out.scores,
                             out.moving[:m] + [0.0] * len(parts))
        self.seconds.append(time.perf_counter() - t)
        return out


def dynamic_probability(packed: Packed, change: Optional[np.ndarray], motion_share: float,
                        change_share: float) -> np.ndarray:
    """P_seg float32 [H, W] of one keyframe: each region of `packed` (labels [H, W]) gets the evidence of the cue
    that flagged it, and 0 where none did. A region the flow cue calls moving (moving share above `motion_share`)
    gets its moving share (the mean over its pixels of residual / threshold, halved and clipped to [0, 1]: 0.5 at
    the threshold); a part the change cue cut out (class `change.CHANGED`) gets the mean over its pixels of
    `change` (float [h, w] at any size: the share of compared keyframes in which the pixel changed), when that is
    at least `change_share`. Both are >= 0.5 wherever they are not 0."""
    labels = packed.labels.astype(np.int64)
    value = np.zeros(len(packed) + 1, np.float32)
    moving = np.asarray(packed.moving, np.float32)
    value[1:] = np.where(moving > motion_share, moving, 0.0)
    changed = [k + 1 for k, c in enumerate(packed.classes) if c == CHANGED]
    if change is not None and changed:
        H, W = labels.shape
        cue = change if change.shape == (H, W) else cv2.resize(change.astype(np.float32), (W, H),
                                                                interpolation=cv2.INTER_LINEAR)
        area = np.bincount(labels.ravel(), minlength=len(value))
        mean = np.bincount(labels.ravel(), cue.ravel(), len(value)) / np.maximum(area, 1)
        for k in changed:
            if mean[k] >= change_share:
                value[k] = max(value[k], float(mean[k]))
    return value[labels]


def segment_keyframes(frames, trajectory, ba_depth: Callable[[int], Optional[np.ndarray]], K: np.ndarray,
                      pre: PrecomputeConfig, params: PosedParams = PosedParams(),
                      progress: Callable = lambda it, total, desc: it,
                      probs: Optional[dict[int, np.ndarray]] = None) -> tuple[dict[int, np.ndarray], dict, dict]:
    """({keyframe: uint16 [H, W] object ids}, objects.json's table, timings) for the track stage's keyframes.

    frames: a FrameSet (rgb(i), count); trajectory: track's (poses, keyframes); ba_depth(frame) its BA depth (None
    where missing: that keyframe is segmented on colour alone); K 3x3 at the frames' size (the intrinsics track
    used); pre: precompute's config, whose graph and association settings this pass shares. `probs`, when given,
    is filled with {keyframe: P_seg float32 [H, W]} (`dynamic_probability`)."""
    graph = GraphParams(k=pre.graph_k, merge_threshold=pre.graph_merge, min_area=pre.graph_min_area,
                        max_share=pre.max_share, motion_depth_jump=params.moving_depth_jump)
    seg = PosedSegmenter(frames.rgb, trajectory.poses, K, frames.count, params, graph)
    emb = make_embedder(pre)
    assoc = Associator(AssociationParams(tau_sim=params.tau_sim, iou_weight=pre.iou_weight, tau_reid=pre.tau_reid,
                                         group_after=pre.group_after, motion_group_after=pre.motion_group_after,
                                         long_side=params.assoc_long_side,
                                         overlap_only=(CHANGED,) if params.relink else ()))
    ids: dict[int, np.ndarray] = {}
    seen_moving: set[int] = set()
    assoc_s = []
    keyframes = [int(f) for f in trajectory.keyframes]
    packs = []
    t = time.perf_counter()
    changes = seg.change_cues(keyframes, ba_depth) if params.change else {}
    change_s = time.perf_counter() - t
    for f in progress(keyframes, len(keyframes), "segment"):
        depth = ba_depth(f)
        packs.append(seg.graph.packed(frames.rgb(f), None, f) if depth is None else seg.packed(f, depth, changes.get(f)))
    keep_s = 0.0
    if params.permanence:
        t = time.perf_counter()
        packs = seg.keep_objects(keyframes, packs)
        keep_s = time.perf_counter() - t
    for f, p in zip(keyframes, packs):
        if probs is not None:
            probs[f] = dynamic_probability(p, changes.get(f), graph.motion_share, params.change_share)
        rgb = frames.rgb(f)
        t = time.perf_counter()
        e = emb(rgb, p.labels, len(p))
        lut = assoc.step(f, rgb, p.labels, p.classes, e, p.moving)
        if lut.max() > np.iinfo(np.uint16).max:
            raise DlreconError("segment: more than 65535 objects; raise precompute.graph_merge")
        ids[f] = lut.astype(np.uint16)[p.labels]
        seen_moving.update(int(lut[k + 1]) for k in range(len(p)) if p.moving[k] > assoc.p.moving_share)
        assoc_s.append(time.perf_counter() - t)
    rename = assoc.renaming()
    relink_s = 0.0
    if params.relink:  # the pieces of one moved object (change parts, regions seen moving) under one id
        t = time.perf_counter()
        movable = {int(rename[tid]) for tid, tr in assoc.tracks.items() if tr.cls == CHANGED or tid in seen_moving}
        rename = seg.relinked(keyframes, [rename[ids[f]] for f in keyframes], movable, len(rename))[rename]
        relink_s = time.perf_counter() - t
    rename = rename.astype(np.uint16)
    table: dict[int, dict] = {}
    for f in keyframes:
        ids[f] = rename[ids[f]]
        _count(table, f, *_id_counts(ids[f]), lambda oid: "unknown" if assoc.tracks[oid].cls == CHANGED
               else assoc.tracks[oid].cls)
    timing = {"segment_ms_per_keyframe": round(1000 * float(np.mean(seg.seconds)), 1) if seg.seconds else 0.0,
              "associate_ms_per_keyframe": round(1000 * float(np.mean(assoc_s)), 1) if assoc_s else 0.0,
              "permanence_ms_per_keyframe": round(1000 * keep_s / max(len(keyframes), 1), 1),
              "change_ms_per_keyframe": round(1000 * change_s / max(len(keyframes), 1), 1),
              "relink_ms_per_keyframe": round(1000 * relink_s / max(len(keyframes), 1), 1)}
    return ids, {str(k): table[k] for k in sorted(table)}, timing


def track_intrinsics(track: TrackArtifact, frames) -> Intrinsics:
    """The intrinsics the track stage's poses and depth belong to: its focal estimate where it used one, else
    ingest's (frames.intrinsics)."""
    f = track.folder / TrackArtifact.INTRINSICS
    if f.is_file():
        return Intrinsics.from_dict(json.loads(f.read_text()))
    return frames.intrinsics

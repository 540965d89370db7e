"""Whole objects from motion and geometry (issue 21): the monocular motion cue, depth edges, the background,
and ids through an occlusion, on synthetic frames with known answers."""

from __future__ import annotations

import cv2
import numpy as np

from dlrecon.semantics import graph as G
from dlrecon.semantics.association import AssociationParams, Associator
from dlrecon.semantics.embedding import HistogramEmbedder
from dlrecon.semantics.graph import GraphParams, GraphSegmenter, merge_regions, planar_residual

H, W = 120, 160


def iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def best_iou(labels, mask):
    return max(iou(labels == k, mask) for k in np.unique(labels) if k >= 0)


def texture(h, w, seed):
    """Smooth grey-green noise (values 90-170): flow finds it, and colour cannot tell two pieces of it apart."""
    rng = np.random.default_rng(seed)
    noise = cv2.resize(rng.integers(90, 170, (h // 6, w // 6), dtype=np.uint8), (w, h), interpolation=cv2.INTER_CUBIC)
    g = cv2.GaussianBlur(noise, (0, 0), 1.5)
    return np.dstack([g, g, (0.8 * g).astype(np.uint8)])


WALL = texture(H, W + 80, seed=1)


def walker_frame(t, pan=2, speed=5):
    """The camera pans `pan` px per frame over the wall; a walker cut from the same wall texture (so of the same
    colour) steps `speed` px per frame the other way. Returns (rgb, walker mask)."""
    img = WALL[:, 40 + pan * t:40 + pan * t + W].copy()
    x = 70 - speed * t
    img[30:100, x:x + 28] = WALL[0:70, 100:128]
    mask = np.zeros((H, W), bool)
    mask[30:100, x:x + 28] = True
    return img, mask


def test_planar_residual_is_near_zero_for_the_camera_and_large_for_a_mover():
    (f0, m0), (f2, _) = walker_frame(0), walker_frame(2)
    flow = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(
        cv2.cvtColor(f0, cv2.COLOR_RGB2GRAY), cv2.cvtColor(f2, cv2.COLOR_RGB2GRAY), None)
    res = planar_residual(flow)
    core = cv2.erode(m0.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    far = ~cv2.dilate(m0.astype(np.uint8), np.ones((25, 25), np.uint8)).astype(bool)
    assert np.median(res[far]) < 0.5 and np.median(res[core]) > 4.0  # 2 x (5 + 2) px against the wall (DIS finds less)


def test_a_walker_in_front_of_a_wall_of_its_colour_is_split_by_motion():
    frames = [walker_frame(t) for t in range(4)]
    mono = GraphSegmenter(GraphParams(long_side=160), lambda i: frames[i + 2][0])
    labels, share = mono.segment(frames[0][0], None, 0)
    assert best_iou(labels, frames[0][1]) > 0.7
    k = np.bincount(labels[frames[0][1]] + 1).argmax() - 1
    assert share[k] > 0.5  # the walker's region is the one seen moving
    # colour alone cannot: no region matches the walker, and the wall is background
    still = GraphSegmenter(GraphParams(long_side=160)).label_map(frames[0][0])
    assert (still == -1).mean() > 0.5 and max(iou(still == k, frames[0][1]) for k in np.unique(still)) < 0.5


def test_a_region_that_moves_against_its_neighbours_is_never_merged_into_them():
    # one colour everywhere and a merge threshold no boundary can miss: the moving square stays its own region,
    # through the threshold rounds and the small-region absorption (it is under min_area)
    labels = np.zeros((40, 40), np.int32)
    labels[:, 20:] = 1
    labels[10:16, 10:16] = 2
    labels[25:30, 25:30] = 3
    feat = np.full((40, 40, 3), 100.0, np.float32)
    moving = np.array([False, False, True, False])
    out = merge_regions(labels, feat, feat, 1e9, 100, moving)
    sq = labels == 2
    assert len(np.unique(out[sq])) == 1 and not np.isin(out[~sq], out[sq][0]).any()
    assert len(np.unique(out)) == 2  # the still parts did merge, the small still square with them
    assert len(np.unique(merge_regions(labels, feat, feat, 1e9, 100))) == 1  # without the flag: one region


def test_a_box_on_a_table_of_its_colour_is_split_by_depth_once_carried():
    rgb = np.full((H, W, 3), 140, np.uint8)
    rgb = np.clip(rgb + np.random.default_rng(0).normal(0, 2, rgb.shape), 0, 255).astype(np.uint8)
    table = np.zeros((H, W), bool); table[60:, :] = True
    box = np.zeros((H, W), bool); box[40:75, 60:100] = True
    depth = np.full((H, W), 4.0, np.float32)
    depth[table] = 2.5
    depth[box] = 2.5  # resting: its front face flush with the table's edge
    seg = GraphSegmenter(GraphParams(long_side=160, max_share=1.0, merge_threshold=1e6))
    assert best_iou(seg.label_map(rgb, depth), box) < 0.6
    depth[box] = 1.8  # carried: lifted towards the camera, a depth edge all round
    carried = seg.label_map(rgb, depth)
    assert best_iou(carried, box) > 0.85  # even a merge threshold that colour can never reach keeps it apart
    no_barrier = GraphSegmenter(GraphParams(long_side=160, max_share=1.0, merge_threshold=1e6, depth_edge=np.inf))
    assert best_iou(no_barrier.label_map(rgb, depth), box) < 0.6


def test_the_walker_keeps_one_id_through_a_short_occlusion():
    """The monocular segmenter and the association, frame by frame: a pillar in front hides the walker for
    three frames; before and after, its region carries one id."""
    n = 14
    frames = []
    for t in range(n + 2):
        img = WALL[:, 40 + t:40 + t + W].copy()
        x = 10 + 7 * t
        img[30:100, x:x + 28] = (200, 60, 60)
        mask = np.zeros((H, W), bool); mask[30:100, x:x + 28] = True
        if 6 <= t < 9:  # the pillar: nearer than anything, the walker behind it
            img[:, 40:140] = (40, 40, 160)
            mask[:, 40:140] = False
        frames.append((img, mask))
    seg = GraphSegmenter(GraphParams(long_side=160), lambda i: frames[i + 2][0])
    emb = HistogramEmbedder()
    assoc = Associator(AssociationParams())
    ids = []
    for t in range(n):
        p = G.GraphSegmenter.packed(seg, frames[t][0], None, t)
        lut = assoc.step(t, frames[t][0], p.labels, p.classes, emb(frames[t][0], p.labels, len(p)), p.moving)
        out = lut[p.labels]
        mask = frames[t][1]
        if mask.sum() > 500:
            vals, counts = np.unique(out[mask], return_counts=True)
            assert counts.max() > 0.6 * mask.sum(), t  # the walker is (mostly) one region
            ids.append(int(vals[counts.argmax()]))
    ids = [assoc.root(i) for i in ids]
    assert len(ids) >= 10 and len(set(ids)) == 1 and ids[0] != 0, ids

"""One id for a moved object over the clip (issue 21): the pieces of a box at rest at A, carried, and at rest at B
are linked (dlrecon/semantics/relink.py); change parts keep an id by overlap only (association.overlap_only)."""

from __future__ import annotations

import numpy as np
from test_change import BOX, K, N, Z, box_frame, slow
from test_change import H as FH
from test_change import W as FW
from test_segment_posed import iou

from dlrecon.config import Config, PrecomputeConfig, apply_overrides
from dlrecon.semantics.association import AssociationParams, Associator
from dlrecon.semantics.change import CHANGED
from dlrecon.semantics.graph import _lab
from dlrecon.semantics.posed import PosedParams, posed_params, segment_keyframes
from dlrecon.semantics.relink import RelinkParams, pieces, relink

H, W = 60, 80
RED = (190, 60, 50)
FLOOR, BOX_A, CARRIED, BOX_B, STATIC_RED, SPECK, VACATED, FILLED = 1, 5, 9, 12, 3, 7, 15, 16


def clip(n=12):
    """(id maps int [H, W], rgb uint8 [H, W, 3]) per keyframe: a grey floor; a red box at rest at A (keyframes 0-3),
    carried (4-5, hidden by the walker in 6), at rest at B (7-11), each stage a piece of its own id; a static red
    region and a red change speck elsewhere in every keyframe; the floor where the box stood (4-11) and where it
    will be put (0-6) changed too."""
    rng = np.random.default_rng(0)
    ids, rgbs = [], []
    for k in range(n):
        rgb = np.clip(np.full((H, W, 3), 120.0) + rng.normal(0, 3, (H, W, 3)), 0, 255)
        m = np.full((H, W), FLOOR, np.int64)
        m[45:55, 5:15], rgb[45:55, 5:15] = STATIC_RED, RED
        m[5:9, 60:70], rgb[5:9, 60:70] = SPECK, RED
        if k <= 3:
            m[20:30, 10:20], rgb[20:30, 10:20] = BOX_A, RED
        else:
            m[20:30, 10:20] = VACATED
        if k in (4, 5):
            x = 25 + 12 * (k - 4)
            m[15:25, x:x + 10], rgb[15:25, x:x + 10] = CARRIED, RED
        if k >= 7:
            m[25:35, 55:65], rgb[25:35, 55:65] = BOX_B, RED
        else:
            m[25:35, 55:65] = FILLED
        ids.append(m)
        rgbs.append(rgb.astype(np.uint8))
    return ids, rgbs


def test_a_box_at_rest_carried_and_at_rest_again_is_one_id_and_static_red_never_takes_it():
    ids, rgbs = clip()
    movable = {BOX_A, CARRIED, BOX_B, SPECK, VACATED, FILLED}  # the static red region is no change part and never moved
    lut = relink(ids, [_lab(c) for c in rgbs], movable, RelinkParams(), size=17)
    assert lut[BOX_A] == lut[CARRIED] == lut[BOX_B] == BOX_A  # under the oldest id
    box_ids = {int(lut[m[r]].max()) for m, r in zip(ids, [np.isin(m, (BOX_A, CARRIED, BOX_B)) for m in ids]) if r.any()}
    assert box_ids == {BOX_A}  # one id in every keyframe where the box is visible (all but keyframe 6)
    assert lut[STATIC_RED] == STATIC_RED   # the box's colour, but not a piece that can move
    assert lut[SPECK] == SPECK             # the box's colour and a change part, but seen beside the box all along
    assert lut[VACATED] == VACATED         # the floor where the box stood: it looks like the floor around it
    assert lut[FILLED] == FILLED
    assert lut[FLOOR] == FLOOR


def test_pieces_summarise_span_area_colour_and_contrast():
    ids, rgbs = clip()
    found = pieces(ids, [_lab(c) for c in rgbs], {BOX_A, BOX_B, VACATED, FLOOR}, RelinkParams())
    assert FLOOR not in found  # larger than max_share of the image
    assert (found[BOX_A].first, found[BOX_A].last, found[BOX_B].first, found[BOX_B].last) == (0, 3, 7, 11)
    assert found[BOX_A].area == 100 and found[BOX_A].contrast > 40 and found[VACATED].contrast < 5


def test_a_far_gap_or_another_colour_or_size_is_not_linked():
    ids, rgbs = clip()
    labs = [_lab(c) for c in rgbs]
    movable = {BOX_A, BOX_B}
    assert relink(ids, labs, movable, RelinkParams(max_gap=3), size=17)[BOX_B] == BOX_B    # 4 keyframes apart
    assert relink(ids, labs, movable, RelinkParams(max_area_ratio=0.9), size=17)[BOX_B] == BOX_B
    for m, c in zip(ids[7:], rgbs[7:]):
        c[m == BOX_B] = (60, 80, 190)  # a blue box at B is another object
    assert relink(ids, [_lab(c) for c in rgbs], movable, RelinkParams(), size=17)[BOX_B] == BOX_B


def _step(assoc, k, labels, emb):
    return assoc.step(k, np.full((H, W, 3), 120, np.uint8), labels.astype(np.uint16), [CHANGED], emb[None])


def test_a_change_part_keeps_an_id_by_overlap_and_its_first_look_only():
    here = np.zeros((H, W), np.uint16)
    here[10:20, 10:20] = 1
    there = np.zeros((H, W), np.uint16)
    there[10:20, 50:60] = 1
    grey, red = np.eye(4, dtype=np.float32)[0], np.eye(4, dtype=np.float32)[1]
    for overlap_only, same in (((), True), ((CHANGED,), False)):
        # one look, no overlap: the fused score alone (IoU 0, appearance 1) passes tau_sim 0.5
        assoc = Associator(AssociationParams(tau_sim=0.5, overlap_only=overlap_only))
        a = _step(assoc, 0, here, grey)[1]
        assert bool(_step(assoc, 1, there, grey)[1] == a) is same
    assoc = Associator(AssociationParams(tau_sim=0.5, overlap_only=(CHANGED,)))
    a = _step(assoc, 0, here, grey)[1]
    assert _step(assoc, 1, here, grey)[1] == a      # the same place, the same look
    assert _step(assoc, 2, here, red)[1] != a       # the same place, another look: the floor, then a box on it


def test_the_segment_section_sets_relink():
    cfg = Config()
    assert posed_params(cfg.segment).relink is False
    apply_overrides(cfg, ["segment.relink=true"])
    assert posed_params(cfg.segment).relink is True


def _with_static_box(t):
    """test_change's frame t (a box of the wall's texture, redder, at rest at A, carried, at rest at B) with a static
    patch of the box's own texture on the wall elsewhere: (rgb, box mask, static patch mask)."""
    img, _, mask = box_frame(t)
    x = 110 - t  # on the wall: 1 px left per frame
    lo, hi = max(x, 0), min(x + 24, FW)
    static = np.zeros((FH, FW), bool)
    if hi > lo:
        img[80:104, lo:hi] = BOX[:24, lo - x:hi - x]
        static[80:104, lo:hi] = True
    return img, mask, static


def test_through_the_pass_the_box_is_one_id_where_visible_and_the_static_patch_of_its_colour_never_takes_it():
    frames = [_with_static_box(t) for t in range(N)]
    keyframes = list(range(0, N, 2))
    traj = type("T", (), {"poses": np.stack([slow(t) for t in range(N)]), "keyframes": np.array(keyframes)})
    fs = type("F", (), {"rgb": lambda self, i: frames[i][0], "count": N})()
    flat = lambda f: np.full((FH // 8, FW // 8), Z, np.float32)  # noqa: E731  (a small box's BA depth: the wall's)
    held = {}
    for linked in (False, True):
        ids, _, _ = segment_keyframes(fs, traj, flat, K, PrecomputeConfig(), PosedParams(change=True, relink=linked))
        best = {}
        for f in keyframes:
            box, static = frames[f][1], frames[f][2]
            cand = [int(k) for k in np.unique(ids[f][box]) if k]
            k = max(cand, key=lambda k: iou(ids[f] == k, box))
            best[f] = (k, iou(ids[f] == k, box), float((ids[f][static] == k).mean()) if static.any() else 0.0)
        held[linked] = best
    assert len({k for k, _, _ in held[False].values()}) >= 2  # without relink: an id at A, another once moved
    assert len({k for k, _, _ in held[True].values()}) == 1, held[True]  # one id in every keyframe
    assert all(v > 0.3 and s == 0.0 for _, v, s in held[True].values()), held[True]

"""Object permanence (issue 21): a box resting on a surface of its colour, carried, then put down, keeps a segment
and an id of its own through the keyframes after the segmentation pass (dlrecon/semantics/permanence.py)."""

from __future__ import annotations

import numpy as np
from test_segment_posed import H, K, W, Z, iou, pose
from test_segmentation_motion import texture

from dlrecon.config import Config, PrecomputeConfig, apply_overrides
from dlrecon.semantics.instances import Packed
from dlrecon.semantics.permanence import PermanenceParams, cut_out, kept_masks, refine
from dlrecon.semantics.posed import PosedParams, posed_params, segment_keyframes

SURFACE = texture(H, W + 160, seed=3)
N = 26
REST, PUT = 8, 16  # carried from frame REST to frame PUT, then at rest again


def box_frame(t):
    """The camera steps STEP to the right per frame over a flat surface (2 px left per frame on the image); a box
    cut from the same texture (the same colour) rests on it, is carried 3 px per frame over it from frame REST,
    and put down at frame PUT. Returns (rgb, box mask)."""
    img = SURFACE[:, 40 + 2 * t:40 + 2 * t + W].copy()
    on_surface = 100 + 3 * (min(max(t, REST), PUT) - REST)  # the box's column on the surface texture
    x = on_surface - 40 - 2 * t
    img[50:76, x:x + 26] = SURFACE[0:26, 200:226]
    mask = np.zeros((H, W), bool)
    mask[50:76, x:x + 26] = True
    return img, mask


def _keyframes(permanence):
    frames = [box_frame(t) for t in range(N)]
    keyframes = list(range(0, N, 2))
    traj = type("T", (), {"poses": np.stack([pose(t) for t in range(N)]), "keyframes": np.array(keyframes)})
    fs = type("F", (), {"rgb": lambda self, i: frames[i][0], "count": N})()
    ids, _, _ = segment_keyframes(fs, traj, lambda f: np.full((H // 8, W // 8), Z, np.float32), K,
                                  PrecomputeConfig(), PosedParams(permanence=permanence))
    return frames, keyframes, ids


def _held(ids, mask):
    vals, counts = np.unique(ids[mask], return_counts=True)
    k = int(vals[counts.argmax()])
    return k, iou(ids == k, mask)


def test_a_box_put_down_on_a_surface_of_its_colour_keeps_its_segment_and_id():
    frames, keyframes, ids = _keyframes(permanence=True)
    carried = [f for f in keyframes if REST + 2 <= f < PUT]
    after = [f for f in keyframes if f >= PUT + 2]
    held = {f: _held(ids[f], frames[f][1]) for f in keyframes}
    for f in carried + after:  # its own segment once seen moving, and after it stops
        assert held[f][0] != 0 and held[f][1] > 0.6, (f, held[f])
    assert len({held[f][0] for f in carried + after}) == 1, held  # one id, carried and at rest
    # the surface it was cut from keeps the rest: the box's id holds almost none of the surface
    for f in after:
        assert (ids[f][~frames[f][1]] == held[f][0]).mean() < 0.02, f
    # before it was carried (the pass runs both ways): its own segment there too
    before = [f for f in keyframes if f < REST]
    assert np.mean([held[f][1] > 0.6 for f in before]) >= 0.5, held


def test_without_permanence_the_box_at_rest_is_merged_into_the_surface():
    """The ablation of the test above: the same frames, the pass without kept objects."""
    frames, keyframes, ids = _keyframes(permanence=False)
    after = [f for f in keyframes if f >= PUT + 2]
    assert np.mean([_held(ids[f], frames[f][1])[1] < 0.5 for f in after]) >= 0.5


def test_a_kept_mask_follows_the_flow_and_a_fresh_moving_region_renews_it():
    h, w = 40, 60
    grays = [np.zeros((h, w), np.uint8)] * 3
    labs = [np.zeros((h, w, 3), np.float32)] * 3
    reg0 = np.ones((h, w), np.uint16)
    reg0[10:20, 10:20] = 2  # a moving square
    still = np.ones((h, w), np.uint16)  # then nothing moves: one region
    shift = np.zeros((h, w, 2), np.float32)
    shift[..., 0] = -3.0  # every pixel was 3 px further left in the frame before: the scene moves 3 px right

    out, seen = kept_masks(grays, labs, [reg0, still, still], [np.array([0, 0, 1.0]), np.array([0, 0.0])] +
                           [np.array([0, 0.0])], PermanenceParams(min_px=10, max_share=0.1), lambda a, b: shift)
    assert [len(o) for o in out] == [1, 1, 1] and seen == [{0}, set(), set()]
    want = np.zeros((h, w), bool)
    want[10:20, 13:23] = True
    assert iou(out[1][0], want) > 0.9
    want[:] = False
    want[10:20, 16:26] = True
    assert iou(out[2][0], want) > 0.9
    # a moving region over the carried mask replaces it
    fresh = np.ones((h, w), np.uint16)
    fresh[10:22, 12:24] = 2
    out, seen = kept_masks(grays[:2], labs[:2], [reg0, fresh], [np.array([0, 0, 1.0])] * 2,
                           PermanenceParams(min_px=10, max_share=0.1), lambda a, b: shift)
    assert np.array_equal(out[1][0], fresh == 2) and seen[1] == {0}
    # large moving regions (a wall the cue got wrong) are not kept
    big = kept_masks(grays[:1], labs[:1], [reg0], [np.array([0, 1.0, 1.0])], PermanenceParams(min_px=10, max_share=0.1),
                     lambda a, b: shift)[0][0]
    assert list(big) == [0] and np.array_equal(big[0], reg0 == 2)


def test_refine_gives_the_band_to_the_nearer_colour_and_keeps_the_mask_where_colour_cannot_tell():
    lab = np.zeros((40, 40, 3), np.float32)
    lab[10:30, 10:30] = 100.0  # the object
    mask = np.zeros((40, 40), bool)
    mask[12:32, 10:30] = True  # carried two rows too low
    out = refine(mask, lab, band_px=3, margin=8.0)
    assert iou(out, lab[..., 0] > 0) > 0.95
    assert np.array_equal(refine(mask, np.zeros_like(lab), 3, 8.0), mask)  # one colour: the mask decides


def test_cut_out_makes_a_segment_and_the_region_keeps_the_rest():
    labels = np.ones((10, 10), np.uint16)
    labels[:, 5:] = 2
    packed = Packed(labels, ["unknown"] * 2, [1.0, 1.0], [0.0, 1.0])
    box = np.zeros((10, 10), bool)
    box[2:4, 2:8] = True
    out = cut_out(packed, [box])
    assert len(out) == 3 and np.array_equal(out.labels == 3, box)
    assert np.array_equal(out.labels[~box], labels[~box])
    assert out.moving == [0.0, 1.0, 0.5]  # the pixel mean of the regions it was cut from
    whole = np.zeros((10, 10), bool)
    whole[:, :5] = True  # a mask over all of region 1: that region is dropped
    assert len(cut_out(packed, [whole])) == 2
    assert cut_out(packed, []) is packed


def test_the_segment_section_sets_permanence():
    cfg = Config()
    assert posed_params(cfg.segment).permanence is False
    apply_overrides(cfg, ["segment.permanence=true"])
    assert posed_params(cfg.segment).permanence is True

"""The change cue over long baselines (issue 21): a box moved once between two rest places is found at both in the
keyframes where it is still, a static scene under exposure drift gives none (dlrecon/semantics/change.py)."""

from __future__ import annotations

import numpy as np
import pytest
from test_segment_posed import H, K, W, Z, pose
from test_segmentation_motion import texture

from dlrecon.config import Config, apply_overrides
from dlrecon.semantics.change import ChangeParams, change_cue, changed_objects, pick_pairs
from dlrecon.semantics.posed import posed_params

WALL = texture(H, W + 160, seed=1)
BOX = (texture(40, 40, seed=5) * np.array([1.0, 0.6, 0.5])).astype(np.uint8)  # the wall's texture, redder
ZB = Z / 2  # the box's depth: it moves twice the wall's 1 px per frame on the image as the camera steps
N = 30
PICK, PUT = 10, 18  # at rest at A until frame PICK, carried, at rest at B from frame PUT
A, B = 60, 120      # the box's left column on the image at frame 0 as if it stood there from the start


def slow(t):
    """Camera-to-world of frame t: half a step of test_segment_posed's per frame (both rest places stay in view)."""
    return pose(t / 2)


def box_frame(t, box=True, gain=1.0):
    """(rgb, depth [H, W] m, box mask) of frame t: the wall at Z (1 px left per frame), and a 24x24 box of its own
    redder texture at ZB (2 px left per frame) at rest at A, carried to B between PICK and PUT, then at rest."""
    img = WALL[:, 40 + t:40 + t + W].astype(np.float32)
    depth = np.full((H, W), Z, np.float32)
    mask = np.zeros((H, W), bool)
    if box:
        place = A + (B - A) * min(max(t - PICK, 0), PUT - PICK) / (PUT - PICK)
        x = int(round(place - 2 * t))
        lo, hi = max(x, 0), min(x + 24, W)
        if hi > lo:
            img[40:64, lo:hi] = BOX[:24, lo - x:hi - x]
            depth[40:64, lo:hi] = ZB
            mask[40:64, lo:hi] = True
    rng = np.random.default_rng(t)
    img = np.clip(gain * img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)
    return img, depth, mask


def _cues(box=True, drift=0.0):
    keyframes = list(range(0, N, 2))
    frames = [box_frame(t, box, gain=1.0 + drift * t) for t in keyframes]
    poses = np.stack([slow(t) for t in keyframes])
    return keyframes, frames, change_cue([f[0] for f in frames], [f[1] for f in frames], keyframes, poses, K)


def test_a_box_moved_once_changes_at_both_rest_places_where_it_is_still():
    keyframes, frames, cues = _cues()
    still = [i for i, f in enumerate(keyframes) if f <= PICK - 2 or f >= PUT]
    assert len(still) >= 8
    for i in still:
        mask = frames[i][2]
        if mask.sum() < 100:  # out of view
            continue
        assert (cues[i][mask] > 0.5).mean() > 0.8, (keyframes[i], (cues[i][mask] > 0.5).mean())
        assert (cues[i][~mask] > 0.5).mean() < 0.01, keyframes[i]  # the wall it hid (or uncovered) did not change


def test_a_static_scene_under_exposure_drift_gives_no_change():
    _, _, cues = _cues(box=False, drift=0.015)  # +42 % of exposure from the first frame to the last
    assert max(float((c > 0.5).mean()) for c in cues) < 0.005


def test_pick_pairs_keeps_the_gap_and_spreads_the_pairs():
    frames = list(range(0, 40, 2))
    assert pick_pairs(frames, 0, 10, 8) == [5, 7, 9, 11, 13, 15, 17, 19]  # frames 10..38, both ends kept
    assert pick_pairs(frames, 10, 10, 100) == [0, 1, 2, 3, 4, 5, 15, 16, 17, 18, 19]
    assert pick_pairs(frames, 10, 40, 8) == []
    with pytest.raises(ValueError):
        change_cue([np.zeros((4, 4, 3), np.uint8)], [], [0], np.eye(4)[None], K, ChangeParams())


def test_changed_objects_are_the_parts_at_rest_of_one_object_size():
    cue = np.zeros((60, 80), np.float32)
    cue[10:20, 10:20] = 0.8    # a box at rest: one part
    cue[30:34, 50:54] = 0.4    # under the share
    cue[40:58, 2:78] = 1.0     # larger than max_share: a walker's trail
    cue[5, 60] = 1.0           # a lone pixel: opened away
    cue[10:20, 40:50] = 1.0    # held by a region the flow cue sees moving
    keep_out = np.zeros_like(cue, bool)
    keep_out[5:25, 38:52] = True
    parts = changed_objects(cue, 0.5, keep_out, min_px=30, max_share=0.1)
    assert len(parts) == 1 and (parts[0] <= (cue == 0.8)).all() and parts[0].sum() >= 96  # (opened: corners)
    assert len(changed_objects(cue, 0.3, keep_out, min_px=30, max_share=0.1)) == 1  # 4x4 = 16 px < min_px


def test_the_segment_section_sets_the_change_cue():
    cfg = Config()
    assert posed_params(cfg.segment).change is False
    apply_overrides(cfg, ["segment.change=true", "segment.change_share=0.4"])
    p = posed_params(cfg.segment)
    assert p.change is True and p.change_share == 0.4

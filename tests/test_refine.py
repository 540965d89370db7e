"""Semantic refinement: the mask score, the semantic gradient and the 3-consecutive-keyframes merge rule."""

import numpy as np
import pytest

from dlrecon.semantics.refine import AliasTracker, match_scores, semantic_gradient


def test_match_score_is_the_best_of_iou_and_containments():
    r = np.zeros((4, 6), int)
    o = np.zeros((4, 6), int)
    r[:, :4] = 1  # 16 pixels
    o[:2, :2] = 7  # 4 pixels, inside rendered 1
    o[2:, 2:] = 8  # 8 pixels, 4 of them inside rendered 1
    s = match_scores(r, o)
    assert s[(1, 7)] == pytest.approx(1.0)  # |Mi n Mj| / |Mj| = 4 / 4
    assert s[(1, 8)] == pytest.approx(max(4 / 20, 4 / 8, 4 / 16))
    assert set(s) == {(1, 7), (1, 8)}  # label 0 is no mask


def test_semantic_gradient_on_a_hand_made_label_image():
    lab = np.array([[1, 1, 1, 1],
                    [1, 2, 1, 1],
                    [1, 1, 3, 3]])
    g = semantic_gradient(lab)
    expected = np.array([[0, 1, 0, 0],
                         [1, 4, 2, 1],
                         [0, 2, 2, 1]])
    np.testing.assert_array_equal(g, expected)
    assert (g > 3).sum() == 1  # only the isolated pixel exceeds tau_grad = 3


def test_merge_needs_three_consecutive_matches():
    t = AliasTracker(tau_match=0.8, merge_keyframes=3)
    rendered = np.zeros((4, 4), int)
    rendered[:, :2] = 5
    same = np.where(rendered == 5, 9, 0)  # input calls object 5 "9"
    other = np.zeros((4, 4), int)
    assert t.update(0, rendered, same) == []
    assert t.update(1, rendered, same) == []
    assert t.update(2, rendered, other) == []  # the streak breaks
    assert t.update(3, rendered, same) == []
    assert t.update(4, rendered, same) == []
    assert t.update(5, rendered, same) == [(9, 5)]
    assert t.merged == {9: 5} and t.resolve(9) == 5
    assert t.update(6, rendered, same) == []  # merged for good, once


def test_frozen_ids_never_merge():
    """In the mapping loop the global dynamic set is frozen: a removed object's input mask lies inside what
    the map renders behind it, which is no alias."""
    t = AliasTracker(tau_match=0.8, merge_keyframes=3)
    rendered = np.zeros((4, 4), int)
    rendered[:, :2] = 5
    same = np.where(rendered == 5, 9, 0)
    for k in range(5):
        assert t.update(k, rendered, same, frozen={9}) == []
    assert t.merged == {}


def _two_label_mapper():
    """A wall the map knows as object 3; the keyframes' input labels call the same pixels 9 (an alias)."""
    import torch

    from dlrecon.config import Config
    from dlrecon.geometry.camera import Intrinsics
    from dlrecon.mapping.keyframes import Keyframe, MapInputs
    from dlrecon.mapping.mapper import Mapper
    from dlrecon.mapping.seeding import seed_gaussians, seed_mask

    intr = Intrinsics(50.0, 50.0, 19.5, 14.5, 40, 30)
    kfs = []
    for k in range(4):
        label = torch.zeros(30, 40, dtype=torch.int64)
        label[5:25, 5:35] = 9
        kfs.append(Keyframe(k, 2 * k, np.eye(4), torch.full((30, 40, 3), 0.5), torch.full((30, 40), 2.0),
                            torch.full((30, 40), 0.05), label, np.zeros((30, 40), np.float32), label.numpy().copy()))
    m = Mapper(MapInputs(kfs, intr, intr, "ingest", True), Config().map)
    seedkf = Keyframe(0, 0, np.eye(4), kfs[0].rgb, kfs[0].depth, kfs[0].prob, torch.where(kfs[0].label == 9, 3, 0),
                      np.zeros((30, 40), np.float32), np.zeros((30, 40), np.int64))
    m.gmap.add(**seed_gaussians(seedkf, intr, seed_mask(seedkf, None, None, 1, 0.5, 0.9, set()), 1, 0.9))
    return m, kfs


@pytest.mark.parametrize("confirmed", [False, True])
def test_loop_refiner_merges_into_the_map_and_its_keyframes(confirmed):
    from dlrecon.semantics.refine import LoopRefiner

    m, kfs = _two_label_mapper()
    if confirmed:
        m.dynamic.confirmed[9] = 0
    r = LoopRefiner(tau_match=0.8, merge_keyframes=3, tau_grad=3)
    for kf in kfs[:3]:
        r.step(m, kf)
    labels = set(m.gmap.attrs["label"].unique().tolist())
    if confirmed:  # 9 is in the global dynamic set: no merge, nothing relabelled
        assert r.merges == [] and labels == {0, 3} and (kfs[3].label == 9).any()
    else:  # merged at the third keyframe: the input id follows the map's, in every keyframe (later ones too)
        assert r.merges == [{"from": 9, "to": 3, "keyframe": 2}]
        assert labels == {0, 3}
        assert not any((kf.label == 9).any() or (kf.label_full == 9).any() for kf in kfs)
        assert all(((kf.label == 3).sum() == 600) for kf in kfs)

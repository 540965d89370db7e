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

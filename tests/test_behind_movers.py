import numpy as np
import pytest

from dlrecon.eval.behind_movers import background_points, free_view_counts, render_classes
from dlrecon.geometry.camera import Intrinsics

INTR = Intrinsics(fx=20.0, fy=20.0, cx=7.5, cy=5.5, width=16, height=12)


def test_render_classes_hole_ghost_and_background():
    clean = np.full((2, 3, 3), 100, np.uint8)
    frame = clean.copy()
    frame[:, :2] = 200  # the mover stands on the two left columns
    render = clean.copy()
    render[0, 0] = 200  # the mover's colour: a ghost
    render[1, 0] = 190  # nearer the mover's than the background's: a ghost too
    alpha = np.ones((2, 3), np.float32)
    alpha[1, 1] = 0.2  # a hole (its colour is the background's: a hole all the same)
    mask = np.zeros((2, 3), bool)
    mask[:, :2] = True
    c = render_classes(render, alpha, frame, clean, mask)
    # mask order is row-major: (0,0) (0,1) (1,0) (1,1)
    assert c["hole"].tolist() == [False, False, False, True]
    assert c["ghost"].tolist() == [True, False, True, False]


def test_render_classes_no_ghost_where_mover_matches_background():
    img = np.full((1, 2, 3), 0.5)
    c = render_classes(img, np.ones((1, 2)), img, img, np.ones((1, 2), bool))
    assert not c["ghost"].any() and not c["hole"].any()


def test_render_classes_rejects_shape_mismatch():
    with pytest.raises(ValueError, match="frame"):
        render_classes(np.zeros((2, 2, 3)), np.ones((2, 2)), np.zeros((3, 2, 3)), np.zeros((2, 2, 3)),
                       np.ones((2, 2), bool))


def test_background_points_project_back_to_their_pixels():
    depth = np.full((12, 16), 3.0)
    c2w = np.eye(4)
    c2w[:3, 3] = [1.0, -2.0, 0.5]
    mask = np.zeros((12, 16), bool)
    mask[4, 9] = mask[7, 2] = True
    p = background_points(depth, c2w, INTR, mask) - c2w[:3, 3]
    assert np.allclose(p[:, 2], 3.0)
    assert np.allclose(INTR.fx * p[:, 0] / p[:, 2] + INTR.cx, [9, 2])
    assert np.allclose(INTR.fy * p[:, 1] / p[:, 2] + INTR.cy, [4, 7])


def test_free_view_counts_needs_no_mover_and_no_static_occluder():
    wall = np.full((12, 16), 2.0)
    pixel = np.zeros((12, 16), bool)
    pixel[5, 3] = True
    point = background_points(wall, np.eye(4), INTR, pixel)  # one point of the wall at z = 2
    free = (np.eye(4), wall, wall, np.zeros((12, 16), bool))
    mover = (np.eye(4), wall, np.full((12, 16), 1.0), np.ones((12, 16), bool))  # a mover in front of everything
    occluded = (np.eye(4), np.full((12, 16), 1.5), np.full((12, 16), 1.5), np.zeros((12, 16), bool))  # a static pillar
    behind = np.eye(4)
    behind[2, 3] = 5.0  # the camera moved past the wall: the point is behind it
    away = (behind, wall, wall, np.zeros((12, 16), bool))
    assert free_view_counts(point, [free, free, mover, occluded, away], INTR).tolist() == [2]
    assert free_view_counts(point, [mover, occluded], INTR).tolist() == [0]

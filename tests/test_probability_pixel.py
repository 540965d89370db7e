"""Sampson errors, the chi-square probability and the first-quartile / median object rule, by hand."""

import cv2
import numpy as np
import pytest
from scipy.stats import chi2

from dlrecon.flow.dis import DisFlow, forward_backward_confidence, photometric_confidence
from dlrecon.geometry.epipolar import dense_sampson, fundamental_from_flow, sampson_error
from dlrecon.probability.pixel import (
    LabelGroups,
    aggregate_objects,
    chi2_probability,
    dilate_probability,
    flow_sampson_error,
    keyframe_probability,
    larger_error,
    noise_sigma,
    object_probability,
    rigid_error,
)
from dlrecon.tracking.grid import Grid

# A camera moving along x: epipolar lines are the image rows, x2^T F x1 = v1 - v2.
F_SIDEWAYS = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def test_sampson_error_by_hand():
    x1 = np.array([[10.0, 20.0], [50.0, 7.0], [3.0, 3.0]])
    x2 = np.array([[14.0, 23.0], [40.0, 7.0], [3.0, 1.0]])
    # |v1 - v2| / sqrt((F x1)_1^2 + (F x1)_2^2 + (F^T x2)_1^2 + (F^T x2)_2^2) = |v1 - v2| / sqrt(0 + 1 + 0 + 1)
    np.testing.assert_allclose(sampson_error(F_SIDEWAYS, x1, x2), [3 / np.sqrt(2), 0.0, 2 / np.sqrt(2)])
    F = np.array([[0.0, -0.2, 0.1], [0.3, 0.0, -2.0], [-0.1, 2.1, 0.05]])
    a, b = np.array([4.0, 5.0, 1.0]), np.array([6.0, 2.0, 1.0])
    Fa, Ftb = F @ a, F.T @ b
    expected = abs(b @ F @ a) / np.sqrt(Fa[0] ** 2 + Fa[1] ** 2 + Ftb[0] ** 2 + Ftb[1] ** 2)
    np.testing.assert_allclose(sampson_error(F, a[None, :2], b[None, :2]), [expected])


def test_chi_square_probability_matches_the_cdf():
    e = np.array([0.0, 0.5, 1.0, 2.0, 5.0])
    for sigma in (1.0, 2.5):
        np.testing.assert_allclose(chi2_probability(e, sigma), chi2.cdf(e ** 2 / sigma ** 2, df=2), rtol=1e-6)
    assert chi2_probability(np.array([1.0]), 1.0)[0] == pytest.approx(1 - np.exp(-0.5), rel=1e-6)


def test_object_probability_first_quartile_and_median_of_the_descending_list():
    # descending: 0.9 0.7 0.5 0.3 0.1 -> a quarter down: 0.7, median: 0.5
    assert object_probability([0.9, 0.1, 0.5, 0.3, 0.7]) == pytest.approx(0.6)
    # 8 values 0.8..0.1: a quarter down is rank 1.75 -> 0.625; the median is rank 3.5 -> 0.45
    assert object_probability(np.arange(1, 9) / 10) == pytest.approx((0.625 + 0.45) / 2)
    assert object_probability([0.3]) == pytest.approx(0.3)


def test_aggregation_writes_p_o_over_each_mask_and_keeps_unlabelled_pixels():
    prob = np.array([[0.9, 0.1, 0.2], [0.5, 0.3, 0.7], [0.7, 0.0, 1.0]], np.float32)
    labels = np.array([[1, 1, 0], [1, 1, 2], [1, 0, 2]], np.uint16)
    out, per = aggregate_objects(prob, labels)
    assert per[1] == pytest.approx(0.6) and per[2] == pytest.approx((0.925 + 0.85) / 2)
    assert np.allclose(out[labels == 1], 0.6) and np.allclose(out[labels == 2], per[2])
    np.testing.assert_array_equal(out[labels == 0], prob[labels == 0])
    same, none = aggregate_objects(prob, None)
    np.testing.assert_array_equal(same, prob) and not none


def test_a_segment_split_by_motion_keeps_each_pixels_own_probability():
    # one label over a walker (P~ 0.9, a quarter of it) and the floor he crosses (P~ 0.1); a second label all moving
    prob = np.full((6, 12), 0.1, np.float32)
    prob[:, :2] = 0.9
    prob[:, 8:] = 0.95
    labels = np.ones((6, 12), np.uint16)
    labels[:, 8:] = 2
    conf = np.ones_like(prob)
    merged, per = aggregate_objects(prob, labels, conf, 0.5)
    assert np.allclose(merged[labels == 1], per[1]) and per[1] < 0.5  # the walker called still
    split, per_split = aggregate_objects(prob, labels, conf, 0.5, mixed_share=0.2)
    np.testing.assert_array_equal(split[labels == 1], prob[labels == 1])  # a quarter moving: mixed
    assert np.allclose(split[labels == 2], per_split[2]) and per_split == per  # all moving: one object, p_o
    # only confident pixels count: the walker's flow unreliable, the segment is the floor's alone
    conf[:, :2] = 0.0
    _, per_floor = aggregate_objects(prob, labels, conf, 0.5)
    floor, _ = aggregate_objects(prob, labels, conf, 0.5, mixed_share=0.2)
    assert np.allclose(floor[labels == 1], per_floor[1])
    # a mover over under a fifth of the segment: the segment stays one object
    few = prob.copy()
    few[:, :2] = 0.1
    few[:1, :2] = 0.9
    out, per_few = aggregate_objects(few, labels, np.ones_like(prob), 0.5, mixed_share=0.2)
    assert np.allclose(out[labels == 1], per_few[1])


def _textured(seed, shape=(120, 160)):
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 255, shape).astype(np.uint8), (0, 0), 1.5)
    return cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)


def _rigid_flow_and_mover():
    H, W = 120, 160
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    # a bumpy surface (not a plane: a plane leaves F undetermined) seen by a camera moving sideways and forward
    f, cx, cy = 150.0, 79.5, 59.5
    inv_depth = 0.3 + 0.15 * np.sin(xs / 13) * np.cos(ys / 11) + 0.1 * xs / W
    t = np.array([0.2, 0.0, 0.1])
    X, Y = (xs - cx) / f, (ys - cy) / f
    z2 = 1 + t[2] * inv_depth
    u2 = f * (X + t[0] * inv_depth) / z2 + cx
    v2 = f * (Y + t[1] * inv_depth) / z2 + cy
    flow = np.stack([u2 - xs, v2 - ys], -1)
    mover = (ys > 40) & (ys < 80) & (xs > 100) & (xs < 140)
    flow[mover, 1] += 6.0  # moves across the epipolar lines
    return flow, mover


def test_fundamental_from_a_rigid_flow_and_a_planted_mover():
    flow, mover = _rigid_flow_and_mover()
    H, W = mover.shape
    F = fundamental_from_flow(flow, np.ones((H, W)), samples=4000, threshold=0.5)
    e = dense_sampson(F, flow)
    assert np.median(e[~mover]) < 0.05
    assert np.median(e[mover]) > 2.0
    p = chi2_probability(e, 1.0)
    assert p[mover].mean() > 0.8 and p[~mover].mean() < 0.05


def test_flow_confidences_are_high_where_flow_is_consistent():
    img1 = _textured(0)
    img2 = np.roll(img1, 3, axis=1)  # everything moves 3 px right (the left border is new)
    dis = DisFlow("medium")
    f, b, conf = dis.pair(img1, img2, tau=1.0)
    inner = (slice(10, -10), slice(10, -10))
    assert np.median(f[inner][..., 0]) == pytest.approx(3.0, abs=0.2)
    assert np.median(conf[inner]) > 0.8
    assert conf[:, -2:].max() == 0.0  # these pixels leave image 2
    assert np.median(photometric_confidence(img1, img2, f, 12.0)[inner]) > 0.8
    np.testing.assert_allclose(forward_backward_confidence(f, -f * 0 - 10, 1.0)[inner].max(), 0.0, atol=1e-6)


def test_only_confident_pixels_vote_for_an_object():
    # a static floor: 60% well-matched pixels (P~ ~ 0), 40% occlusion garbage (P~ = 1, confidence 0)
    prob = np.zeros((10, 10), np.float32)
    conf = np.ones((10, 10), np.float32)
    prob[:4], conf[:4] = 1.0, 0.0
    labels = np.ones((10, 10), np.uint16)
    labels[9, 9] = 2                        # a one-pixel object whose pixel is not confident
    conf[9, 9] = 0.0
    prob[9, 9] = 0.7
    every, per_all = aggregate_objects(prob, labels)
    voted, per_conf = aggregate_objects(prob, labels, conf, 0.5)
    assert per_all[1] == pytest.approx(0.5)  # a quarter down: 1, median: 0 -> the whole floor at 0.5
    assert per_conf[1] == pytest.approx(0.0)
    assert per_conf[2] == pytest.approx(0.7)  # too few confident pixels: all of them vote
    assert np.allclose(voted[labels == 1], 0.0) and not np.allclose(every[labels == 1], 0.0)



def test_fine_flow_is_closer_to_a_known_subpixel_shift_than_medium():
    img1 = _textured(3)
    M = np.float32([[1, 0, 2.35], [0, 1, -1.6]])   # image 2 = image 1 moved by (2.35, -1.6) px
    img2 = cv2.warpAffine(img1, M, (img1.shape[1], img1.shape[0]), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    inner = (slice(16, -16), slice(16, -16))
    err = {}
    for preset in ("medium", "fine"):
        f = DisFlow(preset)(img1, img2)
        err[preset] = float(np.mean(np.linalg.norm(f[inner] - [2.35, -1.6], axis=-1)))
    assert err["fine"] < 0.1 and err["fine"] < err["medium"], err
def test_label_groups_found_once_give_the_same_aggregation():
    rng = np.random.default_rng(5)
    labels = rng.integers(0, 6, (24, 32)).astype(np.uint16)
    groups = LabelGroups(labels)
    for _ in range(3):   # one grouping, several probability maps (as after each window BA)
        prob = rng.uniform(0, 1, labels.shape).astype(np.float32)
        conf = rng.uniform(0, 1, labels.shape).astype(np.float32)
        a, per_a = aggregate_objects(prob, labels, conf, 0.5)
        b, per_b = aggregate_objects(prob, groups, conf, 0.5)
        np.testing.assert_array_equal(a, b)
        assert per_a == per_b and sorted(per_a) == [1, 2, 3, 4, 5]
    with pytest.raises(AssertionError):
        aggregate_objects(np.zeros((24, 31), np.float32), groups)


# ----- the tracker's P_k maths as pure functions (issue 24)

def test_zero_error_gives_p_zero_and_labels_take_their_object_value():
    err = np.zeros((6, 8))
    conf = np.ones((6, 8))
    p, per = keyframe_probability(err, conf, 1.5, (16, 12))
    assert p.shape == (12, 16) and p.dtype == np.float32 and not per
    np.testing.assert_array_equal(p, 0.0)
    err[:, 4:] = 3.0                                   # the right half: e = 2 sigma -> P = 1 - exp(-2)
    labels = np.zeros((12, 16), np.uint16)
    labels[:, 10:] = 7                                 # an object well inside that half
    p, per = keyframe_probability(err, conf, 1.5, (16, 12), LabelGroups(labels))
    assert per[7] == pytest.approx(1 - np.exp(-2.0), rel=1e-6)
    np.testing.assert_allclose(p[:, 10:], 1 - np.exp(-2.0), rtol=1e-6)
    np.testing.assert_array_equal(p[:, :6], 0.0)


def test_noise_sigma_is_the_mad_standard_deviation_of_normal_errors():
    rng = np.random.default_rng(0)
    s = 2.0
    err = np.abs(rng.normal(0.0, s, (200, 200)))       # |N(0, s)|: median 0.6745 s, so 1.4826 x median = s
    conf = np.ones_like(err)
    assert noise_sigma(err, conf, 0.5, 1.0) == pytest.approx(s, rel=0.02)
    assert noise_sigma(err, conf, 0.5, 2.0) == pytest.approx(2 * s, rel=0.02)
    assert noise_sigma(err, conf, 10.0, 1.0) == 10.0   # never below the fixed sigma
    assert noise_sigma(err, conf, 0.5, 0.0) == 0.5     # sigma_mad 0: the fixed sigma only
    few = np.zeros_like(conf)
    few[0, :99] = 1.0                                  # under 100 confident pixels: the fixed sigma
    assert noise_sigma(err, few, 0.5, 1.0) == 0.5
    conf[err > np.median(err)] = 0.0                   # only confident pixels count: their median is lower
    assert noise_sigma(err, conf, 0.5, 1.0) < 0.8 * s


def test_dilation_grows_one_pixel_into_a_disc_and_the_opening_removes_it():
    P = np.zeros((41, 41), np.float32)
    P[20, 20] = 0.8
    grown = dilate_probability(P, 3)
    ys, xs = np.nonzero(grown)
    assert set(np.unique(grown)) == {0.0, np.float32(0.8)}
    assert np.hypot(ys - 20, xs - 20).max() == pytest.approx(3.0, abs=0.5) and len(ys) > 20
    np.testing.assert_array_equal(dilate_probability(P, 3, opening=1), 0.0)   # speckle: opened away first
    block = np.zeros_like(P)
    block[10:30, 10:30] = 0.5                          # an object wider than the opening survives it (less its corners)
    opened = dilate_probability(block, 0, opening=2)
    np.testing.assert_array_equal(opened[:, 14:26], block[:, 14:26])
    assert 0.97 * block.sum() < opened.sum() < block.sum()


def test_rigid_error_takes_the_second_largest_residual_where_two_edges_see_the_pixel():
    res = np.array([[1.0, 4.0, 2.0], [3.0, 0.0, 0.0], [2.0, 1.0, 0.0]])   # [E = 3, P = 3]
    use = np.array([[True, True, True], [True, False, False], [True, True, False]])
    # pixel 0: sorted 1 2 3 -> 2; pixel 1: two usable edges -> 1; pixel 2: one usable edge -> its 2
    np.testing.assert_allclose(rigid_error(res, use, 2.0, 0.5), np.array([2.0, 1.0, 2.0]) * 2.0 / 0.5)
    np.testing.assert_allclose(rigid_error(res[:1], use[:1], 1.0, 1.0), res[0])   # one edge: its residual
    sampson = np.array([[1.0, 5.0]])
    np.testing.assert_allclose(larger_error(sampson, np.array([[2.0, 1.0]]), 1.5), [[3.0, 5.0]])


def test_rigid_error_scale_follows_the_residuals_robust_spread_with_reprojection_mad():
    """Static pixels whose rigid residual is 2 px everywhere (real flow against the BA's prediction) and one
    mover at 20 px: with the fixed 1 px sigma every pixel is 2 sigma off; with the MAD floor the static ones are
    under 1 sigma and the mover stays far out. A floor never lowers the sigma below the fixed one."""
    res = np.full((2, 100), 2.0)
    res[:, 0] = 20.0
    use = np.ones_like(res, bool)
    fixed = rigid_error(res, use, 1.0, 1.0)
    mad = rigid_error(res, use, 1.0, 1.0, sigma_mad=2.0)
    assert fixed[1] == pytest.approx(2.0) and mad[1] == pytest.approx(2.0 / (2 * 1.4826 * 2.0))
    assert mad[0] / mad[1] == pytest.approx(10.0) and mad[0] > 3
    small = rigid_error(res * 0.1, use, 1.0, 1.0, sigma_mad=2.0)
    np.testing.assert_allclose(small, rigid_error(res * 0.1, use, 1.0, 1.0))   # 0.2 px spread: the fixed sigma holds


def test_rigid_error_scale_from_the_static_cells_per_edge_is_not_inflated_by_movers_filling_the_view():
    """A crowd: movers at 10 px fill 60 of 100 cells; the static cells' residual is 2 px on edge 0 and 3 px on
    the long-baseline edge 1. The whole-keyframe MAD floor reads its sigma off the movers and calls them 0.34
    sigma; the floor from the static cells, per edge, keeps them at 10 / (2 x 1.4826 x 3) = 1.12 sigma (edge 1's,
    the second largest) and puts the static cells at 0.34 on both edges (each edge's own noise, 2 and 3 px)."""
    res = np.empty((2, 100))
    res[0], res[1] = 2.0, 3.0
    res[:, :60] = 10.0
    use = np.ones_like(res, bool)
    static = np.arange(100) >= 60
    whole = rigid_error(res, use, 1.0, 1.0, sigma_mad=2.0)
    assert whole[0] == pytest.approx(10.0 / (2 * 1.4826 * 10.0))
    per_edge = rigid_error(res, use, 1.0, 1.0, static=static, static_mad=2.0)
    assert per_edge[0] == pytest.approx(10.0 / (2 * 1.4826 * 3.0))      # 1.69 (edge 0), 1.12 (edge 1): the second
    assert per_edge[99] == pytest.approx(2.0 / (2 * 1.4826 * 2.0))
    # under min_pixels static cells, or a spread under the fixed sigma: the fixed sigma holds
    np.testing.assert_allclose(rigid_error(res, use, 1.0, 1.0, static=np.arange(100) >= 90, static_mad=2.0),
                               rigid_error(res, use, 1.0, 1.0))
    np.testing.assert_allclose(rigid_error(res * 0.1, use, 1.0, 1.0, static=static, static_mad=2.0),
                               rigid_error(res * 0.1, use, 1.0, 1.0))


def test_grid_spread_writes_each_cell_over_its_pixels():
    g = Grid(10, 7, 3)                                 # 3 x 2 cells; one ragged column and row
    cells = np.arange(6, dtype=np.float32)
    dense = g.spread(cells, 7, 10)
    assert dense.shape == (7, 10) and dense.dtype == np.float32
    np.testing.assert_allclose(g.pool(dense), cells, rtol=1e-6)
    assert dense[6, 9] == cells[-1] and dense[0, 3] == cells[1]


def test_flow_sampson_error_is_near_zero_on_the_rigid_flow_and_scaled_to_ingest_pixels():
    flow, mover = _rigid_flow_and_mover()
    conf = np.ones(mover.shape)
    e1 = flow_sampson_error(flow, conf, 4000, 0.5, seed=0)
    e2 = flow_sampson_error(flow, conf, 4000, 0.5, seed=0, scale=2.0)
    assert e1.shape == mover.shape
    assert np.median(e1[~mover]) < 0.05 and np.median(e1[mover]) > 2.0
    np.testing.assert_array_equal(e2, e1 * 2.0)
    F = fundamental_from_flow(flow, conf, samples=4000, threshold=0.5, seed=0)
    np.testing.assert_array_equal(e1, dense_sampson(F, flow))


def test_unlabelled_pixels_are_aggregated_over_square_blocks():
    from dlrecon.probability.pixel import aggregate_objects, block_labels

    assert block_labels(None, (4, 6), 0) is None  # off: no labels stay no labels
    blocks = block_labels(None, (4, 6), 2)  # 2 blocks along the short side: 2 x 2 px squares, 3 columns
    np.testing.assert_array_equal(blocks, [[1, 1, 2, 2, 3, 3], [1, 1, 2, 2, 3, 3], [4, 4, 5, 5, 6, 6],
                                           [4, 4, 5, 5, 6, 6]])
    labels = np.zeros((4, 6), np.uint16)
    labels[:, :2] = 7  # a segment keeps its id; the unlabelled rest is numbered after it
    out = block_labels(labels, (4, 6), 2)
    assert (out[:, :2] == 7).all() and set(np.unique(out[:, 2:])) == {9, 10, 12, 13}
    speckle = np.zeros((4, 6), np.float32)
    speckle[0, 2] = 1.0  # one noisy pixel in a block of four: the block's median P, not the pixel's
    p, per_object = aggregate_objects(speckle, blocks)
    assert p[0, 2] == p[1, 3] and p[0, 2] < 0.5 and len(per_object) == 6

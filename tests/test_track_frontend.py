"""The track stage's front end on images it was not tuned on: the ORB-seeded flow when DIS fails, the
resolution rule, the focal-length estimate, and the ablation switch that must silence P everywhere.

The views come from a tiny ray caster (textured planes of a box room, exact poses) so the tests run in
seconds without the scene generator."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from dlrecon.config import TrackConfig
from dlrecon.flow.dis import DisFlow
from dlrecon.flow.seeded import pair_with_fallback
from dlrecon.geometry.camera import Intrinsics
from dlrecon.geometry.epipolar import relative_pose_from_flow
from dlrecon.geometry.focal import focal_from_fundamentals
from dlrecon.tracking.tracker import Tracker, TrackInputs, tracking_size


def texture(seed: int, size: int = 512) -> np.ndarray:
    """A random multi-scale grey texture float32 [size, size] in [0, 255]."""
    rng = np.random.default_rng(seed)
    out = np.zeros((size, size), np.float32)
    for s in (2, 8, 32):
        n = cv2.resize(rng.random((size // s, size // s)).astype(np.float32), (size, size), interpolation=cv2.INTER_CUBIC)
        out += n * s ** 0.5
    out -= out.min()
    return 255 * out / out.max()


def render(K: np.ndarray, cam_to_world: np.ndarray, W: int, H: int, tex: np.ndarray, k1: float = 0.0) -> np.ndarray:
    """uint8 [H, W] view of a box room (walls x = +-3, floor y = 1.2, ceiling y = -1.5, back z = 5; y down),
    through a lens with radial distortion k1 (x_d = x (1 + k1 |x|^2), normalised coordinates) when k1 != 0."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    norm = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T
    if k1:
        from dlrecon.geometry.focal import undistort_radial
        norm[..., :2] = undistort_radial(norm[..., :2].reshape(-1, 2), k1).reshape(H, W, 2)
    rays = norm @ cam_to_world[:3, :3].T
    o = cam_to_world[:3, 3]
    best = np.full((H, W), np.inf)
    u, v = np.zeros((H, W)), np.zeros((H, W))
    for axis, value, (a, b), off in ((2, 5.0, (0, 1), 0), (1, 1.2, (0, 2), 97), (1, -1.5, (0, 2), 211),
                                     (0, -3.0, (2, 1), 331), (0, 3.0, (2, 1), 419)):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (value - o[axis]) / rays[..., axis]
        hit = (t > 0) & (t < best)
        p = o + rays * np.where(np.isfinite(t), t, 0)[..., None]
        best = np.where(hit, t, best)
        u = np.where(hit, p[..., a] * 60 + off, u)
        v = np.where(hit, p[..., b] * 60 + off, v)
    img = cv2.remap(tex, u.astype(np.float32), v.astype(np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return np.clip(img, 0, 255).astype(np.uint8)


def pose(yaw_deg: float, t, pitch_deg: float = 0.0) -> np.ndarray:
    """Camera-to-world [4, 4]: a turn about the vertical axis and a pitch, centre t."""
    a, b = math.radians(yaw_deg), math.radians(pitch_deg)
    Ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Ry @ Rx, t
    return T


W, H = 320, 240
K300 = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])


def rotation_error_deg(R: np.ndarray, R_true: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(R.T @ R_true) - 1) / 2, -1, 1)))


def test_seeded_flow_is_taken_on_a_60_px_shift_and_gives_the_relative_pose():
    tex = texture(0)
    A, B = pose(0, (0, 0, 0)), pose(6.0, (0.5, 0, 0))   # 31 px of turn + 30 px of translation on the back wall
    g1, g2 = render(K300, A, W, H, tex), render(K300, B, W, H, tex)
    dis = DisFlow("fine")
    out = pair_with_fallback(dis, g1, g2, tau=1.0, below=TrackConfig().seed_below)
    assert out["plain_share"] < TrackConfig().seed_below      # plain DIS fails its forward-backward check
    assert out["seeded"] and out["seed_share"] > 0.6          # the seeded pair passes it over most of the image
    f = out["forward"]
    assert 50 < np.median(np.linalg.norm(f, axis=-1)) < 90    # the shift is what the test says
    ys, xs = np.mgrid[4:H:4, 4:W:4]
    x1 = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    rel = relative_pose_from_flow(x1, x1 + f[ys.ravel(), xs.ravel()], K300, out["forward_conf"][ys.ravel(), xs.ravel()])
    assert rel is not None
    true = np.linalg.inv(B) @ A                                 # camera 2 from camera 1
    assert rotation_error_deg(rel[0], true[:3, :3]) < 1.0
    t = true[:3, 3] / np.linalg.norm(true[:3, 3])
    assert math.degrees(math.acos(np.clip(rel[1] @ t, -1, 1))) < 5.0


def test_seeded_flow_is_not_tried_when_dis_passes():
    tex = texture(1)
    g1, g2 = render(K300, pose(0, (0, 0, 0)), W, H, tex), render(K300, pose(0.5, (0.05, 0, 0)), W, H, tex)
    out = pair_with_fallback(DisFlow("fine"), g1, g2, tau=1.0, below=0.5)
    assert out["plain_share"] > 0.8 and out["seed_share"] is None and not out["seeded"]


@pytest.mark.parametrize("size, expect", [((320, 240), (320, 240)), ((640, 480), (320, 240)), ((1241, 376), (503, 153)),
                                          ((200, 100), (200, 100))])
def test_tracking_size_keeps_the_pixel_count_for_any_aspect(size, expect):
    assert tracking_size(*size, TrackConfig()) == expect
    w, h = tracking_size(*size, TrackConfig())
    assert w * h <= TrackConfig().pixels * 1.01


def test_tracking_size_long_side_overrides():
    assert tracking_size(1241, 376, TrackConfig(long_side=320)) == (320, 97)


def fundamental(K: np.ndarray, c2w_1: np.ndarray, c2w_2: np.ndarray) -> np.ndarray:
    rel = np.linalg.inv(c2w_2) @ c2w_1
    R, t = rel[:3, :3], rel[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Ki = np.linalg.inv(K)
    return Ki.T @ tx @ R @ Ki


def test_focal_from_exact_fundamentals_finds_a_40_degree_lens():
    f = 0.5 * W / math.tan(math.radians(20))
    K = np.array([[f, 0, 159.5], [0, f, 119.5], [0, 0, 1]])
    views = [pose(3 * math.sin(i), (0.2 * i, 0.05 * i, 0.1 * math.cos(i)), 2 * math.cos(i)) for i in range(5)]
    Fs = [fundamental(K, views[i], views[i + 1]) for i in range(4)]
    guess = Intrinsics.from_fov(W, H, 65.0).fx
    est, cost = focal_from_fundamentals(Fs, 159.5, 119.5, guess)
    assert abs(est / f - 1) < 0.03 and cost < 1e-3


SW, SH = 160, 120   # the ablation test's smaller views (three tracker runs)
K150 = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])


def sequence(n: int = 8):
    tex = texture(2)
    return [np.repeat(render(K150, pose(0.8 * i, (0.08 * i, 0, 0.02 * i)), SW, SH, tex)[..., None], 3, -1) for i in range(n)]


def random_labels(seed: int):
    rng = np.random.default_rng(seed)

    def labels(i: int) -> np.ndarray:
        blocks = rng.integers(0, 5, (6, 8)).astype(np.uint16)   # a few ids cutting across the planes
        return cv2.resize(blocks, (SW, SH), interpolation=cv2.INTER_NEAREST)
    return labels


def test_use_probability_false_means_p_has_no_effect():
    imgs = sequence()
    intr = Intrinsics(150.0, 150.0, 79.5, 59.5, SW, SH, "dataset")
    rng = np.random.default_rng(5)
    feedback = [rng.random((SH, SW)).astype(np.float32) for _ in imgs]

    def run(use_probability: bool, labels, fb=lambda i: None):
        cfg = TrackConfig(use_probability=use_probability, keyframe_flow=3.0, global_iters=4, use_feedback=True,
                          flow_threads=1)
        inputs = TrackInputs(len(imgs), np.arange(len(imgs)) / 15.0, intr, lambda i: imgs[i], labels, feedback=fb)
        return Tracker(cfg, inputs).run()

    none = run(False, lambda i: None)
    noisy = run(False, random_labels(0), lambda i: feedback[i])
    assert none.keyframes == noisy.keyframes
    np.testing.assert_array_equal(none.cam_to_world, noisy.cam_to_world)
    # the P maps themselves do differ (they are still written out), and with the weighting on they change the poses
    assert any(not np.array_equal(none.prob[f], noisy.prob[f]) for f in none.keyframes)
    weighted = run(True, random_labels(0), lambda i: feedback[i])
    assert not np.array_equal(weighted.cam_to_world, none.cam_to_world)

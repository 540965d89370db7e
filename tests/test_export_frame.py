"""The files' frame: up axes, floor levelling under the cameras, Gaussians moved with it, the sidecar's undo."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dlrecon.export.frame import AXES, ExportFrame, find_floor, transform_gaussians, transform_points
from dlrecon.export.ply import read_gaussian_ply, write_gaussian_ply
from dlrecon.export.views import whitening
from dlrecon.io.gaussians import GaussianArrays


def tilted_room(seed=0, tilt_deg=12.0):
    """A floor (y = +1.2, y down), two walls and a table top in an OpenCV-like world, then turned by `tilt_deg`
    about x and z (a camera held askew); cameras at y = 0 looking along z. Returns (points, poses, turn)."""
    rng = np.random.default_rng(seed)
    floor = np.c_[rng.uniform(-2, 2, 4000), np.full(4000, 1.2), rng.uniform(-1, 3, 4000)]
    wall = np.c_[rng.uniform(-2, 2, 3000), rng.uniform(-1.5, 1.2, 3000), np.full(3000, 3.0)]
    side = np.c_[np.full(2000, -2.0), rng.uniform(-1.5, 1.2, 2000), rng.uniform(-1, 3, 2000)]
    table = np.c_[rng.uniform(0.5, 1.2, 800), np.full(800, 0.45), rng.uniform(1.0, 1.8, 800)]  # smaller, higher
    pts = np.concatenate([floor, wall, side, table]) + rng.normal(0, 0.003, (9800, 3))
    poses = np.tile(np.eye(4), (10, 1, 1))
    poses[:, 0, 3] = np.linspace(-1, 1, 10)
    turn = Rotation.from_euler("xz", [tilt_deg, -0.6 * tilt_deg], degrees=True).as_matrix()
    poses[:, :3, :3] = turn
    poses[:, :3, 3] = poses[:, :3, 3] @ turn.T
    return pts @ turn.T, poses, turn


def test_axes_are_rotations_with_the_promised_up():
    down = np.array([0.0, 1.0, 0.0])  # OpenCV-like: +y is down
    for up, expected in (("y", [0, -1, 0]), ("z", [0, 0, -1]), ("opencv", [0, 1, 0])):
        assert np.isclose(np.linalg.det(AXES[up]), 1.0)
        np.testing.assert_allclose(AXES[up] @ down, expected)


def test_floor_found_under_the_cameras_not_the_table():
    pts, poses, turn = tilted_room()
    floor = find_floor(pts, poses)
    assert floor is not None
    true_up = turn @ np.array([0.0, -1.0, 0.0])
    assert np.degrees(np.arccos(np.clip(floor.normal @ true_up, -1, 1))) < 1.0
    # the floor plane is 1.2 below the cameras (y = 0) along the true up
    assert abs(floor.offset - 1.2) < 0.02
    assert floor.inliers >= 3500


def test_levelled_files_have_the_floor_at_zero_and_up_up():
    pts, poses, _ = tilted_room(seed=1)
    frame = ExportFrame.estimate(pts, poses)
    assert frame.up_source == "floor"
    floor_pts = pts[:4000]
    for up, axis, sign in (("y", 1, 1), ("z", 2, 1)):
        m = frame.file_from_world(up)
        f = transform_points(m, floor_pts)
        assert np.abs(f[:, axis]).max() < 0.02                       # flat, at height 0
        cams = transform_points(m, poses[:, :3, 3])
        np.testing.assert_allclose(cams[:, axis], 1.2, atol=0.02)    # cameras 1.2 above it
        back = transform_points(np.linalg.inv(m), f)                 # the sidecar's undo
        np.testing.assert_allclose(back, floor_pts, atol=1e-9)
    np.testing.assert_array_equal(frame.file_from_world("opencv"), np.eye(4))
    with pytest.raises(ValueError):
        frame.file_from_world("x")


def test_no_floor_levels_on_the_cameras():
    pts, poses, turn = tilted_room(seed=2)
    walls_only = pts[4000:9000]
    assert find_floor(walls_only, poses) is None
    frame = ExportFrame.estimate(walls_only, poses)
    assert frame.up_source == "cameras" and frame.floor is None
    up_in_file = frame.file_from_world("y")[:3, :3] @ (turn @ np.array([0.0, -1.0, 0.0]))
    np.testing.assert_allclose(up_in_file, [0, 1, 0], atol=1e-9)


def test_transformed_gaussians_keep_their_shape_in_the_new_frame(tmp_path):
    rng = np.random.default_rng(3)
    n = 50
    q = Rotation.random(n, random_state=4).as_quat()[:, [3, 0, 1, 2]]
    g = GaussianArrays(means=rng.normal(size=(n, 3)), log_scales=rng.normal(-3, 0.5, (n, 3)), quats=q,
                       opacity_logits=rng.normal(size=n), colors=rng.uniform(size=(n, 3)), prob=rng.uniform(size=n),
                       label=rng.integers(0, 4, n), created_kf=np.zeros(n))
    pts, poses, _ = tilted_room()
    m = ExportFrame.estimate(pts, poses).file_from_world("z")
    t = transform_gaussians(m, g)
    np.testing.assert_allclose(t.means, transform_points(m, g.means), atol=1e-5)
    # covariance in the new frame = R Sigma R^T
    w0, w1 = whitening(g).astype(np.float64), whitening(t).astype(np.float64)
    cov0 = np.linalg.inv(np.swapaxes(w0, 1, 2) @ w0)
    cov1 = np.linalg.inv(np.swapaxes(w1, 1, 2) @ w1)
    r = m[:3, :3]
    np.testing.assert_allclose(cov1, r @ cov0 @ r.T, rtol=1e-3, atol=1e-9)
    np.testing.assert_array_equal(t.label, g.label)
    # the PLY header names the frame
    write_gaussian_ply(tmp_path / "g.ply", t, comments=["dlrecon up z: test"])
    assert b"comment dlrecon up z: test" in (tmp_path / "g.ply").read_bytes()[:2000]
    np.testing.assert_allclose(read_gaussian_ply(tmp_path / "g.ply").means, t.means)

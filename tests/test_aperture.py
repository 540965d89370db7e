"""The aperture problem in P_k (issue 23): on stripes the flow is known across them only, so a slide along them
(what DIS gives on the hall's striped wall and its forward-backward check passes) must not read as motion, while
a 2-D texture that truly moves against the camera's motion still does."""
import numpy as np
import pytest
import torch

from dlrecon.geometry import se3
from dlrecon.probability.pixel import (
    aperture_factor,
    aperture_metric,
    aperture_sampson_error,
    flow_sampson_error,
    keyframe_probability,
    texture_directions,
)
from dlrecon.tracking.ba import Camera, reproject, rigid_residual

H, W = 120, 160
STRIPES = (slice(10, 110), slice(95, 150))   # vertical stripes, 6 px period
PATCH = (slice(20, 70), slice(15, 60))       # noise texture, the mover


def _image(seed=0):
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, (H // 4 + 1, W // 4 + 1)).astype(np.float32)
    img = np.kron(noise, np.ones((4, 4), np.float32))[:H, :W]   # blocky 2-D texture everywhere
    cols = np.arange(W)
    img[STRIPES] = np.where((cols[STRIPES[1]] // 3) % 2 == 0, 40.0, 220.0)[None, :]
    return img.astype(np.uint8)


def _pair():
    """Flow [H, W, 2] of a rigid camera step over a scene of varying depth (not a plane, so F is defined), the
    stripes' flow slid 4 px along them, the patch moved 3 px upwards (against the camera's sideways motion)."""
    fx = fy = 150.0
    cx, cy = (W - 1) / 2, (H - 1) / 2
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    Z = 3.0 + 1.0 * np.sin(xs / 23.0) + 0.7 * np.cos(ys / 17.0)
    X = np.stack([(xs - cx) / fx * Z, (ys - cy) / fy * Z, Z], -1) + np.array([0.15, 0.0, 0.03])
    flow = np.stack([fx * X[..., 0] / X[..., 2] + cx - xs, fy * X[..., 1] / X[..., 2] + cy - ys], -1)
    flow[STRIPES + (1,)] += 4.0
    flow[PATCH + (1,)] -= 3.0
    return flow.astype(np.float32)


def test_texture_directions_find_the_stripes():
    direction, q = texture_directions(_image(), 2.0, 0.05)
    inner = (slice(20, 100), slice(105, 140))
    assert q[inner].max() < 0.05                                 # 1-D: nothing known along the stripes
    assert np.abs(direction[inner][..., 0]).min() > 0.99         # the gradient runs across them (x)
    assert np.median(q[PATCH]) == 1.0                            # the blocky noise is a 2-D texture
    flat, qf = texture_directions(np.full((H, W), 128, np.uint8), 2.0, 0.05)
    assert (qf == 1.0).all()                                     # untextured: left as it was


def test_a_slide_along_the_stripes_is_not_motion_a_moving_patch_still_is():
    flow = _pair()
    conf = np.ones((H, W), np.float32)
    fit = conf.copy()      # F from the still pixels: this test is about the error, not about F's robustness
    fit[STRIPES] = fit[PATCH] = 0.0
    plain = flow_sampson_error(flow, fit, 4000, 0.5, seed=0)
    aware = flow_sampson_error(flow, fit, 4000, 0.5, seed=0, texture=texture_directions(_image(), 2.0, 0.05))
    inner = (slice(20, 100), slice(105, 140))
    assert np.median(plain[inner]) > 2.0                         # without the aperture the stripes read as motion
    assert np.median(aware[inner]) < 0.3
    assert np.median(aware[PATCH]) > 2.0                         # the mover keeps its error
    assert np.median(aware[PATCH]) == pytest.approx(np.median(plain[PATCH]), rel=0.05)
    # ... and so its P_k: the stripes' object low, the patch's high
    labels = np.zeros((H, W), np.int64)
    labels[STRIPES] = 1
    labels[PATCH] = 2
    _, per_object = keyframe_probability(aware, conf, 1.0, (W, H), labels)
    assert per_object[1] < 0.15 and per_object[2] > 0.8
    _, before = keyframe_probability(plain, conf, 1.0, (W, H), labels)
    assert before[1] > 0.9                                       # the defect this guards against


def test_uninformed_pixels_neither_vote_nor_set_the_noise_sigma():
    flow = _pair()
    fit = np.ones((H, W), np.float32)
    fit[STRIPES] = fit[PATCH] = 0.0
    texture = texture_directions(_image(), 2.0, 0.05)
    err, vote = aperture_sampson_error(flow, fit, 4000, 0.5, 0, 1.0, texture)
    np.testing.assert_array_equal(err, flow_sampson_error(flow, fit, 4000, 0.5, seed=0, texture=texture))
    inner = (slice(20, 100), slice(105, 140))
    assert (vote[inner] == 0).all()                              # the stripes' shrunk errors do not vote
    assert (vote[PATCH] == fit[PATCH]).all() and (vote[:, :10] == 1).all()   # 2-D texture: as given


def test_aperture_factor_keeps_stripes_that_cross_the_epipolar_normal():
    # epipolar lines vertical (F of a vertical translation): their normal is x, across vertical stripes
    F = np.array([[0, 0, 1.0], [0, 0, 0], [-1.0, 0, 0]])
    direction = np.zeros((4, 5, 2), np.float32)
    direction[..., 0] = 1.0
    q = np.full((4, 5), 1e-3, np.float32)
    np.testing.assert_allclose(aperture_factor(F, (4, 5), direction, q), 1.0, atol=1e-6)
    direction = direction[..., ::-1].copy()                      # horizontal stripes: the normal lies along them
    assert aperture_factor(F, (4, 5), direction, q).max() < 0.05


def test_rigid_residual_under_the_texture_metric():
    cam = Camera(150.0, 150.0, 79.5, 59.5)
    ys, xs = torch.meshgrid(torch.arange(15) * 8 + 3.5, torch.arange(20) * 8 + 3.5, indexing="ij")
    rays = cam.rays(torch.stack([xs, ys], -1).reshape(-1, 2).double())
    c2w = [torch.eye(4, dtype=torch.float64)] + [se3.exp(torch.tensor([0.1 * k, 0.01 * k, 0.02 * k, 0, 0.01 * k, 0],
                                                                      dtype=torch.float64)) for k in (1, 2)]
    poses = se3.inverse(torch.stack(c2w))
    g = torch.Generator().manual_seed(0)
    disps = 1.0 / (2.0 + 2.0 * torch.rand(3, rays.shape[0], generator=g, dtype=torch.float64))
    src, dst = torch.tensor([0, 0]), torch.tensor([1, 2])
    targets = reproject(poses, disps, rays, src, dst, cam, False).uv.clone()
    P = rays.shape[0]
    stripes = torch.zeros(P, dtype=torch.bool)
    stripes[:150] = True                                         # the top half: vertical stripes
    mover = torch.zeros(P, dtype=torch.bool)
    mover[200:240] = True
    targets[0, stripes, 1] += 3.0                                # a different slide on each edge
    targets[1, stripes, 1] -= 2.0
    targets[:, mover, 1] -= 3.0
    metric = np.zeros((P, 3))
    metric[:, 0] = metric[:, 2] = 1.0                            # isotropic: the plain norm
    metric[stripes.numpy()] = aperture_metric(np.array([[1.0, 0.0]]), np.array([1e-3]))
    conf = torch.ones(2, P, dtype=torch.float64)
    plain, _ = rigid_residual(poses, disps, rays, cam, 0, [1, 2], targets, conf)
    aware, use = rigid_residual(poses, disps, rays, cam, 0, [1, 2], targets, conf, metric=torch.from_numpy(metric))
    assert use.all()
    assert plain[:, stripes].min() > 1.5 and aware[:, stripes].max() < 0.2
    assert aware[:, mover].min() > 1.0                           # the 2-D mover keeps its residual
    still = ~(stripes | mover)
    torch.testing.assert_close(aware[:, still], plain[:, still], rtol=1e-6, atol=1e-6)

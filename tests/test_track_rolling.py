"""Rolling shutter in the tracker (dlrecon/tracking/rolling.py): the first-order correction of the observations."""

import cv2
import numpy as np
import pytest
import torch

from dlrecon.config import TrackConfig
from dlrecon.geometry import se3
from dlrecon.geometry.camera import Intrinsics
from dlrecon.tracking import rolling, tracker
from dlrecon.tracking.ba import Camera, motion_only
from dlrecon.tracking.rolling import keyframe_twists, row_time, rs_delta
from dlrecon.tracking.tracker import Tracker, TrackInputs

W, H = 160, 120
CAM = Camera(150.0, 150.0, 79.5, 59.5)
XI = torch.tensor([0.03, -0.01, 0.005, 0.004, 0.02, -0.006], dtype=torch.float64)   # twist per frame
# the second camera's twist: the motion turned (with one twist for both, exp(s xi) commutes with the pair's own
# motion exp(2 xi) and the same row of both views sees no shutter effect at all)
XJ = torch.tensor([-0.02, 0.03, 0.01, 0.02, -0.03, 0.01], dtype=torch.float64)


def _grid(step=8):
    v, u = np.mgrid[step // 2:H:step, step // 2:W:step].astype(np.float64)
    uv = torch.from_numpy(np.stack([u.ravel(), v.ravel()], 1))
    return uv, CAM.rays(uv)


def _rs_observations(T_i, T_j, xi_i, xi_j, rays, disps, readout, iters=30):
    """Where source rays of a rolling-shutter camera i (each at its own row's instant, exact exponentials) land
    in rolling-shutter camera j: the target row sets j's instant, solved by fixed-point iteration."""
    v_i = CAM.fy * rays[:, 1] + CAM.cy
    Ti_s = se3.exp(row_time(v_i, readout, H)[:, None] * xi_i) @ T_i                 # [P, 4, 4]
    X = se3.inverse(Ti_s)[:, :3, :3] @ (rays / disps[:, None])[..., None] + se3.inverse(Ti_s)[:, :3, 3:]
    v = v_i.clone()
    for _ in range(iters):
        Tj_s = se3.exp(row_time(v, readout, H)[:, None] * xi_j) @ T_j
        p = (Tj_s[:, :3, :3] @ X + Tj_s[:, :3, 3:])[..., 0]
        uv = torch.stack([CAM.fx * p[:, 0] / p[:, 2] + CAM.cx, CAM.fy * p[:, 1] / p[:, 2] + CAM.cy], -1)
        v = uv[:, 1]
    return uv


def _pair(readout):
    uv, rays = _grid()
    rng = np.random.default_rng(3)
    disps = torch.from_numpy(rng.uniform(0.2, 0.6, len(rays)))
    T_i = torch.eye(4, dtype=torch.float64)
    T_j = se3.exp(2 * XI) @ T_i                                  # two frames later, at constant velocity
    return rays, disps, T_i, T_j, _rs_observations(T_i, T_j, XI, XJ, rays, disps, readout)


def _pose_error(T, T_true):
    return float(se3.log(T @ se3.inverse(T_true)).norm())


def test_the_correction_recovers_the_global_shutter_pose_of_a_rolling_shutter_pair():
    readout = 0.6
    rays, disps, T_i, T_j, targets = _pair(readout)
    w = torch.ones(1, len(rays), dtype=torch.float64)
    args = (T_i[None], disps[None], rays, CAM)
    plain, _ = motion_only(*args, targets[None], w, T_i, iters=20, width=5.0)
    T = plain
    for _ in range(3):   # the correction at the current state, then the usual global-shutter fit
        delta = rs_delta(T_i[None], T[None], XI[None], XJ[None], disps[None], rays, targets[None], CAM, readout, H)
        T, _ = motion_only(*args, targets[None] - delta, w, T, iters=20, width=5.0)
    e_plain, e_rs = _pose_error(plain, T_j), _pose_error(T, T_j)
    assert e_plain > 5e-3                       # the pair really is bent by the shutter
    assert e_rs < 0.05 * e_plain, (e_plain, e_rs)


def test_the_correction_is_the_rolling_minus_the_global_projection_to_first_order():
    readout = 0.5
    rays, disps, T_i, T_j, _ = _pair(0.0)
    gs = _pair(0.0)[4]                      # a global-shutter camera sees these targets
    rs = _rs_observations(T_i, T_j, XI, XJ, rays, disps, readout)
    delta = rs_delta(T_i[None], T_j[None], XI[None], XJ[None], disps[None], rays, rs[None], CAM, readout, H)[0]
    true = rs - gs
    assert float(true.norm(dim=-1).max()) > 1.0                 # pixels of shutter effect
    assert float((delta - true).norm(dim=-1).max()) < 0.05 * float(true.norm(dim=-1).max())
    zero = rs_delta(T_i[None], T_j[None], XI[None], XJ[None], disps[None], rays, rs[None], CAM, 0.0, H)
    assert torch.equal(zero, torch.zeros_like(zero))


def test_keyframe_twists_of_a_constant_velocity_path_are_its_twist():
    frames = [0, 2, 3, 6]
    poses = torch.stack([se3.exp(f * XI) for f in frames])
    xi = keyframe_twists(poses, frames)
    assert torch.allclose(xi, XI.expand(4, 6), atol=1e-9)
    assert torch.equal(keyframe_twists(poses[:1], frames[:1]), torch.zeros(1, 6, dtype=torch.float64))


def _inputs(count, shift_per_frame=3):
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.integers(0, 255, (H + 40, W + 200)).astype(np.uint8), (0, 0), 2.0)
    tex = cv2.cvtColor(cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX), cv2.COLOR_GRAY2RGB)
    frames = [np.ascontiguousarray(tex[20:20 + H, 10 + shift_per_frame * i:10 + shift_per_frame * i + W])
              for i in range(count)]
    return TrackInputs(count, np.arange(count) / 15.0, Intrinsics(150.0, 150.0, 79.5, 59.5, W, H), lambda i: frames[i])


def test_readout_zero_never_touches_the_ba(monkeypatch):
    """rolling_shutter 0 (the default): the correction is never computed, and the passes key changes nothing."""
    base = Tracker(TrackConfig(pixels=W * H, global_threads=1), _inputs(8)).run()

    def boom(*a, **k):
        raise AssertionError("rs_delta called with readout 0")

    monkeypatch.setattr(tracker, "rs_delta", boom)
    monkeypatch.setattr(rolling, "rs_delta", boom)
    again = Tracker(TrackConfig(pixels=W * H, global_threads=1, rs_passes=3), _inputs(8)).run()
    assert np.array_equal(base.cam_to_world, again.cam_to_world)
    assert base.residuals == again.residuals
    assert base.rolling == {"readout": 0.0}


@pytest.mark.parametrize("min_gain", [0.0, 1.0])
def test_the_readout_estimate_picks_the_lowest_summed_cost_unless_its_gain_is_small(min_gain):
    run = Tracker(TrackConfig(pixels=W * H, global_threads=1, rs_estimate=True, window=3, rs_windows=2,
                              rs_candidates=[0.0, 0.5, 1.0], rs_min_gain=min_gain), _inputs(12, 6)).run()
    costs = run.rolling["costs"]
    assert set(costs) == {0.0, 0.5, 1.0} and len(run.rolling["estimated_at"]) == 2
    # min_gain 1: nothing beats readout 0 by all of its cost; 0: the lowest sum, whichever it is
    assert run.rolling["readout"] == (0.0 if min_gain == 1.0 else min(costs, key=costs.get))
    assert np.isfinite(run.cam_to_world).all()


@pytest.mark.parametrize("value", [-0.1, 1.5])
def test_a_readout_outside_the_frame_interval_is_an_error(value):
    from dlrecon.config import Config, apply_overrides
    from dlrecon.errors import DlreconError

    with pytest.raises(DlreconError):
        apply_overrides(Config(), [f"track.rolling_shutter={value}"])

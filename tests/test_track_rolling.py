"""Rolling shutter in the tracker (dlrecon/tracking/rolling.py): the first-order correction of the observations."""

import cv2
import numpy as np
import pytest
import torch

from dlrecon.config import TrackConfig
from dlrecon.geometry import se3
from dlrecon.geometry.camera import Intrinsics
from dlrecon.tracking import rolling, tracker
from dlrecon.tracking.ba import Camera, bundle_adjust, motion_only, robust_cost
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
    """rolling_shutter 0 without the estimate: the correction is never computed, and the passes key changes
    nothing."""
    base = Tracker(TrackConfig(pixels=W * H, global_threads=1, rs_estimate=False), _inputs(8)).run()

    def boom(*a, **k):
        raise AssertionError("rs_delta called with readout 0")

    monkeypatch.setattr(tracker, "rs_delta", boom)
    monkeypatch.setattr(rolling, "rs_delta", boom)
    again = Tracker(TrackConfig(pixels=W * H, global_threads=1, rs_estimate=False, rs_passes=3), _inputs(8)).run()
    assert np.array_equal(base.cam_to_world, again.cam_to_world)
    assert base.residuals == again.residuals
    assert base.rolling == {"readout": 0.0}


@pytest.mark.parametrize("min_gain", [0.0, 1.0])
def test_the_readout_estimate_picks_the_lowest_summed_cost_unless_its_gain_is_small(min_gain):
    run = Tracker(TrackConfig(pixels=W * H, global_threads=1, rs_estimate=True, window=3, rs_windows=2,
                              rs_candidates=[0.0, 0.5, 1.0], rs_min_gain=min_gain), _inputs(12, 6)).run()
    costs = run.rolling["costs"]
    assert set(costs) == {0.0, 0.5, 1.0} and len(run.rolling["estimated_at"]) == 2
    # min_gain 1: nothing beats readout 0 by all of its cost; 0: the lowest sum, whichever it is, refined
    best, readout = rolling.choose_readout(costs, min_gain)
    assert best == (0.0 if min_gain == 1.0 else min(costs, key=costs.get))
    assert run.rolling["readout"] == readout and (readout == 0.0 if min_gain == 1.0 else True)
    assert np.isfinite(run.cam_to_world).all()


@pytest.mark.parametrize("value", [-0.1, 1.5])
def test_a_readout_outside_the_frame_interval_is_an_error(value):
    from dlrecon.config import Config, apply_overrides
    from dlrecon.errors import DlreconError

    with pytest.raises(DlreconError):
        apply_overrides(Config(), [f"track.rolling_shutter={value}"])


# ----- the readout estimate on an exact window (no images): uneven keyframe gaps on a path that speeds up

WIN_FRAMES = [0, 1, 2, 6, 7, 8]
ACCEL = 0.03          # the path parameter f + ACCEL f^2: the camera speeds up by a third over the window


def _path_pose(f):
    """World-to-camera poses [..., 4, 4] at frames f (tensor): the twist XI along the accelerating time."""
    return se3.exp((f + ACCEL * f * f)[..., None] * XI)


def _chord_twists(poses, frames):
    """The old twist: the chord log(T_b T_a^-1) / (f_b - f_a) over the neighbouring keyframes."""
    idx = torch.arange(len(frames))
    a, b = (idx - 1).clamp(min=0), (idx + 1).clamp(max=len(frames) - 1)
    f = torch.tensor(frames, dtype=poses.dtype)
    return se3.log(poses[b] @ se3.inverse(poses[a])) / (f[b] - f[a])[:, None]


def _window_observations(readout):
    """Exact rolling-shutter flow targets of every keyframe pair within 2 of each other in WIN_FRAMES."""
    uv, rays = _grid(10)
    rng = np.random.default_rng(5)
    disps = torch.from_numpy(rng.uniform(0.25, 0.6, (len(WIN_FRAMES), len(rays))))
    edges = [(a, b) for a in range(len(WIN_FRAMES)) for b in range(len(WIN_FRAMES)) if a != b and abs(a - b) <= 2]
    targets = []
    for a, b in edges:
        Ti = _path_pose(WIN_FRAMES[a] + row_time(uv[:, 1], readout, H))                 # [P, 4, 4] per row
        Xc = rays / disps[a][:, None]
        X = (se3.inverse(Ti)[:, :3, :3] @ Xc[..., None])[..., 0] + se3.inverse(Ti)[:, :3, 3]
        v = uv[:, 1].clone()
        for _ in range(10):        # the target row sets the target's instant
            Tj = _path_pose(WIN_FRAMES[b] + row_time(v, readout, H))
            p = (Tj[:, :3, :3] @ X[..., None])[..., 0] + Tj[:, :3, 3]
            t = torch.stack([CAM.fx * p[:, 0] / p[:, 2] + CAM.cx, CAM.fy * p[:, 1] / p[:, 2] + CAM.cy], -1)
            v = t[:, 1]
        targets.append(t)
    ii, jj = torch.tensor([e[0] for e in edges]), torch.tensor([e[1] for e in edges])
    return rays, disps, ii, jj, torch.stack(targets)


def _readout_profile(readout, twists=keyframe_twists, candidates=(0.0, 0.25, 0.5, 0.75, 1.0)):
    """The estimate's criterion on the exact window: the robust cost after a BA at each candidate readout (the
    tracker's passes: correction at the current state, then the global-shutter BA), from the same start."""
    rays, disps, ii, jj, targets = _window_observations(readout)
    T0 = _path_pose(torch.tensor(WIN_FRAMES, dtype=torch.float64))
    weights = ((targets[..., 0] > 0) & (targets[..., 0] < W) & (targets[..., 1] > 0) & (targets[..., 1] < H)).double()
    fixed = torch.zeros(len(WIN_FRAMES), dtype=torch.bool)
    fixed[:2] = True                                   # as the tracker's windows: the first two poses held
    start = disps * torch.from_numpy(np.random.default_rng(6).uniform(0.95, 1.05, disps.shape))
    costs = {}
    for c in candidates:
        T, d = T0.clone(), start.clone()
        for _ in range(3 if c > 0 else 1):
            xi = twists(T, WIN_FRAMES)
            tg = targets - rs_delta(T[ii], T[jj], xi[ii], xi[jj], d[ii], rays, targets, CAM, c, H) if c > 0 else targets
            res = bundle_adjust(T, d, rays, CAM, ii, jj, tg, weights, fixed, iters=10, width=0.5)
            T, d = res.poses, res.disps.double()
        xi = twists(T, WIN_FRAMES)
        tg = targets - rs_delta(T[ii], T[jj], xi[ii], xi[jj], d[ii], rays, targets, CAM, c, H) if c > 0 else targets
        costs[c] = robust_cost(T, d, rays, CAM, ii, jj, tg, weights, 0.5)
    return costs


def test_keyframe_twists_of_an_accelerating_path_with_uneven_gaps_are_its_twist():
    """The slope of the quadratic through the neighbours is exact on this path; the chord over them is not
    (frames 2 and 6 sit between gaps of 1 and 4 frames)."""
    f = torch.tensor(WIN_FRAMES, dtype=torch.float64)
    poses = _path_pose(f)
    true = (1 + 2 * ACCEL * f)[:, None] * XI
    assert torch.allclose(keyframe_twists(poses, WIN_FRAMES), true, atol=1e-9)
    chord = _chord_twists(poses, WIN_FRAMES)
    assert float((chord[2] - true[2]).norm()) > 0.05 * float(true[2].norm())


@pytest.mark.parametrize("truth", [0.35, 0.6, 0.0])
def test_the_readout_estimate_recovers_the_readout_of_an_exact_window(truth):
    """Cost after solve per candidate, then `choose_readout`: within 0.1 of a readout between the candidates,
    exactly 0 on a global-shutter window."""
    costs = _readout_profile(truth)
    best, readout = rolling.choose_readout(costs, 0.01)
    assert abs(readout - truth) < 0.1, (costs, readout)
    if truth == 0.0:
        assert best == 0.0 and readout == 0.0


def test_the_chord_twists_were_what_hid_the_readout():
    """The same window with the old chord twists: their error costs more than the shutter explains, and the
    estimate reads a readout of 0.6 as none at all."""
    costs = _readout_profile(0.6, twists=_chord_twists)
    assert rolling.choose_readout(costs, 0.01)[1] < 0.3, costs


def test_choose_readout_refines_between_candidates_and_keeps_small_gains_at_zero():
    parabola = {c: (c - 0.4) ** 2 + 1.0 for c in (0.0, 0.25, 0.5, 0.75, 1.0)}
    assert rolling.choose_readout(parabola, 0.0) == (0.5, pytest.approx(0.4))
    assert rolling.choose_readout(parabola, 0.2) == (0.0, 0.0)      # 1.01 is not 20 % below 1.16
    edge = {0.0: 3.0, 0.5: 2.0, 1.0: 1.0}
    assert rolling.choose_readout(edge, 0.0) == (1.0, 1.0)          # at the end of the candidates: itself


def test_the_estimate_is_the_default_and_leaves_a_global_shutter_run_bit_for_bit():
    """rs_estimate is on by default (the paper preset turns it off); where it keeps readout 0 every pose is the
    one of the run without it."""
    from dlrecon.config import Config, apply_overrides, preset_overrides

    assert TrackConfig().rs_estimate and not apply_overrides(Config(), preset_overrides("paper")).track.rs_estimate
    cfg = dict(pixels=W * H, global_threads=1)
    off = Tracker(TrackConfig(rs_estimate=False, **cfg), _inputs(20, 3)).run()
    on = Tracker(TrackConfig(**cfg), _inputs(20, 3)).run()
    assert on.rolling["readout"] == 0.0 and len(on.rolling["estimated_at"]) >= 1
    assert np.array_equal(off.cam_to_world, on.cam_to_world)


def test_a_rolling_shutter_pair_bends_the_flow_but_not_its_sampson_error():
    """Why the weighting lost at realism 2 is not the Sampson cue (docs/BENCH_TRACK.md, 2026-12-18, wr2): a static
    scene seen by a rolling-shutter pair (readout 0.5, the twist turning between the views) has its flow bent by
    1.3 px on average against the global-shutter pair, 3.3 px at the top and bottom rows, yet an F fitted to the
    bent flow absorbs the bend to first order (rotation bends it by a homography, translation along the epipolar
    lines): the Sampson error stays under 0.35 px and P~ at sigma 1.5 under 0.01, in every row band."""
    from dlrecon.probability.pixel import chi2_probability, flow_sampson_error

    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    uv = torch.from_numpy(np.stack([u.ravel(), v.ravel()], 1))
    rays = CAM.rays(uv)
    disps = torch.from_numpy(0.3 + 0.2 * np.sin(u.ravel() / 30.0) * np.cos(v.ravel() / 25.0))   # a smooth room
    T_i = torch.eye(4, dtype=torch.float64)
    T_j = se3.exp(2 * XI) @ T_i
    bent = _rs_observations(T_i, T_j, XI, XJ, rays, disps, 0.5, iters=6)
    bend = (bent - _rs_observations(T_i, T_j, XI, XJ, rays, disps, 0.0, iters=1)).norm(dim=-1).numpy()
    assert bend.mean() > 1.0 and bend.max() > 3.0
    flow = (bent - uv).numpy().reshape(H, W, 2).astype(np.float32)
    err = flow_sampson_error(flow, np.ones((H, W), np.float32), 4000, 0.5, 0)
    assert err.max() < 0.35
    p = chi2_probability(err, 1.5)
    assert max(float(p[band].mean()) for band in np.array_split(np.arange(H), 3)) < 0.01

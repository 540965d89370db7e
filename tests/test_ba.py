"""Dense BA on synthetic scenes with exact correspondences: Jacobians, convergence, the (1 - P) weighting."""

import pytest
import torch

from dlrecon.geometry import se3
from dlrecon.tracking import ba as ba_module
from dlrecon.tracking.ba import (
    Camera,
    DepthPrior,
    ScaleGauge,
    Schur,
    _solve_spd,
    bundle_adjust,
    motion_cost,
    motion_only,
    reproject,
)

CAM = Camera(200.0, 200.0, 79.5, 59.5)


def _scene(K=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    ys, xs = torch.meshgrid(torch.arange(15) * 8 + 3.5, torch.arange(20) * 8 + 3.5, indexing="ij")
    rays = CAM.rays(torch.stack([xs, ys], -1).reshape(-1, 2).double())
    c2w = [torch.eye(4, dtype=torch.float64)]
    for k in range(1, K):
        xi = torch.tensor([0.12 * k, 0.03 * k, 0.05 * k, 0.01 * k, 0.04 * k, -0.01 * k], dtype=torch.float64)
        c2w.append(se3.exp(xi))
    poses = se3.inverse(torch.stack(c2w))                       # world-to-camera
    disps = 1.0 / (2.0 + 3.0 * torch.rand(K, rays.shape[0], generator=g, dtype=torch.float64))
    pairs = [(i, j) for i in range(K) for j in range(K) if i != j and abs(i - j) <= 3]
    ii = torch.tensor([p[0] for p in pairs])
    jj = torch.tensor([p[1] for p in pairs])
    targets = reproject(poses, disps, rays, ii, jj, CAM, jacobians=False).uv
    return rays, poses, disps, ii, jj, targets


def _perturbed(poses, disps, seed=1, rot=0.02, depth=0.1):
    g = torch.Generator().manual_seed(seed)
    p = poses.clone()
    p[1:] = se3.exp(rot * torch.randn(len(poses) - 1, 6, generator=g, dtype=torch.float64)) @ poses[1:]
    d = disps * (1 + depth * torch.randn(disps.shape, generator=g, dtype=torch.float64))
    return p, d


def test_jacobians_match_finite_differences():
    rays, poses, disps, ii, jj, _ = _scene(K=3)
    rep = reproject(poses, disps, rays, ii, jj, CAM)
    eps = 1e-6
    for which, J in (("i", rep.Ji), ("j", rep.Jj)):
        for k in range(6):
            e = torch.zeros(6, dtype=torch.float64)
            e[k] = eps
            num = []
            for sign in (1, -1):
                moved = poses.clone()
                idx = int((ii if which == "i" else jj)[0])
                moved[idx] = se3.exp(sign * e) @ poses[idx]
                num.append(reproject(moved, disps, rays, ii[:1], jj[:1], CAM, jacobians=False).uv[0])
            torch.testing.assert_close((num[0] - num[1]) / (2 * eps), J[0, :, :, k], atol=1e-4, rtol=1e-5)
    d_plus, d_minus = disps.clone(), disps.clone()
    d_plus[ii[0]] += eps
    d_minus[ii[0]] -= eps
    num = (reproject(poses, d_plus, rays, ii[:1], jj[:1], CAM, False).uv
           - reproject(poses, d_minus, rays, ii[:1], jj[:1], CAM, False).uv)[0] / (2 * eps)
    torch.testing.assert_close(num, rep.Jd[0], atol=1e-4, rtol=1e-5)


def test_partial_jacobians_equal_the_full_ones():
    rays, poses, disps, ii, jj, _ = _scene(K=3)
    full = reproject(poses, disps, rays, ii, jj, CAM)
    target = reproject(poses, disps, rays, ii, jj, CAM, jacobians="target")
    depth = reproject(poses, disps, rays, ii, jj, CAM, jacobians="depth")
    assert torch.equal(target.Jj, full.Jj) and target.Ji is None and target.Jd is None
    assert torch.equal(depth.Jd, full.Jd) and depth.Ji is None and depth.Jj is None
    assert torch.equal(target.uv, full.uv) and torch.equal(depth.valid, full.valid)


def test_schur_layout_gives_every_edge_its_own_slot():
    ii = torch.tensor([0, 0, 1, 2, 2, 2])
    jj = torch.tensor([1, 2, 0, 0, 1, 3])
    lay = Schur.layout(ii, jj, 4)
    assert lay.slot_pose.shape == (4, 4)
    for e in range(6):
        assert int(lay.slot_pose[ii[e], lay.edge_slot[e]]) == int(jj[e])
    assert lay.slot_pose[:, 0].tolist() == [0, 1, 2, 3]


@pytest.mark.parametrize("backend", ["cpp", "torch"])
@pytest.mark.parametrize("with_prior", [False, True])
def test_converges_to_ground_truth_from_perturbed_start(with_prior, backend):
    rays, poses, disps, ii, jj, targets = _scene()
    init_p, init_d = _perturbed(poses, disps)
    fixed = torch.zeros(len(poses), dtype=torch.bool)
    fixed[0] = True
    weights = torch.ones(targets.shape[:2], dtype=torch.float64)
    if with_prior:  # metric depth fixes the scale: no gauge needed
        prior, gauge = DepthPrior(disps.clone(), torch.ones_like(disps), 10.0), None
    else:
        prior, gauge = None, ScaleGauge(1, float(poses[1, :3, 3].norm()))
    res = bundle_adjust(init_p, init_d, rays, CAM, ii, jj, targets, weights, fixed, iters=25, width=0.5,
                        prior=prior, gauge=gauge, backend=backend)
    assert res.log[0]["cost"] > 1.0
    assert (res.poses - poses).abs().max() < 1e-4
    assert (res.disps - disps).abs().max() < 1e-4
    assert all(e["cost"] <= prev["cost"] for prev, e in zip(res.log, res.log[1:]))
    assert res.poses.dtype == res.disps.dtype == torch.float64
    # the float32 per-pixel work against its float64 twin: the same steps to within float32 rounding
    twin = bundle_adjust(init_p, init_d, rays, CAM, ii, jj, targets, weights, fixed, iters=3, width=0.5,
                         prior=prior, gauge=gauge, work_dtype=torch.float64, backend=backend)
    low = bundle_adjust(init_p, init_d, rays, CAM, ii, jj, targets, weights, fixed, iters=3, width=0.5,
                        prior=prior, gauge=gauge, backend=backend)
    assert (twin.poses - init_p).abs().max() > 1e-3          # three steps move the poses ...
    assert (low.poses - twin.poses).abs().max() < 1e-5       # ... and the two precisions agree on them
    assert [e["cost"] for e in low.log] == pytest.approx([e["cost"] for e in twin.log], rel=1e-2, abs=1e-5)


def _awkward_state(dtype):
    """A perturbed scene with noisy targets, zero and random weights, a non-positive inverse depth and
    pixels behind the target camera (all the branches of the projection's validity test)."""
    rays, poses, disps, ii, jj, targets = _scene(K=5, seed=3)
    init_p, init_d = _perturbed(poses, disps, seed=4)
    g = torch.Generator().manual_seed(5)
    targets = targets + 0.7 * torch.randn(targets.shape, generator=g, dtype=torch.float64)
    weights = torch.rand(targets.shape[:2], generator=g, dtype=torch.float64)
    weights[:, ::7] = 0
    init_d[1, :5] = -0.2
    init_d[2, 10:20] = 50.0      # 2 cm from camera 2: behind its neighbours for the larger baselines
    return (rays.to(dtype), init_p, init_d.to(dtype), ii, jj, targets.to(dtype), weights.to(dtype))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_cpp_kernels_match_the_torch_twin(dtype):
    rays, poses, disps, ii, jj, targets, weights = _awkward_state(dtype)
    rep = reproject(poses, disps, rays, ii, jj, CAM, jacobians=False)
    assert not bool(rep.valid.all()) and bool(rep.valid.any())
    layout = Schur.layout(ii, jj, len(poses))
    native = ba_module.EXTENSION.load()
    tol = dict(rtol=1e-9, atol=1e-9) if dtype == torch.float64 else dict(rtol=2e-4, atol=2e-3)
    args = (poses, disps, rays, ii, jj, CAM, targets, weights, 0.5, None, None)
    cost_t, rmse_t, kept_t = ba_module._total_cost(*args)
    cost_c, rmse_c, kept_c = ba_module._total_cost(*args, native=native)
    assert cost_c == pytest.approx(cost_t, rel=tol["rtol"]) and rmse_c == pytest.approx(rmse_t, rel=tol["rtol"])
    lin_t = ba_module._linearize(kept_t, disps, rays, ii, CAM, targets, weights, 0.5, layout)
    lin_c = ba_module._linearize(kept_c, disps, rays, ii, CAM, targets, weights, 0.5, layout, native=native)
    for name, a, b in zip(["T_ji", "H_jj", "v_j", "C", "g", "Yp"], lin_t, lin_c):
        assert a.shape == b.shape and a.dtype == b.dtype, name
        scale = float(a.abs().max())
        torch.testing.assert_close(b / scale, a / scale, **tol, msg=name)
    # the twin's shortcut J_i = -J_j Ad(T_ji) against the J_i that reproject builds per pixel
    full = reproject(poses, disps, rays, ii, jj, CAM)
    w = weights * full.valid * ba_module.cauchy_weights(kept_t[1], 0.5)
    Ji = torch.where(full.valid[..., None, None], full.Ji, 0)
    Jd = torch.where(full.valid[..., None], full.Jd, 0)
    Ad = se3.adjoint(lin_t[0]).to(torch.float64)
    H_ii = (ba_module.flat(Ji * w[..., None, None]).transpose(1, 2) @ ba_module.flat(Ji)).to(torch.float64)
    torch.testing.assert_close(Ad.transpose(1, 2) @ lin_t[1] @ Ad, H_ii, rtol=1e-3 if dtype == torch.float32 else 1e-9,
                               atol=1e-2 if dtype == torch.float32 else 1e-7)
    y0 = torch.zeros(len(poses), rays.shape[0], 6, dtype=dtype).index_add_(0, ii, ba_module._rows_dot(Ji * w[..., None, None], Jd))
    scale = float(y0.abs().max())
    torch.testing.assert_close(lin_c[5][..., :6] / scale, y0 / scale, **tol)


def test_cpp_and_torch_backends_take_the_same_steps():
    rays, poses, disps, ii, jj, targets, weights = _awkward_state(torch.float64)
    fixed = torch.zeros(len(poses), dtype=torch.bool)
    fixed[0] = True
    gauge = ScaleGauge(1, float(poses[1, :3, 3].norm()))
    runs = [bundle_adjust(poses, disps, rays, CAM, ii, jj, targets, weights, fixed, iters=4, gauge=gauge,
                          work_dtype=torch.float64, backend=b) for b in ("torch", "cpp")]
    assert (runs[0].poses - poses).abs().max() > 1e-3
    assert (runs[0].poses - runs[1].poses).abs().max() < 1e-9
    assert (runs[0].disps - runs[1].disps).abs().max() < 1e-8
    with pytest.raises(ValueError, match="backend"):
        bundle_adjust(poses, disps, rays, CAM, ii, jj, targets, weights, fixed, backend="cuda")


def test_a_short_first_baseline_is_undone_when_the_longest_baseline_holds_the_scale():
    from dlrecon.eval.trajectory import ate
    from dlrecon.tracking.tracker import longest_baseline_gauge

    rays, poses, disps, ii, jj, targets = _scene(K=8)
    c2w = se3.inverse(poses)
    c2w[1, :3, 3] *= 0.3            # keyframe 1 at 0.3 of its distance from keyframe 0: a start in a crowd
    init = se3.inverse(c2w)
    fixed = torch.zeros(len(poses), dtype=torch.bool)
    fixed[0] = True
    weights = torch.ones(targets.shape[:2], dtype=torch.float64)
    gauge = longest_baseline_gauge(init)
    assert gauge.index == 7
    errors = {}
    for name, g in [("longest", gauge), ("first", ScaleGauge(1, float(init[1, :3, 3].norm())))]:
        res = bundle_adjust(init, disps.clone(), rays, CAM, ii, jj, targets, weights, fixed, iters=6, width=0.5, gauge=g)
        errors[name] = ate(se3.inverse(poses).numpy(), se3.inverse(res.poses).numpy(), "sim3")["rmse"]
    assert errors["longest"] < 1e-6
    assert errors["first"] > 1e-3   # holding the wrong first baseline, the rest has to be rescaled around it


def _planted(P_region: float):
    """Keyframe 0..K: a block of pixels of every keyframe moves with its own rigid motion between views."""
    rays, poses, disps, ii, jj, targets = _scene(K=4, seed=2)
    region = torch.zeros(rays.shape[0], dtype=torch.bool)
    region[: int(0.4 * len(region))] = True   # the top 40% of the grid: a big moving object
    # the object's points are seen through a camera that is off by a small extra motion per unit of frame gap
    shift = se3.exp(torch.tensor([0.01, 0.004, 0.0, 0.0, 0.002, 0.0], dtype=torch.float64))
    moved = []
    for e in range(len(ii)):
        gap = int(jj[e] - ii[e])
        P = poses.clone()
        P[jj[e]] = torch.linalg.matrix_power(shift, abs(gap)) @ poses[jj[e]] if gap > 0 else \
            se3.inverse(torch.linalg.matrix_power(shift, abs(gap))) @ poses[jj[e]]
        moved.append(reproject(P, disps, rays, ii[e:e + 1], jj[e:e + 1], CAM, False).uv[0])
    moved = torch.stack(moved)
    targets = torch.where(region[None, :, None], moved, targets)
    prob = torch.where(region, P_region, 0.0).double()
    weights = (1 - prob)[None].expand(len(ii), -1).clone()
    fixed = torch.zeros(len(poses), dtype=torch.bool)
    fixed[0] = True
    init_p, init_d = _perturbed(poses, disps, seed=3, rot=0.01)
    res = bundle_adjust(init_p, init_d, rays, CAM, ii, jj, targets, weights, fixed, iters=15, width=0.5,
                        gauge=ScaleGauge(1, float(poses[1, :3, 3].norm())))
    return float((se3.log(res.poses @ se3.inverse(poses))).abs().max())


def test_a_moving_region_biases_the_poses_unless_its_probability_is_one():
    biased = _planted(0.0)
    clean = _planted(1.0)
    assert clean < 1e-4
    assert biased > 1e-3, biased


def test_motion_only_recovers_a_pose():
    rays, poses, disps, ii, jj, _ = _scene(K=3)
    target = reproject(poses, disps, rays, torch.tensor([0]), torch.tensor([2]), CAM, False).uv
    init = se3.exp(torch.tensor([0.05, -0.02, 0.03, 0.02, -0.01, 0.01], dtype=torch.float64)) @ poses[2]
    T, rmse = motion_only(poses[:1], disps[:1], rays, CAM, target, torch.ones(1, rays.shape[0], dtype=torch.float64),
                          init, iters=20)
    assert (T - poses[2]).abs().max() < 1e-6 and rmse < 1e-4


def test_failed_cholesky_is_reported_and_an_unconstrained_pose_raises_damping_not_nan():
    A = torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=torch.float64)  # indefinite
    assert _solve_spd(A, torch.ones(2, dtype=torch.float64)) is None
    rays, poses, disps, ii, jj, targets = _scene(K=3)
    weights = torch.ones(targets.shape[:2], dtype=torch.float64)
    weights[(ii == 2) | (jj == 2)] = 0  # nothing constrains keyframe 2
    fixed = torch.tensor([True, False, False])
    res = bundle_adjust(poses, disps * 1.05, rays, CAM, ii, jj, targets, weights, fixed, iters=5,
                        gauge=ScaleGauge(1, float(poses[1, :3, 3].norm())))
    assert torch.isfinite(res.poses).all() and torch.isfinite(res.disps).all()
    assert res.log[0]["accepted"]


@pytest.mark.parametrize("backend", ["cpp", "torch"])
def test_rigid_residual_sees_motion_along_the_epipolar_line(backend):
    import numpy as np

    from dlrecon.geometry.epipolar import sampson_error
    from dlrecon.tracking.ba import rigid_residual
    rays, poses, disps, ii, jj, _ = _scene(K=3)
    P = rays.shape[0]
    mover = torch.zeros(P, dtype=torch.bool)
    mover[100:160] = True
    # keyframe 2's mover pixels land where points at other depths on their rays would: on the epipolar
    # lines of both edges, but a different depth for each edge
    src = torch.tensor([2, 2])
    dst = torch.tensor([1, 0])
    exact = reproject(poses, disps, rays, src, dst, CAM, False).uv
    d_to_1 = disps.clone()
    d_to_1[2, mover] *= 1.6
    d_to_0 = disps.clone()
    d_to_0[2, mover] *= 0.6
    targets = exact.clone()
    targets[0, mover] = reproject(poses, d_to_1, rays, src[:1], dst[:1], CAM, False).uv[0, mover]
    targets[1, mover] = reproject(poses, d_to_0, rays, src[1:], dst[1:], CAM, False).uv[0, mover]
    # the Sampson error of edge 2 -> 1 under the true fundamental matrix stays ~0 on the mover
    T = (poses[1] @ se3.inverse(poses[2])).numpy()
    K = np.array([[CAM.fx, 0, CAM.cx], [0, CAM.fy, CAM.cy], [0, 0, 1.0]])
    t = T[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(K).T @ tx @ T[:3, :3] @ np.linalg.inv(K)
    uv = (rays[:, :2] * torch.tensor([CAM.fx, CAM.fy]) + torch.tensor([CAM.cx, CAM.cy])).numpy()
    samp = sampson_error(F, uv, targets[0].numpy())
    assert samp[mover.numpy()].max() < 1e-6
    # the BA would give the mover one depth (here the one that explains edge 2 -> 1 exactly): edge 2 -> 0 disagrees
    conf = torch.ones(2, P, dtype=torch.float64)
    err, use = rigid_residual(poses, d_to_1, rays, CAM, 2, [1, 0], targets, conf, backend=backend)
    assert err.shape == (2, P) and bool(use.all())
    res = err.amax(0)
    assert float(res[~mover].max()) < 1e-9
    assert float(res[mover].min()) > 1.0
    # the depth was re-fitted to both edges: neither explains the mover exactly any more
    assert float(err[0, mover].min()) > 0.1 and float(err[1, mover].min()) > 0.1
    # an edge below the confidence threshold does not count (and does not pull the depth)
    conf[1, mover] = 0.1
    err, use = rigid_residual(poses, d_to_1, rays, CAM, 2, [1, 0], targets, conf, backend=backend)
    assert not bool(use[1, mover].any()) and float(err[:, mover].max()) < 1e-6
    err, use = rigid_residual(poses, disps, rays, CAM, 2, [], targets, conf, backend=backend)
    assert err.shape == (0, P)


def test_rigid_residual_consensus_depth_spares_a_static_pixel_with_one_bad_edge_and_still_sees_a_mover():
    from dlrecon.probability.pixel import rigid_error
    from dlrecon.tracking.ba import rigid_residual
    rays, poses, disps, _, _, _ = _scene(K=5)
    P = rays.shape[0]
    others = [0, 1, 3, 4]
    src, dst = torch.full((4,), 2), torch.tensor(others)
    targets = reproject(poses, disps, rays, src, dst, CAM, False).uv.clone()
    bad = torch.zeros(P, dtype=torch.bool)
    bad[40:80] = True
    mover = torch.zeros(P, dtype=torch.bool)
    mover[200:240] = True
    # static pixels whose flow on edge 2 -> 4 matched another surface (an occlusion): along the epipolar line,
    # as a point at 2.5x the inverse depth would land
    other = disps.clone()
    other[2] *= 2.5
    targets[3, bad] = reproject(poses, other, rays, src[3:], dst[3:], CAM, False).uv[0, bad]
    # a mover whose flow strays 3 px a different way on each edge: no single depth explains two of them
    targets[:, mover] += torch.tensor([[3.0, 0.0], [0.0, 3.0], [-3.0, 0.0], [0.0, -3.0]], dtype=torch.float64)[:, None]
    conf = torch.ones(4, P, dtype=torch.float64)
    clean = ~(bad | mover)
    out = {}
    for consensus in (False, True):
        err, use = rigid_residual(poses, disps, rays, CAM, 2, others, targets, conf, backend="torch", consensus=consensus)
        out[consensus] = torch.from_numpy(rigid_error(err.numpy(), use.numpy(), 1.0, 1.0))
    # least squares over all four edges: the bad edge pulls the depth off the three good ones (> 5 px on two)
    assert float(out[False][bad].min()) > 5.0
    # the depth fitted to one good edge alone explains all three good edges exactly
    assert float(out[True][bad].max()) < 1e-6
    assert float(out[True][clean].max()) < 1e-6 and float(out[False][clean].max()) < 1e-6
    assert float(out[True][mover].min()) > 2.5
    # without consensus, the same as before (and the C++ kernel)
    err, use = rigid_residual(poses, disps, rays, CAM, 2, others, targets, conf, backend="cpp")
    torch.testing.assert_close(torch.from_numpy(rigid_error(err.numpy(), use.numpy(), 1.0, 1.0)), out[False],
                               rtol=1e-9, atol=1e-9)


def test_rigid_residual_kernel_matches_the_torch_code():
    from dlrecon.tracking.ba import rigid_residual
    rays, poses, disps, ii, jj, targets, weights = _awkward_state(torch.float64)
    others = [0, 1, 3]
    tg = targets[(ii == 2) & torch.isin(jj, torch.tensor(others))]
    conf = weights[(ii == 2) & torch.isin(jj, torch.tensor(others))]
    runs = [rigid_residual(poses, disps, rays, CAM, 2, others, tg, conf, backend=b) for b in ("torch", "cpp")]
    assert bool(runs[0][1].any()) and not bool(runs[0][1].all())
    assert torch.equal(runs[0][1], runs[1][1])
    torch.testing.assert_close(runs[1][0], runs[0][0], rtol=1e-9, atol=1e-9)


def test_motion_cost_is_zero_at_the_true_pose_and_sums_its_sources():
    rays, poses, disps, _, _, _ = _scene(K=4)
    src = torch.tensor([0, 1, 2])
    targets = reproject(poses, disps, rays, src, torch.full((3,), 3), CAM, False).uv
    w = torch.ones(3, rays.shape[0], dtype=torch.float64)
    assert motion_cost(poses[src], disps[src], rays, CAM, targets, w, poses[3], 0.5) < 1e-12
    off = se3.exp(torch.tensor([0.01, 0, 0, 0, 0, 0], dtype=torch.float64)) @ poses[3]
    each = [motion_cost(poses[s:s + 1], disps[s:s + 1], rays, CAM, targets[n:n + 1], w[n:n + 1], off, 0.5)
            for n, s in enumerate(src.tolist())]
    total = motion_cost(poses[src], disps[src], rays, CAM, targets, w, off, 0.5)
    assert min(each) > 0 and total == pytest.approx(sum(each), rel=1e-9)
    # the cost is the Cauchy cost of the residuals: one source, hand-computed
    r = targets[0] - reproject(torch.stack([poses[0], off]), torch.stack([disps[0], disps[0]]), rays,
                               torch.tensor([0]), torch.tensor([1]), CAM, False).uv[0]
    hand = (0.5 * 0.25 * torch.log1p((r * r).sum(-1) / 0.25)).sum()
    assert each[0] == pytest.approx(float(hand), rel=1e-9)


@pytest.mark.parametrize("backend", ["cpp", "torch"])
def test_motion_problem_normal_equations_match_the_dense_ba_jacobians(backend):
    """The motion-only fit works on world points: its H and b equal those built from `reproject`'s
    target Jacobians (the BA's own, checked against finite differences above), Cauchy weights included;
    its cost is the sum of Cauchy costs of the same residuals (C++ kernels and numpy twin alike)."""
    from dlrecon.tracking.ba import MotionProblem, cauchy_weights
    rays, poses, disps, _, _, _ = _scene(K=4)
    src = torch.tensor([0, 1, 2])
    targets = reproject(poses, disps, rays, src, torch.full((3,), 3), CAM, False).uv
    g = torch.Generator().manual_seed(3)
    targets = targets + 0.7 * torch.randn(targets.shape, generator=g, dtype=torch.float64)
    w = torch.rand(3, rays.shape[0], generator=g, dtype=torch.float64)
    w[0, :50] = 0.0   # dropped points change nothing
    off = se3.exp(torch.tensor([0.02, -0.01, 0.01, 0.005, 0.0, -0.01], dtype=torch.float64)) @ poses[3]
    problem = MotionProblem(poses[src], disps[src], rays, CAM, targets, w, backend=backend)
    assert (problem.native is not None) == (backend == "cpp")
    H, b = problem.normal_equations(off, 0.5)
    cost, rmse = problem.cost(off.numpy(), 0.5)
    both = torch.cat([poses[src], off[None]])
    rep = reproject(both, disps[src], rays, torch.arange(3), torch.full((3,), 3), CAM, jacobians="target")
    r = targets - rep.uv
    wc = w * cauchy_weights(r, 0.5)
    J = rep.Jj.reshape(-1, 6)
    wr = wc.reshape(-1).repeat_interleave(2)
    torch.testing.assert_close(torch.from_numpy(H), (J * wr[:, None]).T @ J, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(torch.from_numpy(b), (J * wr[:, None]).T @ r.reshape(-1), rtol=1e-9, atol=1e-9)
    s2 = (r * r).sum(-1)
    assert cost == pytest.approx(float((w * 0.5 * 0.25 * torch.log1p(s2 / 0.25)).sum()), rel=1e-10)
    assert rmse == pytest.approx(float(((w * s2).sum() / w.sum()).sqrt()), rel=1e-10)
    # and its one-twist exp is the torch module's
    from dlrecon.tracking.ba import _exp_single
    for xi in ([0.1, -0.2, 0.3, 0.4, -0.5, 0.6], [0.1, 0.0, 0.0, 1e-5, 0.0, -2e-5]):
        xi = torch.tensor(xi, dtype=torch.float64)
        torch.testing.assert_close(torch.from_numpy(_exp_single(xi.numpy())), se3.exp(xi), rtol=0, atol=1e-14)


def test_auto_backend_falls_back_to_the_twin_without_a_compiler(monkeypatch):
    import warnings
    rays, poses, disps, ii, jj, targets, weights = _awkward_state(torch.float64)
    fixed = torch.zeros(len(poses), dtype=torch.bool)
    fixed[0] = True
    gauge = ScaleGauge(1, float(poses[1, :3, 3].norm()))
    twin = bundle_adjust(poses, disps, rays, CAM, ii, jj, targets, weights, fixed, iters=2, gauge=gauge, backend="torch")
    monkeypatch.setattr(ba_module.EXTENSION, "_module", None)
    monkeypatch.setattr(ba_module.EXTENSION, "_failed", "no compiler (simulated)")
    monkeypatch.setattr(ba_module.EXTENSION, "_warned", False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        auto = bundle_adjust(poses, disps, rays, CAM, ii, jj, targets, weights, fixed, iters=2, gauge=gauge)
    assert any("falling back" in str(w.message) for w in caught)
    assert torch.equal(auto.poses, twin.poses) and torch.equal(auto.disps, twin.disps)
    with pytest.raises(RuntimeError, match="no compiler"):
        bundle_adjust(poses, disps, rays, CAM, ii, jj, targets, weights, fixed, iters=2, gauge=gauge, backend="cpp")


def test_schur_solve_equals_the_dense_solve_of_the_damped_normal_equations():
    rays, poses, disps, ii, jj, targets = _scene(K=4)
    poses, disps = _perturbed(poses, disps)
    weights = torch.ones(targets.shape[:2], dtype=torch.float64)
    K, P = disps.shape
    layout = Schur.layout(ii, jj, K)
    _, _, kept = ba_module._total_cost(poses, disps, rays, ii, jj, CAM, targets, weights, 0.5, None, None)
    T_ji, Hjj, vj, C, g, Yp = ba_module._linearize(kept, disps, rays, ii, CAM, targets, weights, 0.5, layout)
    B, v = ba_module.pose_system(T_ji, Hjj, vj, ii, jj, K, torch.float64)
    free, lam = torch.tensor([1, 2, 3]), 0.1
    xi, delta = ba_module.schur_solve(B, v, C, g, Yp, layout, free, lam, torch.float64)
    # the coupling E [6K, KP] written out from its slots, then the whole damped system solved at once
    S = layout.slot_pose.shape[1]
    E = torch.zeros(K * 6, K * P, dtype=torch.float64)
    for k in range(K):
        for s in range(S):
            m = int(layout.slot_pose[k, s])
            if m < K:
                E[m * 6:m * 6 + 6, k * P:(k + 1) * P] += Yp[k, :, s * 6:s * 6 + 6].T
    Bf = B.permute(0, 2, 1, 3).reshape(K * 6, K * 6)
    Bf = Bf + torch.diag(lam * torch.diagonal(Bf) + 1e-9)
    Cf = torch.diag((C * (1 + lam) + 1e-9).reshape(-1))
    A = torch.cat([torch.cat([Bf, E], 1), torch.cat([E.T, Cf], 1)], 0)
    rhs = torch.cat([v.reshape(-1), g.reshape(-1)])
    keep = torch.cat([torch.arange(6, 6 * K), torch.arange(6 * K, 6 * K + K * P)])   # pose 0 held
    sol = torch.linalg.solve(A[keep][:, keep], rhs[keep])
    torch.testing.assert_close(xi[1:K].reshape(-1), sol[:6 * (K - 1)], rtol=1e-7, atol=1e-9)
    torch.testing.assert_close(delta.reshape(-1), sol[6 * (K - 1):], rtol=1e-7, atol=1e-9)
    assert torch.equal(xi[0], torch.zeros(6, dtype=torch.float64)) and torch.equal(xi[K], xi[0])


def test_lm_attempts_raise_the_damping_on_failures_and_lower_it_on_the_accepted_step():
    tries = iter([None, "up", "down"])
    costs = {"up": 12.0, "down": 7.0}
    step = ba_module.lm_attempts(10.0, 1.0, lambda lam: next(tries), lambda s: (costs[s], s), max_attempts=6)
    # 1 -> x10 (no solve) -> x4 (cost rose) -> accepted: / 3
    assert step.accepted and step.candidate == "down" and step.gain == 3.0 and step.lam == pytest.approx(40 / 3)
    assert not step.stalled(7.0, 0.1) and step.stalled(7.0, 0.5)
    worse = ba_module.lm_attempts(10.0, 1e-3, lambda lam: "s", lambda s: (11.0, s), max_attempts=3)
    assert not worse.accepted and worse.lam == pytest.approx(1e-3 * 4 ** 3) and worse.stalled(10.0, 0.0)
    for finite_only, accepted in ((False, True), (True, False)):
        inf = ba_module.lm_attempts(10.0, 1.0, lambda lam: "s", lambda s: (float("-inf"), s), 1, finite_only)
        assert inf.accepted == accepted
    assert ba_module.lm_attempts(1.0, 1e-8, lambda lam: "s", lambda s: (0.5, s), 1).lam == 1e-7   # damping floor

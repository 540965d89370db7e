"""Map stage maths against hand-computed values, and the map container's optimizer bookkeeping."""

import math

import numpy as np
import pytest
import torch

from dlrecon.config import Config, apply_overrides
from dlrecon.gaussians import backend as gbackend
from dlrecon.gaussians.losses import iso_loss, mapping_loss, mapping_loss_torch, ssim_map
from dlrecon.gaussians.model import GaussianMap
from dlrecon.gaussians.projection import project_gaussians
from dlrecon.geometry.camera import Intrinsics
from dlrecon.mapping.keyframes import Keyframe, MapInputs, camera_for
from dlrecon.mapping.mapper import Mapper
from dlrecon.mapping.seeding import seed_gaussians, seed_mask
from dlrecon.probability.object_level import (
    DynamicObjectSet,
    bayes_fuse,
    object_probabilities,
    power_scale,
    recency_weights,
)

LRS = {"means": 0.01, "log_scales": 0.01, "quats": 0.01, "opacity_logits": 0.01, "colors": 0.01}


def test_bayes_fusion_hand_values():
    # P' = 0.8, P = 0.6: 0.48 / (0.48 + 0.2 * 0.4) = 0.857142...
    assert bayes_fuse(np.float64(0.8), np.float64(0.6)) == pytest.approx(0.48 / 0.56)
    assert float(bayes_fuse(torch.tensor(0.3), torch.tensor(0.5))) == pytest.approx(0.3, rel=1e-5)  # P = 0.5 is neutral
    # 0/0 guarded: both 0 and 1 clamp to EPS / 1-EPS and give 0.5
    assert float(bayes_fuse(np.float64(0.0), np.float64(1.0))) == pytest.approx(0.5)
    assert np.isfinite(bayes_fuse(np.zeros(3), np.zeros(3))).all()


def test_power_scaling_hand_values():
    assert float(power_scale(torch.tensor(0.25), 0.5)) == pytest.approx(0.5)
    assert power_scale(np.array([0.0, 0.04, 1.0, 1.3]), 0.5).tolist() == pytest.approx([0.0, 0.2, 1.0, 1.0])


def test_recency_weights_and_object_probability():
    created = torch.tensor([5, 3, 5, 0], dtype=torch.int32)
    w = recency_weights(created, 5, 0.3)
    assert w.tolist() == pytest.approx([1.0, math.exp(-0.6), 1.0, math.exp(-1.5)], rel=1e-6)
    prob = torch.tensor([0.9, 0.1, 0.5, 0.2])
    label = torch.tensor([7, 7, 0, 2], dtype=torch.int32)
    p = object_probabilities(prob, label, created, 5, 0.3)
    w1 = math.exp(-0.6)
    assert set(p) == {7, 2}  # label 0 is no object
    assert p[7] == pytest.approx((0.9 + w1 * 0.1) / (1 + w1))
    assert p[2] == pytest.approx(0.2)


def test_confirmation_needs_consecutive_keyframes():
    s = DynamicObjectSet(tau_prune=0.8, confirm=3)
    assert s.update(0, {4: 0.9, 5: 0.9}) == []
    assert s.update(1, {4: 0.9, 5: 0.7}) == []  # 5's streak breaks
    assert s.update(2, {4: 0.85, 5: 0.9}) == [4]
    assert s.update(3, {4: 0.95, 5: 0.9}) == []  # 4 is confirmed once only
    assert s.update(4, {5: 0.81}) == [5]
    assert s.confirmed == {4: 2, 5: 4} and 4 in s and 6 not in s


def _map_with_ids(n=12):
    g = torch.Generator().manual_seed(0)
    gmap = GaussianMap(LRS)
    gmap.add(means=torch.randn(n, 3, generator=g), log_scales=torch.full((n, 3), -2.0),
             quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1), opacity_logits=torch.zeros(n),
             colors=torch.rand(n, 3, generator=g), prob=torch.linspace(0, 1, n), label=torch.arange(n) % 3,
             created_kf=torch.arange(n))  # created_kf doubles as a Gaussian's identity here
    return gmap


def _step(gmap):
    """One Adam step whose gradient row i is a function of Gaussian i's identity only."""
    ident = gmap.attrs["created_kf"].float()
    gmap.optimizer.zero_grad()
    loss = sum((p * (ident + 1).reshape(-1, *[1] * (p.dim() - 1))).sum() for p in gmap.params.values())
    loss.backward()
    gmap.optimizer.step()


def _check_aligned(gmap):
    ident = gmap.attrs["created_kf"].float()
    for group in gmap.optimizer.param_groups:
        p = group["params"][0]
        assert p is gmap.params[group["name"]]
        st = gmap.optimizer.state[p]
        assert st["exp_avg"].shape == p.shape and st["exp_avg_sq"].shape == p.shape
        for a in gmap.attrs.values():
            assert a.shape[0] == p.shape[0]
        rows = st["exp_avg"].reshape(p.shape[0], -1)
        # after two steps with gradient (id+1): exp_avg = (1 - 0.9^2) (id + 1) for every original row
        expected = (1 - 0.9**2) * (ident + 1)
        orig = rows.abs().sum(1) > 0
        torch.testing.assert_close(rows[orig], expected[orig, None].expand_as(rows[orig]))


def test_optimizer_state_follows_gaussians():
    gmap = _map_with_ids()
    _step(gmap)
    _step(gmap)
    _check_aligned(gmap)
    mean_before = {int(i): gmap.params["means"][r].detach().clone() for r, i in enumerate(gmap.attrs["created_kf"])}
    assert gmap.remove(gmap.attrs["created_kf"] % 4 == 1) == 3
    assert sorted(gmap.attrs["created_kf"].tolist()) == [0, 2, 3, 4, 6, 7, 8, 10, 11]
    _check_aligned(gmap)
    for r, i in enumerate(gmap.attrs["created_kf"].tolist()):
        torch.testing.assert_close(gmap.params["means"][r].detach(), mean_before[i])
    # clones inherit moments (still "their" Gaussian's rows)
    assert gmap.clone(gmap.attrs["created_kf"] == 6) == 1
    assert gmap.attrs["created_kf"].tolist().count(6) == 2
    _check_aligned(gmap)
    # split children start with zero moments; the parent is gone
    n = len(gmap)
    parent = gmap.params["log_scales"][gmap.attrs["created_kf"] == 3].detach().clone()
    assert gmap.split(gmap.attrs["created_kf"] == 3, n=2) == 1
    assert len(gmap) == n + 1 and 3 in gmap.attrs["created_kf"].tolist()
    kids = torch.nonzero(gmap.attrs["created_kf"] == 3).squeeze(1)
    st = gmap.optimizer.state[gmap.params["means"]]
    assert torch.all(st["exp_avg"][kids] == 0)
    assert torch.allclose(gmap.params["log_scales"][kids].detach(), (parent - math.log(1.6)).expand(2, 3))
    _check_aligned(gmap)
    _step(gmap)  # the optimizer still runs on the rebuilt tensors
    assert len(gmap.arrays()["means"]) == len(gmap)


def test_adam_equals_torch_optim_adam_step_for_step():
    from dlrecon.gaussians.optim import Adam

    g = torch.Generator().manual_seed(1)
    start = [torch.randn(20, 3, generator=g), torch.randn(20, generator=g)]
    ours = [t.clone().requires_grad_() for t in start]
    ref = [t.clone().requires_grad_() for t in start]
    groups = lambda ps: [{"params": [ps[0]], "lr": 0.01, "name": "a"}, {"params": [ps[1]], "lr": 0.3, "name": "b"}]  # noqa: E731
    opt, opt_ref = Adam(groups(ours), eps=1e-15), torch.optim.Adam(groups(ref), eps=1e-15)
    for it in range(12):
        for ps, o in ((ours, opt), (ref, opt_ref)):
            o.zero_grad(set_to_none=True)
            loss = (ps[0] ** 3).sum() + (torch.sin(ps[1]) * (it + 1)).sum()
            if it == 5:  # a step where one group has no gradient leaves it and its state untouched
                loss = (ps[0] ** 3).sum()
            loss.backward()
            o.step()
    for a, b in zip(ours, ref):
        torch.testing.assert_close(a.detach(), b.detach(), rtol=0, atol=1e-6)
        torch.testing.assert_close(opt.state[a]["exp_avg_sq"], opt_ref.state[b]["exp_avg_sq"], rtol=1e-6, atol=0)
    assert opt.state[ours[1]]["step"] == 11 and opt.state[ours[0]]["step"] == 12
    with pytest.raises(ValueError, match="learning rate"):
        Adam([{"params": [ours[0]]}])


def test_add_checks_shapes():
    gmap = GaussianMap(LRS)
    with pytest.raises(ValueError, match="colors"):
        gmap.add(means=torch.zeros(2, 3), log_scales=torch.zeros(2, 3), quats=torch.zeros(2, 4),
                 opacity_logits=torch.zeros(2), colors=torch.zeros(3, 3), prob=torch.zeros(2),
                 label=torch.zeros(2), created_kf=torch.zeros(2))


def test_ssim_matches_pytorch_msssim_inside():
    from pytorch_msssim import ssim

    g = torch.Generator().manual_seed(0)
    a = torch.rand(40, 50, 3, generator=g)
    b = (a + 0.1 * torch.randn(40, 50, 3, generator=g)).clamp(0, 1)
    ours = ssim_map(a, b)[5:-5, 5:-5].mean()
    ref = ssim(a.permute(2, 0, 1)[None], b.permute(2, 0, 1)[None], data_range=1.0)
    assert float(ours) == pytest.approx(float(ref), abs=1e-5)
    assert torch.allclose(ssim_map(a, a), torch.ones(40, 50), atol=1e-5)


def test_loss_weighting_and_iso():
    c = torch.zeros(4, 4, 3)
    t = torch.full((4, 4, 3), 0.5)
    depth, tdepth = torch.ones(4, 4), torch.full((4, 4), 3.0)
    tdepth[0] = 0  # no measurement: no depth term
    w = torch.ones(4, 4)
    full = mapping_loss(c, depth, t, tdepth, w, 0.5, 0.0)
    assert float(full) == pytest.approx(0.5 * 0.5 + 0.5 * 2.0 * 12 / 16)
    w[:2] = 0  # (1 - P) = 0 on dynamic pixels removes them
    assert float(mapping_loss(c, depth, t, tdepth, w, 0.5, 0.0)) == pytest.approx((0.25 * 8 + 1.0 * 8) / 16)
    ls = torch.log(torch.tensor([[1.0, 2.0, 3.0], [2.0, 2.0, 2.0]]))
    assert float(iso_loss(ls)) == pytest.approx((1 + 0 + 1) / 2)


def _loss_inputs(h, w, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    c = torch.rand(h, w, 3, generator=g, dtype=dtype)
    t = (c + 0.1 * torch.randn(h, w, 3, generator=g, dtype=dtype)).clamp(0, 1)
    depth = torch.rand(h, w, generator=g, dtype=dtype) + 1
    tdepth = torch.rand(h, w, generator=g, dtype=dtype) + 1
    tdepth[torch.rand(h, w, generator=g) < 0.2] = 0  # no measurement there
    return c.requires_grad_(), depth.requires_grad_(), t, tdepth, torch.rand(h, w, generator=g, dtype=dtype)


@pytest.mark.parametrize("size", [(120, 160), (7, 9), (12, 11), (30, 23)])  # under and around the 11-tap window
@pytest.mark.parametrize("with_depth", [True, False])
@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 2e-6)])
def test_cpp_loss_matches_twin_value_and_gradient(size, with_depth, dtype, tol):
    c, depth, t, tdepth, w = _loss_inputs(*size, dtype)
    results = []
    for backend in ("cpp", "torch"):
        c.grad = depth.grad = None
        loss = mapping_loss(c, depth, t, tdepth if with_depth else None, w, 0.5, 0.2, backend=backend)
        (2.5 * loss).backward()  # the upstream gradient scales the kernel's stored one
        g_depth = depth.grad if depth.grad is not None else torch.zeros_like(depth)
        results.append((loss.detach(), c.grad.clone(), g_depth.clone()))
    (l_cpp, gc_cpp, gd_cpp), (l_ref, gc_ref, gd_ref) = results
    torch.testing.assert_close(l_cpp, l_ref, rtol=tol, atol=tol)
    torch.testing.assert_close(gc_cpp, gc_ref, rtol=0, atol=tol * float(gc_ref.abs().max()))
    torch.testing.assert_close(gd_cpp, gd_ref, rtol=0, atol=tol * max(float(gd_ref.abs().max()), 1e-30))
    assert float(gc_ref.abs().max()) > 0 and (not with_depth or float(gd_ref.abs().max()) > 0)


def test_cpp_loss_gradient_against_finite_differences():
    c, depth, t, tdepth, w = _loss_inputs(9, 13, torch.float64, seed=3)
    f = lambda a, d: mapping_loss(a, d, t, tdepth, w, 0.5, 0.2, backend="cpp")  # noqa: E731
    assert torch.autograd.gradcheck(f, (c, depth), eps=1e-7, atol=1e-7)


def test_cpp_loss_refuses_what_it_cannot_differentiate_and_auto_falls_back(monkeypatch):
    c, depth, t, tdepth, w = _loss_inputs(8, 8, torch.float32)
    with pytest.raises(ValueError, match="C\\+\\+ loss"):
        mapping_loss(c, depth, t.requires_grad_(), tdepth, w, 0.5, 0.2, backend="cpp")
    with pytest.raises(ValueError, match="backend"):
        mapping_loss(c, depth, t, tdepth, w, 0.5, 0.2, backend="cuda")
    ref = mapping_loss_torch(c, depth, t, tdepth, w, 0.5, 0.2)
    auto = mapping_loss(c, depth, t, tdepth, w, 0.5, 0.2)  # a target with a gradient: the twin
    assert float(auto.detach()) == pytest.approx(float(ref.detach()), rel=1e-5)
    monkeypatch.setattr(gbackend.EXTENSION, "_module", None)
    monkeypatch.setattr(gbackend.EXTENSION, "_failed", "no compiler (simulated)")
    monkeypatch.setattr(gbackend.EXTENSION, "_warned", False)
    t = t.detach()
    with pytest.warns(RuntimeWarning, match="twin"):
        out = mapping_loss(c, depth, t, tdepth, w, 0.5, 0.2)
    assert float(out.detach()) == pytest.approx(float(mapping_loss_torch(c, depth, t, tdepth, w, 0.5, 0.2).detach()))


def test_seeds_project_back_to_their_pixels():
    intr = Intrinsics(50.0, 52.0, 19.5, 14.5, 40, 30)
    c2w = np.eye(4)
    c2w[:3, :3] = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    c2w[:3, 3] = [0.3, -0.2, 1.0]
    depth = torch.full((30, 40), 2.0)
    depth[:, :5] = 0
    label = torch.zeros(30, 40, dtype=torch.int64)
    label[10:20, 10:20] = 4
    kf = Keyframe(3, 9, c2w, torch.rand(30, 40, 3), depth, torch.full((30, 40), 0.25), label,
                  np.zeros((30, 40), np.float32), np.zeros((30, 40), np.int64))
    mask = seed_mask(kf, None, None, 2, 0.5, 0.9, {4})
    assert not mask[:, :5].any() and not mask[10:20, 10:20].any() and mask.sum() > 100
    new = seed_gaussians(kf, intr, mask, 2, 0.5)
    proj = project_gaussians(new["means"], new["log_scales"], new["quats"], new["opacity_logits"], camera_for(c2w, intr))
    v, u = torch.nonzero(mask, as_tuple=True)
    torch.testing.assert_close(proj.means2d, torch.stack([u, v], 1).float() + 0.5, atol=1e-3, rtol=0)
    torch.testing.assert_close(proj.depths, torch.full_like(proj.depths, 2.0))
    assert torch.allclose(torch.exp(new["log_scales"]), torch.full_like(new["log_scales"], 2.0 * 2 / 51.0))
    assert (new["created_kf"] == 3).all() and (new["prob"] == 0.25).all()


def _wall_keyframes(intr, red_label: int = 7):
    """Two views of a flat grey wall at 2 m; in the first, object `red_label` stands still in front of a
    patch of it (red pixels, P low as for a standing object), in the second it is gone."""
    c2w = np.eye(4)
    depth = torch.full((30, 40), 2.0)
    grey = torch.full((30, 40, 3), 0.5)
    red, label = grey.clone(), torch.zeros(30, 40, dtype=torch.int64)
    red[10:20, 15:25] = torch.tensor([1.0, 0.0, 0.0])
    label[10:20, 15:25] = red_label
    prob = torch.full((30, 40), 0.05)
    blank = (np.zeros((30, 40), np.float32), np.zeros((30, 40), np.int64))
    return [Keyframe(0, 0, c2w, red, depth, prob, label, *blank),
            Keyframe(1, 4, c2w.copy(), grey, depth.clone(), prob.clone(), torch.zeros_like(label), *blank)]


def test_removed_objects_weigh_nothing_in_every_keyframe():
    intr = Intrinsics(50.0, 50.0, 19.5, 14.5, 40, 30)
    kfs = _wall_keyframes(intr)
    inputs = MapInputs(kfs, intr, intr, "ingest", True)

    def mapper(pruning: bool, confirmed: bool) -> Mapper:
        cfg = apply_overrides(Config(), [f"map.use_pruning={str(pruning).lower()}", "map.densify_every=1000"]).map
        m = Mapper(inputs, cfg)
        if confirmed:
            m.dynamic.confirmed[7] = 0
        m.gmap.add(**seed_gaussians(kfs[1], intr, seed_mask(kfs[1], None, None, 1, 0.5, 0.9, set()), 1, 0.5))
        return m

    w = mapper(True, True)._weight(kfs[0])
    assert (w[9:21, 14:26] == 0).all()  # the object and one pixel around it
    assert torch.allclose(w[:9], torch.full_like(w[:9], 0.95)) and torch.allclose(w[:, :14], torch.full_like(w[:, :14], 0.95))
    assert torch.allclose(mapper(False, True)._weight(kfs[0]), torch.full((30, 40), 0.95))  # ablation: no dynamic set
    # the wall behind the removed object keeps its grey; before the object is confirmed, view 0 paints it red
    patch = kfs[0].label.reshape(-1)[torch.nonzero(seed_mask(kfs[1], None, None, 1, 0.5, 0.9, set()).reshape(-1)).squeeze(1)] == 7
    reds = {}
    for confirmed in (True, False):
        m = mapper(True, confirmed)
        m.optimise(kfs, 15, 15, 0)
        c = m.gmap.params["colors"].detach()
        assert len(c) == len(patch)  # no densification: row i is still the Gaussian of pixel i
        reds[confirmed] = float(c[patch, 0].mean() - c[patch, 1].mean())
    assert abs(reds[True]) < 0.01 and reds[False] > 0.03  # measured 0.003 and 0.040


def _wall_and_object_mapper(intr, overrides: list[str]):
    """The wall of `_wall_keyframes` seeded from its empty view (p_i = 0.05, label 0) and, 0.5 m in front of
    it, object 7's patch seeded with p_i = 1, one keyframe short of confirmation (streak 2 of 3)."""
    kfs = _wall_keyframes(intr)
    cfg = apply_overrides(Config(), ["map.densify_every=1000", *overrides]).map
    m = Mapper(MapInputs(kfs, intr, intr, "ingest", True), cfg)
    m.gmap.add(**seed_gaussians(kfs[1], intr, seed_mask(kfs[1], None, None, 1, 0.5, 0.9, set()), 1, 0.5))
    front = Keyframe(0, 0, kfs[0].c2w, kfs[0].rgb, torch.full((30, 40), 1.5), torch.ones(30, 40), kfs[0].label,
                     *(np.zeros((30, 40), np.float32), np.zeros((30, 40), np.int64)))
    m.gmap.add(**seed_gaussians(front, intr, kfs[0].label == 7, 1, 0.9))
    m.dynamic.streak[7] = 2
    return m, kfs


@pytest.mark.parametrize("after", [False, True])
def test_feedback_renders_the_purified_map_in_the_papers_order(after):
    """map.feedback_after_pruning: P^_k comes from the map after keyframe k's pruning (the paper's purified
    map), so the confirmed object's pixels render the wall behind it (p_i 0.05), not the object (p_i 1)."""
    intr = Intrinsics(50.0, 50.0, 19.5, 14.5, 40, 30)
    m, kfs = _wall_and_object_mapper(intr, [f"map.feedback_after_pruning={str(after).lower()}",
                                            "map.reseed_after_removal=false", "map.max_iters=2", "map.min_iters=1",
                                            "map.final_iters=0", "map.hidden_margin=0"])
    m.run()
    assert 7 in m.dynamic.confirmed and m.result.removals[0].confirmed_keyframe == 0
    patch = m.post[0][12:18, 17:23]
    if after:
        assert float(patch.max()) < 0.05  # P_k 0.05 fused with the wall's low rendered probability
    else:
        assert float(patch.min()) > 0.5  # the object, still in the map, rendered p close to 1


@pytest.mark.parametrize("use_post", [False, True])
def test_later_windows_weigh_a_keyframe_by_its_post(use_post):
    """map.loss_uses_post: once keyframe k had its feedback, its loss weight in later windows is 1 - P_post."""
    intr = Intrinsics(50.0, 50.0, 19.5, 14.5, 40, 30)
    m, kfs = _wall_and_object_mapper(intr, [f"map.loss_uses_post={str(use_post).lower()}"])
    before = m._weight(kfs[0])
    assert torch.allclose(before, torch.full_like(before, 0.95))  # no feedback yet: 1 - P_k
    post = m.feedback(kfs[0])
    assert post.shape == (30, 40)
    after = m._weight(kfs[0])
    if use_post:
        torch.testing.assert_close(after, 1.0 - m.post[0])
        assert float(after[12:18, 17:23].max()) < 0.6 and float(after[:5].min()) > 0.95  # object down, wall up
    else:
        assert torch.equal(after, before)


def test_fused_loss_weighs_by_the_fused_p_while_p_i_reads_p_k():
    """map.prob_source=fused_loss: a keyframe's loss weight is 1 - loss_prob (the fused P, 0.9 on the object's
    patch here), while the Gaussians it seeds and its feedback's p_i update read P_k (0.05), as does pruning."""
    intr = Intrinsics(50.0, 50.0, 19.5, 14.5, 40, 30)
    kfs = _wall_keyframes(intr)
    fused = kfs[0].prob.clone()
    fused[10:20, 15:25] = 0.9
    kfs[0].loss_prob = fused
    assert torch.equal(kfs[1].weight_prob, kfs[1].prob)  # no loss_prob: P_k
    cfg = apply_overrides(Config(), ["map.densify_every=1000"]).map
    m = Mapper(MapInputs(kfs, intr, intr, "ingest", True), cfg)
    w = m._weight(kfs[0])
    assert torch.allclose(w[10:20, 15:25], torch.full((10, 10), 0.1)) and torch.allclose(w[:10], torch.full((10, 40), 0.95))
    m.gmap.add(**seed_gaussians(kfs[0], intr, seed_mask(kfs[0], None, None, 1, 0.5, 0.9, set()), 1, 0.5))
    assert torch.allclose(m.gmap.attrs["prob"], torch.full((1200,), 0.05))  # p_i seeded from P_k
    m.feedback(kfs[0])
    assert float(m.gmap.attrs["prob"].max()) < 0.1  # p_i <- P_post of P_k: the object is not called dynamic

"""What the static map keeps: floaters go, high-p_i Gaussians leave for their own file, colours stay in [0, 1],
and refine keeps a removed object's footprint out of the loss."""

import numpy as np
import pytest
import torch

from dlrecon.config import Config, apply_overrides
from dlrecon.geometry.camera import Intrinsics
from dlrecon.mapping.artifacts import write_map_artifacts
from dlrecon.mapping.cleanup import floaters, free_space, observed_bounds, view_support
from dlrecon.mapping.keyframes import Keyframe, MapInputs
from dlrecon.mapping.mapper import Mapper
from dlrecon.mapping.seeding import seed_gaussians, seed_mask
from dlrecon.semantics.refine import refine_map

INTR = Intrinsics(50.0, 50.0, 19.5, 14.5, 40, 30)
BLANK = (np.zeros((30, 40), np.float32), np.zeros((30, 40), np.int64))


def _kf(k, x, rgb=None, label=None, prob=0.05):
    c2w = np.eye(4)
    c2w[0, 3] = x
    rgb = torch.full((30, 40, 3), 0.5) if rgb is None else rgb
    label = torch.zeros(30, 40, dtype=torch.int64) if label is None else label
    return Keyframe(k, 4 * k, c2w, rgb, torch.full((30, 40), 2.0), torch.full((30, 40), prob), label, *BLANK)


def _cfg(*extra):
    return apply_overrides(Config(), ["map.densify_every=1000", *extra]).map


def _wall_mapper(kfs, cfg, prob=None):
    m = Mapper(MapInputs(kfs, INTR, INTR, "ingest", True), cfg)
    new = seed_gaussians(kfs[0], INTR, seed_mask(kfs[0], None, None, 1, 0.5, 0.9, set()), 1, 0.5)
    if prob is not None:
        new["prob"] = prob(new)
    m.gmap.add(**new)
    return m


def test_a_floater_behind_every_far_plane_is_removed():
    kfs = [_kf(0, 0.0), _kf(1, 0.05), _kf(2, 0.1)]  # a wall at 2 m seen from three positions
    wall = torch.tensor([[0.0, 0.0, 2.0], [0.1, 0.1, 2.05]])
    behind = torch.tensor([[0.0, 0.0, 3.5]])  # inside every frustum, beyond 1.5 x the observed 2 m
    near_behind = torch.tensor([[0.0, 0.0, 2.9]])  # within 1.5 x: kept
    outside = torch.tensor([[30.0, 0.0, 2.0]])  # in no keyframe's image
    means = torch.cat([wall, behind, near_behind, outside])
    np.testing.assert_array_equal(view_support(means, kfs, INTR, 1.5).numpy(), [3, 3, 0, 3, 0])
    assert floaters(means, kfs, INTR, 2, 1.5).tolist() == [False, False, True, False, True]
    # one view only (a Gaussian at the image edge of the last keyframe) is not enough for min_views 2
    edge = torch.tensor([[0.1 + 19.0 / 50 * 2.0, 0.0, 2.0]])  # column 38.5 of keyframe 2, outside 0 and 1
    assert view_support(edge, kfs, INTR, 1.5).tolist() == [1]
    lo, hi = observed_bounds(kfs, INTR)
    assert hi[2] == pytest.approx(2.0) and lo[0] == pytest.approx(-19.5 / 50 * 2.0)

    # through the mapper: the clean-up drops the floater, keeps the wall
    m = _wall_mapper(kfs, _cfg())
    m.clean()  # (with min_views 2 the wall's columns that only keyframe 0 sees would go too)
    n_wall = len(m.gmap)
    extra = seed_gaussians(kfs[0], INTR, seed_mask(kfs[0], None, None, 8, 0.5, 0.9, set()), 8, 0.5)
    extra["means"] = extra["means"] * 2.0  # the same rays at 4 m: behind the wall in every view
    m.gmap.add(**extra)
    done = m.clean()
    assert done == {"dynamic": 0, "floaters": len(extra["means"]), "hidden": 0, "free_space": 0} and len(m.gmap) == n_wall


def test_high_probability_gaussians_leave_the_static_map(tmp_path):
    kfs = [_kf(0, 0.0), _kf(1, 0.05)]
    # the left half of the wall carries p_i 0.9 (an unconfirmed mover), the rest 0.1
    m = _wall_mapper(kfs, _cfg("map.min_views=0"), prob=lambda new: torch.where(new["means"][:, 0] < 0, 0.9, 0.1).float())
    n, high = len(m.gmap), int((m.gmap.attrs["prob"] > 0.5).sum())
    assert 0 < high < n
    assert m.clean()["dynamic"] == high
    assert len(m.gmap) == n - high and float(m.gmap.attrs["prob"].max()) <= 0.5
    assert sum(len(d["means"]) for d in m.result.dynamic) == high
    # the ablation without pruning keeps them (it is the baseline the pruning is measured against)
    m2 = _wall_mapper(kfs, _cfg("map.use_pruning=false"), prob=lambda new: torch.full_like(new["prob"], 0.9))
    assert m2.clean()["dynamic"] == 0
    # the map artifact: the static file has none of them, the dynamic file has them all
    m.result.prob_post = {kf.frame: np.zeros((30, 40), np.float32) for kf in kfs}

    class Frames:
        def rgb(self, f):
            return np.zeros((30, 40, 3), np.uint8)

    out = tmp_path / "map"
    out.mkdir()
    write_map_artifacts(out, m.result, m.inputs, Frames(), m)
    static, dynamic = np.load(out / "gaussians.npz"), np.load(out / "gaussians_dynamic.npz")
    assert static["prob"].max() <= 0.5 and len(dynamic["prob"]) == high and dynamic["prob"].min() > 0.5
    assert set(dynamic.files) == set(static.files)


def test_colours_stay_in_the_unit_range():
    # a white wall rendered through Gaussians of opacity 0.5 over black: unbounded, the colours would climb past 1
    white = torch.ones(30, 40, 3)
    kfs = [_kf(0, 0.0, rgb=white), _kf(1, 0.05, rgb=white.clone())]
    m = _wall_mapper(kfs, _cfg("map.lr_colors=0.05"))
    m.optimise(kfs, 10, 10, 0)
    c = m.gmap.params["colors"].detach()
    assert float(c.max()) == pytest.approx(1.0) and float(c.min()) >= 0.0


def test_refine_keeps_a_removed_objects_footprint_out_of_the_loss():
    # view 0: a red object (label 7, P low as when it stood still) in front of a grey wall; view 1: it is gone.
    # The map removed object 7; refine continues the saved map and must not paint the wall red again.
    red, label = torch.full((30, 40, 3), 0.5), torch.zeros(30, 40, dtype=torch.int64)
    red[10:20, 15:25] = torch.tensor([1.0, 0.0, 0.0])
    label[10:20, 15:25] = 7
    kfs = [_kf(0, 0.0, rgb=red, label=label), _kf(1, 0.0)]
    wall = _wall_mapper([kfs[1], kfs[0]], _cfg()).gmap.arrays()  # seeded from the grey view
    patch = torch.from_numpy(np.isin(np.arange(len(wall["means"])), np.nonzero(label.reshape(-1).numpy() == 7)[0]))
    reds = {}
    for confirmed in ({7: 0}, {}):
        m = Mapper.from_map(MapInputs(kfs, INTR, INTR, "ingest", True), _cfg(), wall, confirmed)
        refine_map(m, set(confirmed), 0.8, 3, 4, 15)  # tau_grad 4: no split, rows stay those of the pixels
        c = m.gmap.params["colors"].detach()
        reds[bool(confirmed)] = float(c[patch, 0].mean() - c[patch, 1].mean())
    assert abs(reds[True]) < 0.01 and reds[False] > 0.03, reds


def test_a_gaussian_behind_the_maps_own_surface_in_every_view_is_hidden():
    """A wall at 2 m seen by two keyframes; a Gaussian 1 m behind it (the wall hides it in both views) is hidden,
    one 5 cm behind the wall (within the margin), one no keyframe looks at, and any where the map covers no pixel,
    are not."""
    from dlrecon.mapping.cleanup import hidden

    kfs = [_kf(0, 0.0), _kf(1, 0.05)]
    m = _wall_mapper(kfs, _cfg())
    m.gmap.params["opacity_logits"].data.fill_(4.0)  # an opaque wall
    wall = len(m.gmap)
    extra = torch.tensor([[0.0, 0.0, 3.0], [0.1, 0.0, 2.05], [3.0, 0.0, 3.0]], dtype=torch.float32)
    m.gmap.add(means=extra, log_scales=torch.full((3, 3), -4.0), quats=torch.tensor([[1.0, 0, 0, 0]] * 3),
               opacity_logits=torch.full((3,), 4.0), colors=torch.full((3, 3), 0.5), prob=torch.zeros(3),
               label=torch.zeros(3, dtype=torch.int32), created_kf=torch.zeros(3, dtype=torch.int32))
    views = []
    for kf in kfs:
        r = m.render(kf)
        views.append((kf.c2w, r.depth, r.alpha, r.top_index))
    out = hidden(m.gmap.params["means"], views, INTR, 0.3)
    assert out[wall].item() and not out[wall + 1].item()  # 1 m behind: hidden; 5 cm: within 30%
    assert not out[wall + 2].item()  # projects outside both images (u = 50 px + 19.5 px > 40)
    assert out[:wall].sum().item() == 0  # the wall itself stays
    empty = [(c2w, torch.zeros_like(d), torch.zeros_like(a), None) for c2w, d, a, _ in views]
    assert hidden(m.gmap.params["means"], empty, INTR, 0.3).sum().item() == 0  # nothing drawn hides nothing
    removed = m.clean()  # the stage's clean-up: the unseen one is a floater, the hidden one goes too
    assert removed["floaters"] == 1 and removed["hidden"] == 1 and len(m.gmap) == wall + 1


def test_a_gaussian_static_views_see_through_is_free_space():
    """A wall at 2 m seen from three positions. A Gaussian 1 m in front of it (a mover's wake: every view sees the
    wall through it) is free space; one 10 cm in front of the wall agrees with it (within the margin); one seen
    through only where P is high (the views that saw through it were of the mover itself) stays."""
    kfs = [_kf(0, 0.0), _kf(1, 0.05), _kf(2, 0.1)]
    pts = torch.tensor([[0.05, 0.0, 2.0], [0.05, 0.0, 1.0], [0.05, 0.0, 1.9], [30.0, 0.0, 1.0]])
    assert free_space(pts, kfs, INTR, 0.2).tolist() == [False, True, False, False]  # the last: in no image
    moving = [_kf(0, 0.0, prob=0.9), _kf(1, 0.05, prob=0.9), _kf(2, 0.1)]
    assert free_space(pts, moving, INTR, 0.2).tolist() == [False, False, False, False]  # one static view is not two
    # the wall's own Gaussians never go, through the mapper's clean-up either
    m = _wall_mapper(kfs, _cfg("map.free_space_margin=0.2"))
    n_wall = len(m.gmap)
    extra = seed_gaussians(kfs[0], INTR, seed_mask(kfs[0], None, None, 8, 0.5, 0.9, set()), 8, 0.5)
    extra["means"] = extra["means"] * 0.5  # the same rays at 1 m: in front of the wall in every view
    m.gmap.add(**extra)
    done = m.clean()
    assert done["free_space"] == len(extra["means"]) and done["floaters"] == 0 and len(m.gmap) == n_wall


def test_a_walkers_ghost_that_agrees_with_himself_is_free_space_under_each_vote():
    """A wall at 2 m seen from six keyframes in time order. A walker stands 1 m in front of it in keyframes 1-3:
    there the views observe him (depth 1 m) on the ray of his Gaussians; the tracker called him moving in keyframe 1
    only. Keyframes 0, 4 and 5 see the wall through those Gaussians. The count vote sets three agreeing views
    against three see-throughs and keeps the ghost; `static_views` drops the moving view's agreement (2 < 3): the
    ghost goes; `vacated` also takes it (two see-throughs after the last agreeing view); the wall stays always."""
    walker = (slice(10, 20), slice(15, 25))
    kfs = []
    for k in range(6):
        kf = _kf(k, 0.01 * k)
        if 1 <= k <= 3:
            kf.depth[walker] = 1.0
            kf.prob[walker] = 0.9 if k == 1 else 0.05  # the tracker missed him in keyframes 2 and 3
        kfs.append(kf)
    ghost = torch.tensor([[0.01, 0.0, 1.0], [0.03, 0.02, 1.0]])  # on his rays, at his depth, in every keyframe's view
    wall = torch.tensor([[0.02, 0.0, 2.0], [-0.3, 0.2, 2.0]])
    pts = torch.cat([ghost, wall])
    assert free_space(pts, kfs, INTR, 0.2).tolist() == [False, False, False, False]  # 3 see-throughs, 3 agree
    assert free_space(pts, kfs, INTR, 0.2, vote="static_views").tolist() == [True, True, False, False]
    assert free_space(pts, kfs, INTR, 0.2, vote="vacated").tolist() == [True, True, False, False]
    # a surface at rest in keyframes 0-2 (static views), then carried away: only `vacated`'s temporal part takes it
    early = [_kf(k, 0.01 * k) for k in range(6)]
    for kf in early[:3]:
        kf.depth[walker] = 1.0
    for vote, gone in (("count", False), ("static_views", False), ("vacated", True)):
        assert free_space(ghost, early, INTR, 0.2, vote=vote).tolist() == [gone, gone], vote
    # one see-through after the last agreeing view is no evidence that it left
    once = [_kf(k, 0.01 * k) for k in range(4)]
    for kf in once[:3]:
        kf.depth[walker] = 1.0
    assert free_space(ghost, once, INTR, 0.2, vote="vacated").tolist() == [False, False]
    with pytest.raises(AssertionError, match="unknown free-space vote"):
        free_space(ghost, once, INTR, 0.2, vote="both")
    # through the mapper's clean-up: the wall's own Gaussians stay, the ghost goes only with a static vote
    for vote, gone in (("count", 0), ("static_views", len(ghost)), ("vacated", len(ghost))):
        m = _wall_mapper(kfs, _cfg("map.free_space_margin=0.2", "map.hidden_margin=0", f"map.free_space_vote={vote}"))
        n_wall = len(m.gmap)
        two = torch.zeros(30, 40, dtype=torch.bool)
        two[0, :2] = True
        m.gmap.add(**{**seed_gaussians(kfs[0], INTR, two, 1, 0.5), "means": ghost.float()})
        done = m.clean()
        assert done["free_space"] == gone and len(m.gmap) == n_wall + len(ghost) - gone

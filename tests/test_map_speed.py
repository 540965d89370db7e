"""The map stage's shortcuts (issue 22) leave the optimisation bit for bit as it was: the light training renders,
and a window's see-through masks taken from iteration 1's renders instead of a separate render per view."""

import dataclasses

import pytest
import torch
from test_map_transient import INTR, _kf

from dlrecon.config import Config, apply_overrides
from dlrecon.gaussians import backend as gbackend
from dlrecon.mapping.keyframes import MapInputs
from dlrecon.mapping.mapper import Mapper
from dlrecon.mapping.seeding import seed_gaussians, seed_mask

pytestmark = pytest.mark.skipif(not gbackend.cpp_available(), reason="C++ rasterizer not built")


def _scene():
    """A grey wall, and two later views with a red walker whose depth lies 1.6x behind it (seen through)."""
    grey, wall_depth = torch.full((30, 40, 3), 0.5), torch.full((30, 40), 2.0)
    red, red_depth = grey.clone(), wall_depth.clone()
    red[8:22, 14:26] = torch.tensor([1.0, 0.0, 0.0])
    red_depth[8:22, 14:26] = 3.2
    return [_kf(0, grey, wall_depth), _kf(1, red, red_depth, 0.01), _kf(2, red, red_depth, 0.02)]


def _mapper(see_through: float) -> tuple[Mapper, list]:
    kfs = _scene()
    cfg = apply_overrides(Config(), ["map.densify_every=5", f"map.see_through={see_through}"]).map
    m = Mapper(MapInputs(kfs, INTR, INTR, "ingest", True), cfg)
    m.gmap.add(**seed_gaussians(kfs[0], INTR, seed_mask(kfs[0], None, None, 1, 0.5, 0.9, set()), 1, 0.5))
    return m, kfs


def _params(m: Mapper) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in m.gmap.params.items()}


def test_see_through_masks_from_the_first_iteration_are_the_separate_renders_masks():
    fused, kfs = _mapper(0.3)
    window = [kfs[2], kfs[1], kfs[0]]
    its = fused.optimise(window, 12, 12, 2)

    ref, kfs_ref = _mapper(0.3)
    window_ref = [kfs_ref[2], kfs_ref[1], kfs_ref[0]]
    masks = {kf.ordinal: ref.see_through(kf) for kf in window_ref}  # the map before any step, one render per view
    assert sum(int(mk.sum()) for mk in masks.values()) > 100, "the walker should be seen through"
    plain_weight = ref._weight
    ref._weight = lambda kf: plain_weight(kf).masked_fill(masks[kf.ordinal], 0.0)
    ref.cfg = dataclasses.replace(ref.cfg, see_through=0.0)
    assert ref.optimise(window_ref, 12, 12, 2) == its
    got, want = _params(fused), _params(ref)
    assert got["means"].shape == want["means"].shape
    for name in want:
        assert torch.equal(got[name], want[name]), name


def test_light_training_renders_change_no_bit():
    light, kfs = _mapper(0.3)
    light.optimise([kfs[2], kfs[1], kfs[0]], 12, 12, 2)

    full, kfs_full = _mapper(0.3)
    render = full.render
    full.render = lambda kf, **kw: render(kf, **{**kw, "light": False})
    full.optimise([kfs_full[2], kfs_full[1], kfs_full[0]], 12, 12, 2)
    got, want = _params(light), _params(full)
    for name in want:
        assert torch.equal(got[name], want[name]), name
    assert [r["loss"] for r in light.result.losses] == [r["loss"] for r in full.result.losses]

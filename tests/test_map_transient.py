"""A view that sees through the map's opaque surface (a mover whose monocular depth lies behind the wall) weighs
nothing in the loss, so it neither carves the wall nor paints its colour on it (dlrecon/mapping/transient.py)."""

import numpy as np
import pytest
import torch

from dlrecon.config import Config, apply_overrides
from dlrecon.geometry.camera import Intrinsics
from dlrecon.mapping.keyframes import Keyframe, MapInputs
from dlrecon.mapping.mapper import Mapper
from dlrecon.mapping.seeding import seed_gaussians, seed_mask
from dlrecon.mapping.transient import see_through

INTR = Intrinsics(50.0, 50.0, 19.5, 14.5, 40, 30)
BLANK = (np.zeros((30, 40), np.float32), np.zeros((30, 40), np.int64))


def test_see_through_known_pixels():
    h, w = 20, 30
    color, depth, alpha = torch.full((h, w, 3), 0.5), torch.full((h, w), 2.0), torch.ones(h, w)
    tc, td = color.clone(), depth.clone()
    td[5:10, 5:10], tc[5:10, 5:10] = 3.5, 0.9  # behind (1.75x) and another colour: seen through
    td[5:10, 20:25] = 1.0  # in front (something new): not seen through
    td[12:17, 5:10] = 3.5  # behind, same colour: only the depth-alone test takes it
    m = see_through(color, depth, alpha, tc, td, 0.3, 0.1)
    assert int(m.sum()) == 7 * 7 and bool(m[5:10, 5:10].all())  # the block, grown by a pixel
    assert int(see_through(color, depth, alpha, tc, td, 0.3, 0.0).sum()) == 2 * 7 * 7
    assert not see_through(color, depth, alpha, tc, td, 1.0, 0.0).any()  # 1.75x is within a margin of 100%
    assert not see_through(color, depth * 0.5, alpha * 0.5, tc, td, 0.3, 0.0).any()  # the map is not opaque there
    td[0, 0] = 0.0  # no measurement: never seen through
    assert not bool(see_through(color, depth, alpha, tc, td, 0.3, 0.0)[0, 0])
    with pytest.raises(ValueError, match="shapes differ"):
        see_through(color, depth, alpha, tc[:10], td, 0.3, 0.0)


def _kf(k, rgb, depth, x=0.0):
    c2w = np.eye(4)
    c2w[0, 3] = x
    return Keyframe(k, k, c2w, rgb, depth, torch.full((30, 40), 0.05), torch.zeros(30, 40, dtype=torch.int64), *BLANK)


@pytest.mark.parametrize("margin", [0.0, 0.3])
def test_a_mover_seen_through_the_wall_does_not_paint_it(margin):
    # keyframe 0: a grey wall at 2 m. Keyframes 1 and 2: a red walker the tracker missed (P 0.05) whose BA depth
    # put him 1.6x behind the wall. With the test on, the wall where he stood stays grey.
    grey, wall_depth = torch.full((30, 40, 3), 0.5), torch.full((30, 40), 2.0)
    red, red_depth = grey.clone(), wall_depth.clone()
    red[8:22, 14:26] = torch.tensor([1.0, 0.0, 0.0])
    red_depth[8:22, 14:26] = 3.2
    kfs = [_kf(0, grey, wall_depth), _kf(1, red, red_depth, 0.01), _kf(2, red, red_depth, 0.02)]
    cfg = apply_overrides(Config(), ["map.densify_every=1000", f"map.see_through={margin}",
                                     "map.see_through_color=0.1"]).map
    m = Mapper(MapInputs(kfs, INTR, INTR, "ingest", True), cfg)
    m.gmap.add(**seed_gaussians(kfs[0], INTR, seed_mask(kfs[0], None, None, 1, 0.5, 0.9, set()), 1, 0.5))
    m.optimise([kfs[2], kfs[1], kfs[0]], 40, 40, 2)
    out = m.render(kfs[2])
    patch = out.color[10:20, 16:24]
    redness = float(patch[..., 0].mean() - patch[..., 1].mean())
    surface = float((out.depth / out.alpha.clamp(min=1e-6))[10:20, 16:24].mean())
    if margin > 0:
        assert abs(redness) < 0.02 and surface == pytest.approx(2.0, abs=0.05), (redness, surface)
    else:  # the test off: the wall takes his colour and is pushed back
        assert redness > 0.1, redness

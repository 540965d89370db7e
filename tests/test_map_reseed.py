"""After a pruning the keyframes so far seed again (map.reseed_after_removal); with map.reseed_empty_only only where
the map is empty: an earlier view whose depth lies in front of the map (a box that stood there then and left) seeds
nothing there (issue 23)."""

import numpy as np
import pytest
import torch

from dlrecon.config import Config, apply_overrides
from dlrecon.geometry.camera import Intrinsics
from dlrecon.mapping.keyframes import Keyframe, MapInputs
from dlrecon.mapping.mapper import Mapper

INTR = Intrinsics(50.0, 50.0, 19.5, 14.5, 40, 30)
BOX = (slice(10, 20), slice(15, 25))  # 100 px where a box stood at 1 m in keyframe 0 only


def _keyframe(ordinal: int, box: bool) -> Keyframe:
    """A grey wall at 2 m seen from one pose, P 0.05; label 7 (the object to be removed) on rows 0:5 x cols 0:5."""
    depth = torch.full((30, 40), 2.0)
    if box:
        depth[BOX] = 1.0
    label = torch.zeros(30, 40, dtype=torch.int64)
    label[:5, :5] = 7
    return Keyframe(ordinal, 4 * ordinal, np.eye(4), torch.full((30, 40, 3), 0.5), depth, torch.full((30, 40), 0.05),
                    label, np.zeros((30, 40), np.float32), label.numpy().copy())


def _mapper(empty_only: bool) -> tuple[Mapper, list[Keyframe]]:
    kfs = [_keyframe(0, box=True), _keyframe(1, box=False)]
    cfg = apply_overrides(Config(), ["map.seed_stride=1", "map.confirm_keyframes=1",
                                     f"map.reseed_empty_only={str(empty_only).lower()}"]).map
    m = Mapper(MapInputs(kfs, INTR, INTR, "ingest", True), cfg)
    m.grow(kfs[1])  # the wall, as the later view saw it (the box gone)
    m.gmap.params["opacity_logits"].data.fill_(10.0)  # opaque: the map renders the wall at every pixel
    return m, kfs


def test_grow_empty_only_seeds_no_depth_in_front_of_an_opaque_map():
    m, kfs = _mapper(False)
    assert m.grow(kfs[0], empty_only=True) == 0
    assert m.grow(kfs[0]) == 100  # the default: the box's pixels lie in front of the wall (1 m < 0.9 x 2 m)


@pytest.mark.parametrize("empty_only", [False, True])
def test_the_reseed_after_a_removal_follows_the_key(empty_only):
    m, kfs = _mapper(empty_only)
    m.gmap.attrs["prob"][:] = torch.where(m.gmap.attrs["label"] == 7, 0.99, 0.05)
    before = len(m.gmap)
    m.prune_objects(kfs[1])  # id 7 confirmed: its 25 Gaussians go, the keyframes so far seed again
    assert [r.id for r in m.result.removals] == [7]
    # its own pixels seed nothing (they are the removed object's); keyframe 0's box seeds only by default
    assert len(m.gmap) - (before - 25) == (0 if empty_only else 100)

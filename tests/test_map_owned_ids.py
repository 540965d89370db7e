"""Issue 23: a confirmed id owns a view's pixels only while its area there matches the object that was confirmed
(map.confirmed_area_factor): an id the segmenter hands to a larger region later is a new object for the map."""

import numpy as np
import torch

from dlrecon.config import Config, apply_overrides
from dlrecon.geometry.camera import Intrinsics
from dlrecon.mapping.keyframes import Keyframe, MapInputs
from dlrecon.mapping.mapper import Mapper
from dlrecon.probability.object_level import consistent_ids, label_areas

INTR = Intrinsics(50.0, 50.0, 19.5, 14.5, 40, 30)


def test_label_areas_gives_each_ids_share_of_the_view():
    label = torch.zeros(4, 5, dtype=torch.int64)
    label[0, :3] = 7
    label[3, :] = 2
    assert label_areas(label) == {7: 3 / 20, 2: 5 / 20}
    big = label.repeat_interleave(2, 0).repeat_interleave(2, 1)  # the same view at twice the resolution
    assert label_areas(big) == label_areas(label)


def test_consistent_ids_drops_an_id_whose_area_jumped():
    ref = {7: 100, 9: 50}
    assert consistent_ids({7, 9}, ref, {7: 400, 9: 10}, 4.0) == [7, 9]  # at most 4x: still the object
    assert consistent_ids({7, 9}, ref, {7: 401, 9: 10}, 4.0) == [9]  # 4.01x: another region under that id
    assert consistent_ids({7, 9}, ref, {7: 5000}, 0.0) == [7, 9]  # factor 0: the rule off
    assert consistent_ids({7, 11}, ref, {7: 100, 11: 10**6}, 4.0) == [7, 11]  # no recorded area: always owned


def _keyframe(ordinal: int, rows: slice) -> Keyframe:
    """A grey wall at 2 m, P 0.05; label 7 on `rows` x columns 15:25."""
    label = torch.zeros(30, 40, dtype=torch.int64)
    label[rows, 15:25] = 7
    return Keyframe(ordinal, 4 * ordinal, np.eye(4), torch.full((30, 40, 3), 0.5), torch.full((30, 40), 2.0),
                    torch.full((30, 40), 0.05), label, np.zeros((30, 40), np.float32), label.numpy().copy())


def _mapper(factor: float):
    kfs = [_keyframe(0, slice(10, 20)), _keyframe(1, slice(10, 20)), _keyframe(2, slice(0, 30))]  # 100, 100, 300 px
    cfg = apply_overrides(Config(), [f"map.confirmed_area_factor={factor}", "map.seed_stride=1"]).map
    m = Mapper(MapInputs(kfs, INTR, INTR, "ingest", True), cfg)
    m.dynamic.confirmed[7] = 0
    m.dynamic.areas[7] = 100 / 1200
    return m, kfs


def test_an_id_whose_area_jumps_is_not_masked_nor_skipped_by_seeding():
    m, kfs = _mapper(2.0)
    assert m.owned_ids(kfs[1]) == [7] and m.owned_ids(kfs[2]) == []
    assert (m._weight(kfs[1])[10:20, 15:25] == 0).all()  # the object: masked from the loss
    w = m._weight(kfs[2])
    assert torch.allclose(w, torch.full_like(w, 0.95))  # 3x its area: a new region, weighed as any other pixel
    assert m.grow(kfs[1]) == 30 * 40 - 100  # the object's pixels seed nothing
    m2, kfs2 = _mapper(2.0)
    assert m2.grow(kfs2[2]) == 30 * 40  # the larger region under id 7 seeds
    post = m2.feedback(kfs2[2])
    assert float(post.max()) < 0.5  # and its written P_post is not forced to 1
    # the rule off (the paper): every view's id 7 is the removed object
    m0, kfs0 = _mapper(0.0)
    assert m0.owned_ids(kfs0[2]) == [7] and (m0._weight(kfs0[2])[:, 15:25] == 0).all()
    assert m0.grow(kfs0[2]) == 30 * 40 - 300
    assert float(m0.feedback(kfs0[2])[:, 15:25].min()) == 1.0  # written P_post: the removed object's pixels


def test_confirmation_records_the_largest_area_over_its_streak():
    kfs = [_keyframe(0, slice(10, 12)), _keyframe(1, slice(10, 20)), _keyframe(2, slice(10, 15))]  # 20, 100, 50 px
    cfg = apply_overrides(Config(), ["map.seed_stride=1", "map.reseed_after_removal=false"]).map
    m = Mapper(MapInputs(kfs, INTR, INTR, "ingest", True), cfg)
    for kf in kfs:
        m.grow(kf)
        m.gmap.attrs["prob"][:] = torch.where(m.gmap.attrs["label"] == 7, 0.99, 0.05)
        m.prune_objects(kf)
    assert m.result.removals[0].id == 7 and m.result.removals[0].confirmed_keyframe == 2
    assert m.dynamic.areas[7] == 100 / 1200 == m.result.removals[0].area_share


def test_no_streak_advances_in_an_untrusted_keyframe_nor_for_an_unseen_object():
    from dlrecon.probability.object_level import DynamicObjectSet

    s = DynamicObjectSet(tau_prune=0.8, confirm=2)
    assert s.update(0, {7: 0.9, 9: 0.9}, counts=False) == [] and s.streak == {}  # nothing counted
    assert s.update(1, {7: 0.9, 9: 0.9}, seen={7}) == [] and s.streak == {7: 1}  # 9: not in view, no evidence
    assert s.update(2, {7: 0.9, 9: 0.9}, counts=False) == [] and s.streak == {7: 1}  # held, not reset
    assert s.update(3, {7: 0.9, 9: 0.9}, seen={7, 9}) == [7] and s.streak[9] == 1
    assert s.update(4, {7: 0.9, 9: 0.1}) == [] and s.streak[9] == 0  # the paper's rule otherwise: a low p_o resets


def test_a_mostly_dynamic_keyframe_confirms_nothing():
    """map.streak_max_dynamic: a keyframe whose P_k calls more than that share dynamic advances no streak."""
    for limit, expect in ((1.0, [7]), (0.5, [])):
        kfs = [_keyframe(i, slice(10, 20)) for i in range(3)]
        for kf in kfs:
            kf.prob[:20] = 0.9  # two thirds of the view "dynamic" (a flow failure on a static wall)
        cfg = apply_overrides(Config(), ["map.seed_stride=1", "map.reseed_after_removal=false",
                                         f"map.streak_max_dynamic={limit}"]).map
        m = Mapper(MapInputs(kfs, INTR, INTR, "ingest", True), cfg)
        for kf in kfs:
            m.grow(kf)
            m.gmap.attrs["prob"][:] = torch.where(m.gmap.attrs["label"] == 7, 0.99, 0.05)
            m.prune_objects(kf)
        assert [r.id for r in m.result.removals] == expect

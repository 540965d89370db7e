"""Issue 23: a confirmed id owns a view's pixels only while its area there matches the object that was confirmed
(map.confirmed_area_factor): an id the segmenter hands to a larger region later is a new object for the map."""

import numpy as np
import torch

from dlrecon.config import Config, apply_overrides
from dlrecon.geometry.camera import Intrinsics
from dlrecon.mapping.keyframes import Keyframe, MapInputs
from dlrecon.mapping.mapper import Mapper
from dlrecon.probability.object_level import colour_distance, colour_model, consistent_ids, label_areas, to_lab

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


RED, GREY = (0.8, 0.1, 0.1), (0.5, 0.5, 0.5)


def _coloured(ordinal: int, rows: slice, cols: slice, box: tuple[slice, slice] | None) -> Keyframe:
    """A grey floor at 2 m; label 7 on rows x cols; a red box (label 7 too) on `box` when given."""
    kf = _keyframe(ordinal, slice(0, 0))
    kf.label[rows, cols] = 7
    kf.rgb[:] = torch.tensor(GREY)
    if box is not None:
        kf.rgb[box] = torch.tensor(RED)
        kf.label[box] = 7
    kf.rgb += 0.02 * torch.rand(kf.rgb.shape, generator=torch.Generator().manual_seed(ordinal))  # sensor noise
    kf.label_full[:] = kf.label.numpy()
    return kf


def _colour_mapper(kfs, dist: float, colour=RED):
    cfg = apply_overrides(Config(), [f"map.confirmed_colour_dist={dist}", "map.seed_stride=1",
                                     "map.reseed_after_removal=false"]).map
    m = Mapper(MapInputs(kfs, INTR, INTR, "ingest", True), cfg)
    for kf in kfs[:3]:  # the red box, 10 x 10 px, confirmed over three keyframes
        m.grow(kf)
        m.gmap.attrs["prob"][:] = torch.where(m.gmap.attrs["label"] == 7, 0.99, 0.05)
        m.prune_objects(kf)
    assert m.result.removals[0].id == 7 and m.dynamic.areas[7] == 100 / 1200
    assert np.allclose(m.result.removals[0].colour_lab[0], to_lab(np.array([colour]) + 0.01)[0], atol=3)  # the noise adds 0.01 on average
    return m


def test_a_grown_region_owns_only_its_pixels_of_the_objects_colour():
    box = (slice(20, 30), slice(5, 15))  # the box at rest, inside a floor region under the same id
    kfs = [_coloured(i, slice(10, 20), slice(15, 25), (slice(10, 20), slice(15, 25))) for i in range(3)]
    kfs.append(_coloured(3, slice(0, 30), slice(0, 40), box))  # id 7: floor and box, 12x the box's area
    kfs.append(_coloured(4, slice(0, 30), slice(0, 40), None))  # id 7 on floor only: nothing matches
    m = _colour_mapper(kfs, 3.0)
    want = torch.zeros(30, 40, dtype=torch.bool)
    want[box] = True
    assert torch.equal(m.owned(kfs[3]), want)  # the box, and not one floor pixel
    assert not m.owned(kfs[4]).any()  # a grown id with no matching pixels owns nothing
    w = m._weight(kfs[3])
    assert (w[box] == 0).all() and (w[:15, 20:] > 0.9).all()  # the box is masked from the loss, the floor fits
    assert np.array_equal(m.feedback(kfs[3]) == 1.0, want.numpy())  # written P_post: 1 on the box only
    m.gmap.remove(torch.ones(len(m.gmap), dtype=torch.bool))  # an empty map: every pixel may seed
    assert m.grow(kfs[3]) == 30 * 40 - 100  # the box at rest seeds nothing, the floor seeds
    # off (0, the default): the whole grown region is new, the box at rest included
    m0 = _colour_mapper([_coloured(i, slice(10, 20), slice(15, 25), (slice(10, 20), slice(15, 25))) for i in range(3)]
                        + [_coloured(3, slice(0, 30), slice(0, 40), box)], 0.0)
    assert not m0.owned(m0.inputs.keyframes[3]).any()


def test_a_grown_region_that_matches_everywhere_owns_nothing():
    """A static surface confirmed by mistake whose id later covers the rest of that surface: the matching part
    is far larger than the object was, so it is not the object (the hall's floor must stay un-owned)."""
    kfs = [_coloured(i, slice(10, 20), slice(15, 25), None) for i in range(3)]  # a grey patch, confirmed
    kfs.append(_coloured(3, slice(0, 30), slice(0, 40), None))  # the same id on the whole grey floor
    m = _colour_mapper(kfs, 3.0, GREY)
    assert not m.owned(kfs[3]).any()
    assert m.owned(kfs[0]).sum() == 100  # where it has its own size it is still the object, all of it


def test_the_colour_model_reaches_the_refine_stage_through_dynamic_objects():
    kfs = [_coloured(i, slice(10, 20), slice(15, 25), (slice(10, 20), slice(15, 25))) for i in range(3)]
    kfs.append(_coloured(3, slice(0, 30), slice(0, 40), (slice(20, 30), slice(5, 15))))
    m = _colour_mapper(kfs, 3.0)
    r = m.result.removals[0]
    m2 = Mapper.from_map(m.inputs, m.cfg, m.gmap.arrays(), {7: r.confirmed_keyframe}, areas={7: r.area_share},
                         colours={7: r.colour_lab})
    assert torch.equal(m2.owned(kfs[3]), m.owned(kfs[3])) and int(m2.owned(kfs[3]).sum()) == 100


def test_colour_distance_is_small_on_the_model_and_large_off_it():
    rng = np.random.default_rng(0)
    red = np.clip(np.array(RED) + 0.02 * rng.standard_normal((200, 3)), 0, 1)
    model = colour_model(red)
    assert np.percentile(colour_distance(red, model), 90) < 3.0
    assert colour_distance(np.array([GREY]), model)[0] > 10.0
    assert colour_model(red[:2]) is None and colour_model(red[:0]) is None  # too few pixels for a covariance


def test_everywhere_a_confirmed_object_leaves_the_background_its_segment_spills_onto():
    """map.confirmed_colour_everywhere: an id at its own size (not grown) that also covers some floor (a walker's
    segment spilling onto the background behind it) owns only its pixels of the object's colour."""
    kfs = [_coloured(i, slice(10, 20), slice(15, 25), (slice(10, 20), slice(15, 25))) for i in range(3)]
    kfs.append(_coloured(3, slice(10, 20), slice(10, 25), (slice(10, 20), slice(18, 25))))  # 150 px: 70 red, 80 floor
    for everywhere, want in ((False, 150), (True, 70)):
        m = _colour_mapper(kfs, 3.0)
        m.cfg.confirmed_colour_everywhere = everywhere
        owned = m.owned(kfs[3])
        assert int(owned.sum()) == want and bool(owned[10:20, 18:25].all())
        assert int((m.feedback(kfs[3]) == 1.0).sum()) == want  # the written P_post follows


def _two_blobs(ordinal: int, near: tuple[slice, slice], far: tuple[slice, slice] | None) -> Keyframe:
    """id 7 on the whole grey floor (12x the box's area), red where the box rests (`near`) and on a far-off red
    patch (`far`) that is not the object."""
    kf = _coloured(ordinal, slice(0, 30), slice(0, 40), near)
    if far is not None:
        kf.rgb[far] = torch.tensor(RED) + 0.01
    return kf


def test_the_spatial_tie_owns_only_the_matching_piece_at_the_objects_last_owned_pixels():
    """map.confirmed_colour_tie: of a grown id's colour-matched pixels only the connected piece that overlaps the
    object's last owned pixels (keyframe 2's box, grown by 0.05 x 40 = 2 px) stays the object; the same colour
    far away is floor the map must fit. The tie then follows the box from the view that owned it."""
    near, far = (slice(11, 21), slice(16, 26)), (slice(22, 30), slice(0, 6))  # the box moved 1 px; 48 px far off
    kfs = [_coloured(i, slice(10, 20), slice(15, 25), (slice(10, 20), slice(15, 25))) for i in range(3)]
    kfs += [_two_blobs(3, near, far), _two_blobs(4, near, None), _two_blobs(5, (slice(0, 5), slice(30, 40)), None)]
    want = torch.zeros(30, 40, dtype=torch.bool)
    want[near] = True
    m = _colour_mapper(kfs, 3.0)
    assert int(m.owned(kfs[3]).sum()) == 100 + 48  # no tie: both red pieces (under 4x the box's area) are owned
    m = _colour_mapper(kfs, 3.0)
    m.cfg.confirmed_colour_tie = 0.05
    assert torch.equal(m.owned(kfs[3]), want)  # the piece at the box, not the far patch
    assert np.array_equal(m.feedback(kfs[3]) == 1.0, want.numpy())  # the written P_post follows the same mask
    assert torch.equal(m.owned(kfs[4]), want)  # tied to keyframe 3's owned piece
    assert not m.owned(kfs[5]).any()  # a red patch 5 px beyond the grown box (2 px) is not the box
    r = m.result.removals[0]  # the refine stage's mapper (from the written map) ties the same pieces
    m2 = Mapper.from_map(m.inputs, m.cfg, m.gmap.arrays(), {7: r.confirmed_keyframe}, areas={7: r.area_share},
                         colours={7: r.colour_lab})
    assert torch.equal(m2.owned(kfs[3]), want) and not m2.owned(kfs[5]).any()

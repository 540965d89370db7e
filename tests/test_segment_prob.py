"""The segment stage's own dynamic probability P_seg (issues 22/23) and the map's fused P (map.prob_source)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from test_segment_posed import H, K, W, Z, frame, pose, run_to_segment, tracked  # noqa: F401

from dlrecon.config import PrecomputeConfig
from dlrecon.errors import DlreconError
from dlrecon.io.artifacts import SegmentArtifact, TrackArtifact, frame_name
from dlrecon.io.exr import write_exr
from dlrecon.mapping.keyframes import fuse_probability, load_inputs, segment_sources
from dlrecon.semantics.change import CHANGED
from dlrecon.semantics.instances import Packed
from dlrecon.semantics.posed import PosedParams, dynamic_probability, segment_keyframes


def test_p_seg_is_each_flagged_regions_evidence_and_zero_elsewhere():
    labels = np.zeros((4, 6), np.uint16)
    labels[:, 0:2], labels[:, 2:4], labels[:2, 4:] = 1, 2, 3   # a moving region, a still one, a changed part
    packed = Packed(labels, ["unknown", "unknown", CHANGED], [1.0] * 3, [0.8, 0.3, 0.0])
    change = np.zeros((4, 6), np.float32)
    change[:2, 4:] = 0.9
    change[3, 5] = 1.0  # outside the changed part: not its evidence
    p = dynamic_probability(packed, change, motion_share=0.5, change_share=0.5)
    want = np.zeros((4, 6), np.float32)
    want[:, 0:2], want[:2, 4:] = 0.8, 0.9
    np.testing.assert_allclose(p, want, atol=1e-6)
    # a changed part under change_share, and no change cue at all: nothing but the moving region
    assert dynamic_probability(packed, change * 0.4, 0.5, 0.5)[0, 5] == 0.0
    np.testing.assert_allclose(dynamic_probability(packed, None, 0.5, 0.5), np.where(labels == 1, 0.8, 0.0))


def test_p_seg_of_a_walker_is_high_on_him_low_elsewhere_and_round_trips(tmp_path):
    frames = [frame(t, speed=2) for t in range(24)]
    keyframes = list(range(0, 24, 4))
    traj = type("T", (), {"poses": np.stack([pose(t) for t in range(24)]), "keyframes": np.array(keyframes)})
    fs = type("F", (), {"rgb": lambda self, i: frames[i][0], "count": 24})()
    probs: dict = {}
    segment_keyframes(fs, traj, lambda f: np.full((H // 8, W // 8), Z, np.float32), K, PrecomputeConfig(),
                      PosedParams(), probs=probs)
    assert sorted(probs) == keyframes
    art = SegmentArtifact(tmp_path)
    for f in keyframes[1:-1]:  # (the first and last have neighbours on one side only)
        walker = frames[f][1]
        core = cv2.erode(walker.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
        far = ~cv2.dilate(walker.astype(np.uint8), np.ones((21, 21), np.uint8)).astype(bool)
        p = probs[f]
        assert p.shape == (H, W) and p.dtype == np.float32
        assert np.median(p[core]) > 0.5, f
        assert p[far].max() == 0.0, f  # no cue flagged the wall: exactly 0 there
        art.write_prob(f, p, frames[f][0])
        np.testing.assert_allclose(art.prob(f), p, atol=1e-3)  # EXR half floats
    assert art.has_prob and art.prob(keyframes[0]) is None


def test_fuse_probability_is_the_maximum():
    pk = np.array([[0.1, 0.9], [0.4, 0.0]], np.float32)
    ps = np.array([[0.7, 0.0], [0.2, 0.0]], np.float32)
    np.testing.assert_array_equal(fuse_probability(pk, ps), np.array([[0.7, 0.9], [0.4, 0.0]], np.float32))
    assert fuse_probability(pk, None) is pk


@pytest.mark.parametrize("enabled", [False, True])
def test_the_maps_p_is_track_alone_or_the_fused_one(tmp_path, tracked, enabled):  # noqa: F811
    run = run_to_segment(tmp_path, tracked, enabled)[0].path
    track = TrackArtifact(run / "track")
    kfs = [int(f) for f in track.trajectory().keyframes]
    (run / "track" / TrackArtifact.PROB).mkdir()
    for f in kfs:  # track's P_k: 0.3 on the left half
        pk = np.zeros((120, 160), np.float32)
        pk[:, :80] = 0.3
        write_exr(run / "track" / TrackArtifact.PROB / frame_name(f, "exr"), {"P": pk})
    seg = SegmentArtifact(run / "segment")
    args = (run / "ingest", run / "precompute", run / "track", 1.0)
    labels, prob, loss_only = segment_sources(seg, "track")
    assert prob is None and not loss_only
    alone = load_inputs(*args, labels=labels)
    for k in alone.keyframes:  # prob_source=track: P_k as track wrote it
        np.testing.assert_array_equal(k.prob_full, track.prob(k.frame))
    if not enabled:
        assert not seg.has_prob
        with pytest.raises(DlreconError, match="segment.enabled"):
            segment_sources(seg, "fused")
        with pytest.raises(DlreconError, match="segment.enabled"):
            segment_sources(seg, "fused_loss")
        return
    assert sorted(p.name for p in (run / "segment" / SegmentArtifact.PROB).glob("*.exr")) == \
        [frame_name(f, "exr") for f in kfs]
    labels, prob, loss_only = segment_sources(seg, "fused")
    assert not loss_only
    fused = load_inputs(*args, labels=labels, seg_prob=prob)
    labels_l, prob_l, loss_only = segment_sources(seg, "fused_loss")
    assert loss_only and prob_l is prob
    loss = load_inputs(*args, labels=labels_l, seg_prob=prob_l, loss_only=True)
    flagged = 0
    for k, a, q in zip(fused.keyframes, alone.keyframes, loss.keyframes):
        ps = seg.prob(k.frame)
        np.testing.assert_allclose(k.prob_full, np.maximum(track.prob(k.frame), ps), atol=1e-6)
        np.testing.assert_array_equal(k.label_full, a.label_full)  # the labels do not depend on prob_source
        assert k.loss_prob is None and torch.equal(k.weight_prob, k.prob)
        # fused_loss: P_k for p_i and pruning, the fused P in the loss weight alone
        np.testing.assert_array_equal(q.prob_full, a.prob_full)
        torch.testing.assert_close(q.prob, a.prob)
        torch.testing.assert_close(q.weight_prob, k.prob)
        flagged += int((ps > 0.5).any())
    assert flagged > 0  # the carried box or the walker: the pass flagged something in some keyframe

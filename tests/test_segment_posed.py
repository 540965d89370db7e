"""The segmentation pass after track (issue 21): the rigid cue of known poses and depth, on synthetic frames with
known answers, and the `segment` stage between track and map."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from test_segmentation_motion import texture  # the same wall: smooth noise that colour cannot split

from dlrecon.config import Config, PrecomputeConfig, apply_overrides
from dlrecon.io.artifacts import PrecomputeArtifact, SegmentArtifact, frame_name
from dlrecon.io.exr import write_exr
from dlrecon.io.frames import FrameSet
from dlrecon.mapping.keyframes import load_inputs
from dlrecon.scenes import write_scene
from dlrecon.semantics.graph import GraphParams
from dlrecon.semantics.posed import (
    PosedParams,
    PosedSegmenter,
    behind_ring,
    contact_depth,
    rigid_flow,
    segment_keyframes,
)
from pipelines import ingest, segment
from pipelines.runner import RunFolder, Stage

H, W = 120, 160
F = 100.0   # focal length, px
Z = 4.0     # the wall's depth, m
STEP = 0.08  # the camera's step to the right per frame, m: the wall moves F * STEP / Z = 2 px left per frame
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])


WALL = texture(H, W + 160, seed=1)


def pose(t):
    """Camera-to-world of frame t: a step of STEP to the right per frame."""
    P = np.eye(4)
    P[0, 3] = STEP * t
    return P


def frame(t, speed=4, pillar=False):
    """The wall (flat, at Z), and a walker cut from the same wall texture (the same colour, the same depth in the
    BA depth below) stepping `speed` px per frame to the right on the image beside the camera's motion; with
    `pillar`, a still post of the wall's texture at half the wall's depth (parallax, no motion). Returns (rgb,
    walker mask)."""
    img = WALL[:, 40 + 2 * t:40 + 2 * t + W].copy()
    if pillar:
        x = 20 - 4 * t  # twice the wall's image motion: half its depth
        img[:, max(x, 0):x + 24] = WALL[:, 200 - min(x, 0):224]
    x = 60 + speed * t
    img[30:100, x:x + 28] = WALL[0:70, 100:128]
    mask = np.zeros((H, W), bool)
    mask[30:100, x:x + 28] = True
    return img, mask


def iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def test_rigid_flow_is_the_camera_motion_of_a_plane():
    depth = np.full((H, W), Z, np.float32)
    T = np.linalg.inv(pose(3)) @ pose(0)
    flow = rigid_flow(depth, K, T)
    np.testing.assert_allclose(flow[..., 0], -F * 3 * STEP / Z, atol=1e-4)
    np.testing.assert_allclose(flow[..., 1], 0.0, atol=1e-4)


def _segmenter(frames, params=PosedParams()):
    return PosedSegmenter(lambda i: frames[i][0], np.stack([pose(t) for t in range(len(frames))]), K, len(frames),
                          params, GraphParams(long_side=160))


def test_a_walker_in_front_of_a_wall_of_its_colour_is_split_by_the_rigid_cue():
    frames = [frame(t) for t in range(9)]
    seg = _segmenter(frames)
    ba_depth = np.full((H // 8, W // 8), Z, np.float32)  # the BA's depth: the mover's no better than the wall's
    cue, _ = seg.motion(4, ba_depth)
    soft = cue[0]
    walker = frames[4][1]
    core = cv2.erode(walker.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    far = ~cv2.dilate(walker.astype(np.uint8), np.ones((21, 21), np.uint8)).astype(bool)
    assert np.median(soft[core]) > 1.0 and np.mean(soft[far] > 1.0) < 0.02
    p = seg.packed(4, ba_depth)
    k = np.bincount(p.labels[walker]).argmax()
    assert k > 0 and iou(p.labels == k, walker) > 0.7
    assert p.moving[k - 1] > 0.5
    # the region moving against its neighbours is never merged into them: it holds (almost) none of the wall
    assert (p.labels[~walker] == k).mean() < 0.02
    # colour and that depth alone (no cue) cannot split it
    alone = seg.graph.packed(frames[4][0], np.full((H, W), Z, np.float32), 4)
    assert max(iou(alone.labels == j, walker) for j in np.unique(alone.labels)) < 0.5


def test_parallax_of_a_near_still_object_is_not_motion():
    """A still post at half the wall's depth moves twice as fast on the image: the rigid prediction with the right
    depth explains it (a homography of the wall would not)."""
    frames = [frame(t, pillar=True) for t in range(9)]
    seg = _segmenter(frames)
    depth = np.full((H, W), Z, np.float32)
    x = 20 - 4 * 4
    post = np.zeros((H, W), bool)
    post[:, max(x, 0):x + 24] = True
    depth[post] = Z / 2
    ba_depth = cv2.resize(depth, (W // 8, H // 8), interpolation=cv2.INTER_NEAREST)
    soft = seg.motion(4, ba_depth)[0][0]
    inner = cv2.erode(post.astype(np.uint8), np.ones((1, 17), np.uint8)).astype(bool)
    assert np.mean(soft[inner] > 1.0) < 0.1
    assert np.median(soft[cv2.erode(frames[4][1].astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)]) > 1.0


def test_keyframes_keep_one_id_for_the_walker():
    frames = [frame(t, speed=2) for t in range(24)]
    keyframes = list(range(0, 24, 2))
    traj = type("T", (), {"poses": np.stack([pose(t) for t in range(24)]), "keyframes": np.array(keyframes)})
    fs = type("F", (), {"rgb": lambda self, i: frames[i][0], "count": 24})()
    ids, objects, _ = segment_keyframes(fs, traj, lambda f: np.full((H // 8, W // 8), Z, np.float32), K,
                                        PrecomputeConfig(), PosedParams())
    assert sorted(ids) == keyframes
    held = []
    for f in keyframes:
        walker = frames[f][1]
        vals, counts = np.unique(ids[f][walker], return_counts=True)
        assert counts.max() > 0.7 * walker.sum(), f
        held.append(int(vals[counts.argmax()]))
    assert len(set(held)) == 1 and held[0] != 0, held
    assert objects[str(held[0])]["frames"] == len(keyframes)


def test_contact_depth_takes_the_surface_under_a_part():
    depth = np.full((40, 40), 4.0, np.float32)
    depth[30:] = 3.0                       # a floor, nearer
    part = np.zeros((40, 40), bool)
    part[10:28, 15:25] = True
    depth[part] = 8.0                      # the BA's depth of a mover: behind the wall
    low = np.zeros((40, 40), bool)
    low[34:, 2:8] = True                   # a part on the image's lower edge: nothing under it
    depth[low] = 9.0
    out = contact_depth(part | low, depth, gap=2)
    np.testing.assert_allclose(out[part], 4.0)  # the wall's depth 2 px under its lowest row (row 29)
    np.testing.assert_allclose(out[low], 9.0)
    np.testing.assert_allclose(out[~(part | low)], depth[~(part | low)])
    # clamped from behind only: a part nearer than its contact keeps its depth
    depth[part] = 2.0
    np.testing.assert_allclose(contact_depth(part, depth, gap=2)[part], 2.0)
    # a part over max_share of the image (a wall) keeps its depth
    depth[part] = 8.0
    np.testing.assert_allclose(contact_depth(part, depth, gap=2, max_share=0.05)[part], 8.0)


def test_behind_ring_finds_a_surface_behind_everything_around_it():
    labels = np.zeros((40, 40), np.int32)
    labels[10:20, 10:20] = 1
    labels[25:35, 25:35] = 2
    depth = np.full((40, 40), 4.0, np.float32)
    depth[labels == 1] = 8.0               # behind its ring
    depth[labels == 2] = 2.0               # in front of it
    assert behind_ring(labels, depth, 1.4, max_share=0.5, gap=1, ring_px=2).tolist() == [False, True, False]
    assert not behind_ring(labels, depth, 0.0).any()  # off


def test_a_walker_the_ba_explained_by_a_depth_behind_the_wall_is_found_by_its_contact():
    """The walker walks with the camera, at half the wall's image speed: the BA's depth of twice the wall's explains
    his flow exactly (motion along the epipolar lines). The plain cue misses him; the wall under his feet gives him
    a depth at which he moves. (He wears other colours than the wall: the upsampled BA depth changes too smoothly
    at his outline for its jump to cut him out.)"""
    frames = [frame(t, speed=-1) for t in range(9)]
    frames = [(np.where(m[..., None], 255 - img, img).astype(np.uint8), m) for img, m in frames]
    walker = frames[4][1]
    depth = np.full((H, W), Z, np.float32)
    depth[walker] = 2 * Z
    ba_depth = cv2.resize(depth, (W // 8, H // 8), interpolation=cv2.INTER_AREA)
    core = cv2.erode(walker.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    far = ~cv2.dilate(walker.astype(np.uint8), np.ones((21, 21), np.uint8)).astype(bool)
    plain = _segmenter(frames, PosedParams(contact=False)).motion(4, ba_depth)[0][0]
    assert np.mean(plain[core] > 1.0) < 0.2
    seg = _segmenter(frames, PosedParams(contact=True, contact_behind=1.4, contact_gap=6))  # past the smooth step
    soft = seg.motion(4, ba_depth)[0][0]
    assert np.mean(soft[core] > 1.0) > 0.8 and np.mean(soft[far] > 1.0) < 0.02
    p = seg.packed(4, ba_depth)
    k = np.bincount(p.labels[walker]).argmax()
    assert k > 0 and iou(p.labels == k, walker) > 0.7 and p.moving[k - 1] > 0.5


# ----- the stage between track and map
def _from_dataset(stage_name, write):
    def run(ctx):
        frames = FrameSet(ctx.inputs["ingest"])
        write(ctx.out, frames)
        return {"frames": frames.count}
    inputs = {"precompute": ("ingest",), "track": ("ingest", "precompute")}[stage_name]
    return Stage(stage_name, inputs=inputs, sections=(stage_name,), run=run)


def _precompute(out, frames):
    (out / PrecomputeArtifact.LABELS).mkdir()
    for i in range(frames.count):
        cv2.imwrite(str(out / PrecomputeArtifact.LABELS / frame_name(i, "png")), frames.label(i))
    PrecomputeArtifact(out).write_objects(frames.objects())


def _track(out, frames):
    """track's layout from the ground truth: the poses, every 3rd frame a keyframe, depth at the BA grid."""
    from dlrecon.io.artifacts import TrackArtifact
    poses, _ = frames.ground_truth()
    kfs = list(range(0, frames.count, 3))
    np.savez(out / TrackArtifact.POSES, poses=poses, timestamps=frames.timestamps, keyframes=np.array(kfs),
             metric=np.array(True))
    (out / TrackArtifact.DEPTH).mkdir()
    for f in kfs:
        d = cv2.resize(frames.depth(f), (frames.width // 8, frames.height // 8), interpolation=cv2.INTER_AREA)
        write_exr(out / TrackArtifact.DEPTH / frame_name(f, "exr"), {"Z": d})
    (out / TrackArtifact.KEYFRAMES).write_text(json.dumps({"keyframes": kfs, "edges": []}))
    (out / TrackArtifact.TUM).write_text("")


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    root = tmp_path_factory.mktemp("posed")
    write_scene(root / "scene", "moved_box", 160, 120, 13, 15.0, 3, workers=1, video=False)
    return root / "scene"


def run_to_segment(tmp_path, tracked, enabled: bool):
    """A run folder through ingest, precompute and track (the dataset's), then the segment stage; (folder, the
    segment stage's manifest)."""
    stages = [ingest.STAGE, _from_dataset("precompute", _precompute), _from_dataset("track", _track), segment.STAGE]
    folder = RunFolder(tmp_path / "run", stages)
    folder.create()
    folder.set_source(tracked)
    config = apply_overrides(Config(), [f"segment.enabled={str(enabled).lower()}"])
    for s in stages:
        manifest = folder.run_stage(s, config)
    return folder, manifest


@pytest.mark.parametrize("enabled", [False, True])
def test_the_segment_stage_gives_the_map_its_labels_when_enabled(tmp_path, tracked, enabled):
    folder, manifest = run_to_segment(tmp_path, tracked, enabled)
    run = folder.path
    assert manifest["summary"]["enabled"] is enabled
    seg = SegmentArtifact(run / "segment")
    inputs = load_inputs(run / "ingest", run / "precompute", run / "track", 1.0,
                         labels=seg if seg.has_labels else None)
    kfs = [k.frame for k in inputs.keyframes]
    assert kfs == list(range(0, 13, 3))
    if not enabled:  # its record only; the map reads precompute's labels
        assert sorted(p.name for p in (run / "segment").iterdir()) == ["manifest.json", SegmentArtifact.RECORD]
        for k in inputs.keyframes:
            np.testing.assert_array_equal(k.label_full, PrecomputeArtifact(run / "precompute").labels(k.frame))
        return
    assert sorted(p.name for p in (run / "segment" / "labels").iterdir()) == [frame_name(f, "png") for f in kfs]
    objects = seg.objects()
    assert manifest["summary"]["objects"] == len(objects) > 0
    for k in inputs.keyframes:
        np.testing.assert_array_equal(k.label_full, seg.labels(k.frame))
        assert set(np.unique(k.label_full).tolist()) - {0} <= {int(o) for o in objects}
    assert set(inputs.classes) == {int(o) for o in objects}
    # a change to the segment section makes the stage stale (and with it the map, which reads it)
    assert folder.state("segment", apply_overrides(Config(), ["segment.enabled=true", "segment.min_px=2"])).state == "stale"


def test_the_segment_section_sets_the_pass():
    from dlrecon.config import SegmentConfig
    from dlrecon.semantics.posed import posed_params

    p = posed_params(SegmentConfig())
    assert p.contact and p.tau_sim == 0.5 and p.contact_behind == 0.0  # the stage's defaults (docs/BENCH_PRECOMPUTE.md)
    p = posed_params(SegmentConfig(contact=False, tau_sim=0.7, contact_behind=1.4, offsets=[-2, 2]))
    assert (p.contact, p.tau_sim, p.contact_behind, p.offsets) == (False, 0.7, 1.4, (-2, 2))

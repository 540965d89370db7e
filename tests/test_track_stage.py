"""The track stage end to end on a small generated scene: artifacts, a pose for every frame, accuracy."""

import json

import cv2
import numpy as np
import pytest

from dlrecon.config import Config, apply_overrides
from dlrecon.eval.trajectory import ate
from dlrecon.io.artifacts import frame_name
from dlrecon.io.exr import read_exr_channel, write_exr
from dlrecon.io.frames import FrameSet
from dlrecon.io.tum import read_trajectory
from dlrecon.scenes import write_scene
from pipelines import ingest, track
from pipelines.runner import RunFolder, Stage


def _precompute_from_dataset(with_depth: bool):
    """A stand-in for the precompute stage: the dataset's labels (and depth) in precompute's layout."""
    def run(ctx):
        frames = FrameSet(ctx.inputs["ingest"])
        (ctx.out / "labels").mkdir()
        if with_depth:
            (ctx.out / "depth").mkdir()
        for i in range(frames.count):
            cv2.imwrite(str(ctx.out / "labels" / frame_name(i, "png")), frames.label(i))
            if with_depth:
                write_exr(ctx.out / "depth" / frame_name(i, "exr"), {"Z": frames.depth(i)})
        (ctx.out / "objects.json").write_text(json.dumps(frames.objects()))
        return {"frames": frames.count}
    return Stage("precompute", inputs=("ingest",), sections=("precompute",), run=run)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    write_scene(root / "moved_box", "moved_box", 160, 120, 40, 15.0, 5, workers=1)
    return root / "moved_box"


def _run(tmp_path, scene, with_depth, *overrides, feedback=None):
    stages = [ingest.STAGE, _precompute_from_dataset(with_depth), track.STAGE]
    folder = RunFolder(tmp_path / "run", stages)
    folder.create()
    folder.set_source(scene)
    # 160x120 images: the keyframe flow threshold scaled from its 320-pixel default
    config = apply_overrides(Config(), ["track.keyframe_flow=4", *overrides])
    folder.run_stage(stages[0], config)
    folder.run_stage(stages[1], config)
    if feedback is not None:
        feedback(folder.path)
    manifest = folder.run_stage(stages[2], config)
    return folder.path, manifest


def _check_artifacts(run):
    frames = FrameSet(run / "ingest")
    data = np.load(run / "track" / "poses.npz")
    poses, kfs = data["poses"], data["keyframes"]
    assert poses.shape == (frames.count, 4, 4) and np.isfinite(poses).all()
    np.testing.assert_allclose(poses[:, :3, :3] @ poses[:, :3, :3].transpose(0, 2, 1), np.tile(np.eye(3), (frames.count, 1, 1)), atol=1e-6)
    assert kfs[0] == 0 and len(kfs) >= 3 and np.all(np.diff(kfs) > 0)
    np.testing.assert_array_equal(data["timestamps"], frames.timestamps)
    stamps, tum = read_trajectory(run / "track" / "trajectory.tum")
    assert len(stamps) == frames.count
    np.testing.assert_allclose(tum, poses, atol=1e-6)
    meta = json.loads((run / "track" / "keyframes.json").read_text())
    assert meta["keyframes"] == kfs.tolist() and [0, 1] in meta["edges"] and [1, 0] in meta["edges"]
    for f in kfs:
        P = read_exr_channel(run / "track" / "prob" / frame_name(f, "exr"), "P")
        assert P.shape == (frames.height, frames.width) and P.min() >= 0 and P.max() <= 1
        assert (run / "track" / "prob" / frame_name(f, "png")).is_file()
        Z = read_exr_channel(run / "track" / "depth" / frame_name(f, "exr"), "Z")
        assert Z.shape == (frames.height // 8, frames.width // 8) and (Z > 0).all()
    log = json.loads((run / "track" / "residuals.json").read_text())
    assert {"window", "global"} <= {e["ba"] for e in log}
    assert (run / "track" / "trajectory.png").stat().st_size > 1000
    return frames, poses, kfs


def test_monocular_run_gives_every_frame_a_pose_up_to_scale(tmp_path, scene):
    run, manifest = _run(tmp_path, scene, False)
    frames, poses, kfs = _check_artifacts(run)
    assert not bool(np.load(run / "track" / "poses.npz")["metric"])
    assert manifest["summary"]["labels"] and not manifest["summary"]["depth_prior"]
    gt, valid = frames.ground_truth()
    err = ate(gt, poses, "sim3")
    path = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum()
    assert err["rmse"] < 0.05 * path, (err["rmse"], path)
    # object aggregation: every labelled object has one value over its mask
    P = read_exr_channel(run / "track" / "prob" / frame_name(int(kfs[1]), "exr"), "P")
    labels = frames.label(int(kfs[1]))
    for oid in np.unique(labels[labels > 0]):
        assert np.ptp(P[labels == oid]) < 1e-6


def test_metric_run_with_depth_prior_and_feedback(tmp_path, scene):
    def plant_feedback(run):  # a complete map artifact (track trusts none without its manifest) with P_post only
        (run / "map" / "prob_post").mkdir(parents=True)
        for f in (0, 5, 10):
            write_exr(run / "map" / "prob_post" / frame_name(f, "exr"), {"P": np.zeros((120, 160), np.float32)})
        (run / "map" / "manifest.json").write_text('{"stage": "map", "status": "complete", "id": "planted"}')
    run, manifest = _run(tmp_path, scene, True, "track.keyframe_max_gap=5", "track.use_feedback=true",
                         feedback=plant_feedback)
    frames, poses, kfs = _check_artifacts(run)
    assert bool(np.load(run / "track" / "poses.npz")["metric"]) and manifest["summary"]["depth_prior"]
    gt, _ = frames.ground_truth()
    path = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum()
    # metres without any scale fit; this 40-frame scene turns fast enough for DIS to under-read the flow
    assert ate(gt, poses, "se3")["rmse"] < 0.07 * path
    assert abs(ate(gt, poses, "sim3")["scale"] - 1) < 0.3
    used = set(manifest["summary"]["feedback_frames"])
    assert used and used <= {0, 5, 10} and used <= set(kfs.tolist())
    assert manifest["optional_inputs"] == {"map": "planted"}  # which map the feedback came from


def test_ablation_switch_runs_without_probability(tmp_path, scene):
    run, manifest = _run(tmp_path, scene, False, "track.use_probability=false", "track.global_iters=2")
    assert not manifest["summary"]["use_probability"]
    _check_artifacts(run)


def _mean_walker_probability(run):
    frames = FrameSet(run / "ingest")
    moving = [int(k) for k, v in frames.objects().items() if v["motion"] == "moving"]
    mov, sta = [], []
    for f in np.load(run / "track" / "poses.npz")["keyframes"]:
        P = read_exr_channel(run / "track" / "prob" / frame_name(f, "exr"), "P")
        lab = frames.label(int(f))
        m = np.isin(lab, moving)
        if m.any():
            mov.append(P[m].mean())
        sta.append(P[~m & (lab > 0)].mean())
    return float(np.mean(mov)), float(np.mean(sta))


def test_reprojection_cue_raises_the_walkers_probability(tmp_path, scene):
    run_a, _ = _run(tmp_path / "cue", scene, False, "track.global_iters=2")
    run_b, _ = _run(tmp_path / "paper", scene, False, "track.global_iters=2", "track.reprojection_cue=false")
    (mov_a, sta_a), (mov_b, _) = _mean_walker_probability(run_a), _mean_walker_probability(run_b)
    # measured: walker 0.41 with the cue, 0.13 without; static 0.21 and 0.01 (at 160x120 the 8-pixel BA cells
    # are coarse: the cue lifts static objects too, a known weakness)
    assert mov_a > mov_b + 0.2, (mov_a, mov_b)
    assert mov_a > 1.5 * sta_a, (mov_a, sta_a)


def test_flow_workers_change_nothing_but_the_time(tmp_path, scene):
    """The DIS flows run on worker threads (read ahead of the main loop, a keyframe's flows together):
    poses and P_k equal those of the single-threaded run bit for bit."""
    from dlrecon.tracking.tracker import Tracker, TrackInputs
    stages = [ingest.STAGE]
    folder = RunFolder(tmp_path / "run", stages)
    folder.create()
    folder.set_source(scene)
    folder.run_stage(stages[0], Config())
    fs = FrameSet(folder.path / "ingest")
    inputs = TrackInputs(fs.count, fs.timestamps, fs.intrinsics, fs.rgb, fs.label)
    results = []
    for threads in (1, 3):
        cfg = apply_overrides(Config(), ["track.keyframe_flow=4", f"track.flow_threads={threads}"]).track
        results.append(Tracker(cfg, inputs).run())
    one, three = results
    assert one.keyframes == three.keyframes and len(one.keyframes) >= 4
    np.testing.assert_array_equal(one.cam_to_world, three.cam_to_world)
    for f in one.keyframes:
        np.testing.assert_array_equal(one.prob[f], three.prob[f])

"""The map the user gets on the default path: `dlrecon process` on a generated scene's video (monocular: no
depth, poses or labels reach any stage), scored on the static export (refine/gaussians.npz)."""

import numpy as np
import pytest

from dlrecon.config import Config
from dlrecon.eval.map_checks import seen_within_far_plane
from dlrecon.eval.report import evaluate_run
from dlrecon.mapping.keyframes import load_inputs
from dlrecon.scenes import write_scene
from pipelines.runner import RunFolder
from pipelines.stages import STAGES

CHAIN = [s for s in STAGES if s.name != "export"]  # export rewrites refine's map as files


def process(video, run):
    folder = RunFolder(run, CHAIN)
    folder.create()
    folder.set_source(video)
    with folder.lock():
        for stage in CHAIN:
            folder.run_stage(stage, Config())
    return run


@pytest.fixture(scope="module")
def walker_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("walker")
    write_scene(root / "scene", "moved_box", 160, 120, 30, 15.0, seed=3, video=True, workers=1)
    return root / "scene", process(root / "scene" / "video.mp4", root / "run")


@pytest.mark.slow
def test_walker_leaves_no_ghost_in_the_static_export(walker_run):
    scene, run = walker_run
    static = np.load(run / "refine" / "gaussians.npz")
    dynamic = np.load(run / "map" / "gaussians_dynamic.npz")
    assert len(static["prob"]) > 1000 and static["prob"].max() <= 0.5
    assert len(dynamic["prob"]) > 0 and (dynamic["prob"] > 0.5).mean() > 0.5  # the high-p_i ones went there
    assert static["colors"].min() >= 0.0 and static["colors"].max() <= 1.0
    # no floaters: every centre lies within 1.5x the far plane of some keyframe that has it in view
    inputs = load_inputs(run / "ingest", run / "precompute", run / "track", 0.5)
    intr, means = inputs.map_intrinsics, static["means"].astype(np.float64)
    seen = seen_within_far_plane(means, inputs.keyframes, intr, 1.5)
    assert seen.all(), (~seen).sum()


@pytest.mark.slow
def test_static_scene_default_path_psnr(tmp_path):
    write_scene(tmp_path / "scene", "static", 160, 120, 30, 15.0, seed=3, video=True, workers=1)
    run = process(tmp_path / "scene" / "video.mp4", tmp_path / "run")
    res = evaluate_run(run, gt_dir=tmp_path / "scene", time_offset=1.0)  # the video is stamped from 0, the scene from 1 s
    assert res["map"] == "refine/gaussians.npz" and res["rendered_frames"] == 30
    assert res["clean_psnr_db"] >= PINNED_STATIC_DB, res


# measured 17.83 dB (2026-12-18, 160x120, 30 frames, seed 3, the default schedule: the gated fine pass; 17.53 dB
# with the earlier coarse final pass, ATE 1.7 cm both; 13.9 dB on 2026-12-17, when this clip tracked at 0.32 m): a
# short, small clip far from the 320x240 figures, so this pins the chain against a collapse, 1 dB under the measure
PINNED_STATIC_DB = 16.8

"""The map stage on generated scenes, with ground-truth poses, depth, labels and P maps standing in for
the precompute and track stages (dlrecon/scenes/oracle.py)."""

import json

import cv2
import numpy as np
import pytest
import torch

from dlrecon.config import Config, apply_overrides
from dlrecon.gaussians import rasterize
from dlrecon.io.exr import read_exr_channel
from dlrecon.io.frames import FrameSet
from dlrecon.mapping.keyframes import camera_for
from dlrecon.scenes import points_inside_dynamic, write_scene
from dlrecon.scenes.oracle import write_oracle_precompute, write_oracle_track
from pipelines import cli, ingest, refine, segment
from pipelines import map as map_stage
from pipelines.runner import RunFolder, Stage

FEEDBACK_SEEN = []


def _track(ctx):
    FEEDBACK_SEEN.append((ctx.config.track.use_feedback, (ctx.run_dir / "map" / "prob_post").is_dir()))
    return write_oracle_track(ctx.inputs["ingest"], ctx.source, ctx.out, keyframe_stride=2)


ORACLE_STAGES = [
    ingest.STAGE,
    Stage("precompute", ("ingest",), (), lambda ctx: write_oracle_precompute(ctx.inputs["ingest"], ctx.out)),
    Stage("track", ("ingest",), ("track",), _track),
    segment.STAGE,  # off by default: map reads precompute's (the oracle's) labels
    map_stage.STAGE,
]


def run_chain(scene, run, overrides):
    folder = RunFolder(run, ORACLE_STAGES)
    folder.create()
    folder.set_source(scene)
    cfg = apply_overrides(Config(), overrides)
    with folder.lock():
        for stage in ORACLE_STAGES:
            manifest = folder.run_stage(stage, cfg)
    return manifest


def psnr(a, b, mask=None):
    d = (a.astype(np.float64) - b.astype(np.float64)) / 255.0
    d = d[mask] if mask is not None else d
    return -10 * np.log10(np.mean(d**2))


@pytest.fixture(scope="module")
def static_scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("static") / "scene"
    write_scene(out, "static", 160, 120, 8, 15.0, seed=1, video=False, workers=1)
    return out


@pytest.fixture(scope="module")
def moved_box_scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("moved") / "scene"
    write_scene(out, "moved_box", 160, 120, 40, 15.0, seed=2, video=False, workers=1)
    return out


@pytest.mark.slow
def test_static_scene_psnr(static_scene, tmp_path):
    # measured 28.2 dB here (seed 1; 28.7 on seed 0, 29.2 there with more iterations); pinned with margin
    m = run_chain(static_scene, tmp_path / "run", ["map.resolution_scale=1.0", "map.seed_stride=1",
                                                   "map.max_iters=10", "map.final_iters=20"])
    frames = FrameSet(tmp_path / "run" / "ingest")
    values = []
    for f in range(0, frames.count, 2):
        render = cv2.imread(str(tmp_path / "run" / "map" / "renders" / f"{f:06d}.png"))[:, :, ::-1]
        values.append(psnr(render, frames.rgb(f)))
    assert np.mean(values) >= 26.0, values
    assert m["summary"]["dynamic_objects"] == [] and m["summary"]["depth_source"] == "ingest"


@pytest.mark.slow
def test_moved_box_is_removed_and_the_table_stays(moved_box_scene, tmp_path):
    run = tmp_path / "run"
    run_chain(moved_box_scene, run, ["map.max_iters=4", "map.final_iters=10", "map.seed_stride=1"])
    objects = json.loads((moved_box_scene / "objects.json").read_text())
    box = next(int(k) for k, v in objects.items() if v["motion"] == "moved")
    person = next(int(k) for k, v in objects.items() if v["motion"] == "moving")
    removed = json.loads((run / "map" / "dynamic_objects.json").read_text())
    assert {r["id"] for r in removed} == {box, person}
    assert all(r["gaussians_removed"] > 0 for r in removed)
    g = np.load(run / "map" / "gaussians.npz")
    assert set(g.files) >= {"means", "log_scales", "quats", "opacity_logits", "colors", "prob", "label", "created_kf"}
    assert not np.isin(g["label"], [box, person]).any()
    inside = points_inside_dynamic(g["means"], moved_box_scene)
    assert inside.mean() < 0.01, inside.mean()
    # the table the box stood on keeps its Gaussians near the box's first position
    dyn = json.loads((moved_box_scene / "dynamic_poses.json").read_text())
    lo, hi = (np.asarray(c) for c in dyn["objects"][str(box)]["frames"][0]["aabb"])
    tables = [int(k) for k, v in objects.items() if v["class"] == "table"]
    near = np.all(np.abs(g["means"][:, :2] - (lo + hi)[:2] / 2) < 0.4, axis=1) & (g["means"][:, 2] < lo[2] + 0.05)
    assert np.isin(g["label"][near], tables).sum() > 50
    # where the box stood before it was carried off, the final map shows what is behind it: opaque, static
    # labels, at depths behind the box's surface (no hole, no box remnant under another label in front)
    frames = FrameSet(run / "ingest")
    first = frames.label(0) == box
    t = {k: torch.from_numpy(g[k]).float() for k in ("means", "log_scales", "quats", "opacity_logits", "colors")}
    out = rasterize(t["means"], t["log_scales"], t["quats"], t["opacity_logits"], t["colors"],
                    camera_for(frames.ground_truth()[0][0], frames.intrinsics), labels=torch.from_numpy(g["label"]).long())
    alpha = out.alpha.numpy()[first]
    behind = (out.depth.numpy() / np.maximum(out.alpha.numpy(), 1e-6))[first] / frames.depth(0)[first]
    # measured here: 83% of these pixels at alpha > 0.9 (96% on the 320x240 bench scene, seed 0)
    assert first.sum() > 10 and (alpha > 0.5).mean() > 0.75, alpha
    assert not np.isin(out.label.numpy()[first], [0, box, person]).any()
    assert np.median(behind) > 1.0 and (behind < 0.97).mean() < 0.1, np.percentile(behind, [10, 50, 90])
    # artifacts: one render and one P_post per keyframe; P_post is 1 on a confirmed object's pixels later on
    keyframes = np.load(run / "track" / "poses.npz")["keyframes"]
    assert len(list((run / "map" / "renders").glob("*.png"))) == len(keyframes)
    last = keyframes[-1]
    post = read_exr_channel(run / "map" / "prob_post" / f"{last:06d}.exr", "P")
    lab = FrameSet(run / "ingest").label(last)
    assert post.shape == lab.shape and post[lab == person].min() == 1.0
    assert post[lab == 5].mean() < 0.05  # the floor is static
    for name in ("preview.png", "losses.png", "losses.json", "object_probability.json"):
        assert (run / "map" / name).is_file(), name
    # refine: on (labels stay those of the map or merges of them) and off (the map copied through)
    stages = ORACLE_STAGES + [refine.STAGE]
    folder = RunFolder(run, stages)
    for enabled in (True, False):
        cfg = apply_overrides(Config(), ["map.max_iters=4", "map.final_iters=10", "map.seed_stride=1",
                                         "refine.iterations=3", f"refine.enabled={str(enabled).lower()}"])
        with folder.lock():
            summary = folder.run_stage(refine.STAGE, cfg)["summary"]
        r = np.load(run / "refine" / "gaussians.npz")
        merges = json.loads((run / "refine" / "merges.json").read_text())
        assert summary["enabled"] is enabled and isinstance(merges, list)
        assert set(np.unique(r["label"])) <= set(np.unique(g["label"]))
        assert not np.isin(r["label"], [box, person]).any()
        if not enabled:
            assert merges == [] and all(np.array_equal(r[k], g[k]) for k in g.files)


@pytest.mark.slow
def test_no_pruning_ablation_keeps_the_movers(moved_box_scene, tmp_path):
    # the coarse schedule alone (fine_scale 0): the gated fine pass refits the movers' pixels at 4x this resolution
    # and takes the share inside them to ~1 %, which is not the switch under test
    m = run_chain(moved_box_scene, tmp_path / "run", ["map.use_pruning=false", "map.max_iters=2", "map.fine_scale=0",
                                                      "map.final_iters=0", "map.resolution_scale=0.25"])
    assert m["summary"]["dynamic_objects"] == []
    g = np.load(tmp_path / "run" / "map" / "gaussians.npz")
    assert points_inside_dynamic(g["means"], moved_box_scene).mean() > 0.02


@pytest.mark.slow
def test_refine_in_the_loop_and_the_papers_order(moved_box_scene, tmp_path):
    """map.refine_in_loop with the paper's loop order: the map stage records its merges and densification, and
    the moved box and the walker still leave the map."""
    overrides = ["map.refine_in_loop=true", "map.feedback_after_pruning=true", "map.loss_uses_post=true",
                 "map.max_iters=2", "map.final_iters=0", "map.resolution_scale=0.25"]
    m = run_chain(moved_box_scene, tmp_path / "run", overrides)
    s = m["summary"]
    assert isinstance(s["refine_merges"], list) and s["refine_densified"] >= 0
    assert all(set(x) == {"from", "to", "keyframe"} for x in s["refine_merges"])
    objects = json.loads((moved_box_scene / "objects.json").read_text())
    movers = {int(k) for k, v in objects.items() if v["motion"] != "static"}
    assert movers <= set(s["dynamic_objects"])
    # stage refine copies the map through and writes the map's merges
    folder = RunFolder(tmp_path / "run", ORACLE_STAGES + [refine.STAGE])
    with folder.lock():
        summary = folder.run_stage(refine.STAGE, apply_overrides(Config(), overrides))["summary"]
    assert summary["in_loop"] is True and summary["merges"] == len(s["refine_merges"])
    assert json.loads((tmp_path / "run" / "refine" / "merges.json").read_text()) == s["refine_merges"]
    g, r = np.load(tmp_path / "run" / "map" / "gaussians.npz"), np.load(tmp_path / "run" / "refine" / "gaussians.npz")
    assert all(np.array_equal(r[k], g[k]) for k in g.files)


def test_process_feedback_reruns_track_on_p_post(static_scene, tmp_path, monkeypatch):
    monkeypatch.setattr(cli, "STAGES", ORACLE_STAGES)
    FEEDBACK_SEEN.clear()
    rc = cli.main(["-q", "process", str(static_scene), "-o", str(tmp_path / "run"), "--feedback", "1",
                   "--set", "map.resolution_scale=0.25", "--set", "map.max_iters=2", "--set", "map.final_iters=2"])
    assert rc == 0
    assert FEEDBACK_SEEN == [(False, False), (True, True)]
    assert "use_feedback: true" in (tmp_path / "run" / "config.yaml").read_text()
    folder = RunFolder(tmp_path / "run", ORACLE_STAGES)
    assert [s.state for s in folder.states(folder.load_config())] == ["done"] * len(ORACLE_STAGES)


def test_feedback_needs_track(static_scene, tmp_path, capsys, monkeypatch):
    from pipelines import ingest

    monkeypatch.setattr(cli, "STAGES", [ingest.STAGE])  # a chain without track and map
    rc = cli.main(["process", str(static_scene), "-o", str(tmp_path / "run"), "--feedback", "1"])
    assert rc == 2 and "--feedback needs the track and map stages" in capsys.readouterr().err

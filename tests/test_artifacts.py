"""The declared artifact layout (dlrecon/io/artifacts.py): typed readers and writers round-trip, the Gaussian npz
layout is declared once, stages declare their inputs, and an optional (feedback) input is recorded."""

import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from conftest import REPO

from dlrecon.config import Config
from dlrecon.errors import DlreconError
from dlrecon.gaussians.model import ATTRS, PARAMS, GaussianMap
from dlrecon.io.artifacts import ARTIFACTS, MapArtifact, PrecomputeArtifact, RefineArtifact, TrackArtifact, newest_map
from dlrecon.io.gaussians import LAYOUT, read_gaussians
from pipelines.runner import RunFolder, Stage, StageContext, declare, status_table
from pipelines.stages import STAGES


def _random_map(n=7, seed=0):
    rng = np.random.default_rng(seed)
    gmap = GaussianMap({k: 1e-3 for k in PARAMS})
    q = rng.normal(size=(n, 4)).astype(np.float32)
    gmap.add(means=torch.from_numpy(rng.normal(size=(n, 3)).astype(np.float32)),
             log_scales=torch.from_numpy(rng.normal(size=(n, 3)).astype(np.float32)),
             quats=torch.from_numpy(q / np.linalg.norm(q, axis=1, keepdims=True)),
             opacity_logits=torch.from_numpy(rng.normal(size=n).astype(np.float32)),
             colors=torch.from_numpy(rng.uniform(size=(n, 3)).astype(np.float32)),
             prob=torch.from_numpy(rng.uniform(size=n).astype(np.float32)),
             label=torch.from_numpy(rng.integers(0, 5, n).astype(np.int32)),
             created_kf=torch.from_numpy(rng.integers(0, 3, n).astype(np.int32)))
    return gmap


def test_the_gaussian_layout_is_declared_once_and_round_trips(tmp_path):
    assert list(PARAMS) + list(ATTRS) == list(LAYOUT)  # the model's tensors are the file's keys, in file order
    gmap = _random_map()
    gmap.save(tmp_path / "g.npz")
    data = np.load(tmp_path / "g.npz")
    assert data.files == list(LAYOUT)
    arrays = read_gaussians(tmp_path / "g.npz")
    for key, (shape, dtype) in LAYOUT.items():
        got = getattr(arrays, key)
        assert got.dtype == dtype and got.shape == (7, *shape)
        np.testing.assert_array_equal(got, gmap.arrays()[key])
    back = GaussianMap.load(tmp_path / "g.npz", {k: 1e-3 for k in PARAMS})
    for key in LAYOUT:
        np.testing.assert_array_equal(back.arrays()[key], gmap.arrays()[key])


def test_track_artifact_writes_what_it_reads(tmp_path):
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, 0, 3] = [0.0, 0.1, 0.2, 0.3]
    prob = {0: np.zeros((6, 8), np.float32), 2: np.linspace(0, 1, 48, dtype=np.float32).reshape(6, 8)}
    depth = {0: np.full((2, 3), 2.0, np.float32), 2: np.full((2, 3), 3.0, np.float32)}
    result = SimpleNamespace(cam_to_world=poses, keyframes=[0, 2], edges=[[0, 2]], metric=False, prob=prob,
                             depth=depth, residuals=[{"ba": "global", "rmse": 0.5}], intrinsics=None)
    stamps = np.array([1.0, 1.1, 1.2, 1.3])
    track = TrackArtifact(tmp_path)
    track.write(result, stamps, lambda f: np.zeros((6, 8, 3), np.uint8))
    traj = track.trajectory()
    np.testing.assert_array_equal(traj.poses, poses)
    np.testing.assert_array_equal(traj.timestamps, stamps)
    assert traj.keyframes.tolist() == [0, 2] and traj.metric is False
    np.testing.assert_array_equal(track.prob(2), prob[2])
    np.testing.assert_array_equal(track.depth(0), depth[0])
    assert track.prob(1) is None  # not a keyframe: no file, no error
    assert (tmp_path / "prob" / "000002.png").is_file() and (tmp_path / TrackArtifact.TRAJECTORY_PNG).is_file()
    text = (tmp_path / TrackArtifact.TUM).read_text().split("\n")
    assert any(line.startswith("1.1") for line in text)


def test_one_file_holds_what_left_the_static_map_and_the_removed_objects_are_its_rows(tmp_path):
    art = MapArtifact(tmp_path)
    assert art.dynamic() is None and art.removed_objects() is None
    confirmed, split = _random_map(5, seed=1).arrays(), _random_map(4, seed=2).arrays()
    confirmed["label"][:] = 7  # an object the map confirmed and removed
    split["label"][:] = [3, 3, 0, 7]  # high-p_i Gaussians: two of another object, one unlabelled, one of object 7
    art.write_gaussian_rows(art.DYNAMIC, [confirmed, split])
    assert len(art.dynamic().means) == 9
    assert art.removed_objects() is None  # no object was confirmed: the rows are all high-p_i splits
    art.write_dynamic_objects([{"id": 7, "class": "unknown", "confirmed_keyframe": 2, "gaussians_removed": 5}])
    removed = art.removed_objects()
    assert removed.label.tolist() == [7] * 6
    np.testing.assert_array_equal(removed.means[:5], confirmed["means"])


def test_missing_artifacts_read_as_nothing_or_fail_in_one_line(tmp_path):
    with pytest.raises(DlreconError, match="run the track stage first"):
        TrackArtifact(tmp_path).trajectory()
    assert PrecomputeArtifact(tmp_path).objects() == {} and PrecomputeArtifact(tmp_path).labels(0) is None
    assert MapArtifact(tmp_path).dynamic_objects() == [] and MapArtifact(tmp_path).post(3) is None
    with pytest.raises(DlreconError, match="no Gaussian map"):
        newest_map(tmp_path)
    (tmp_path / "map").mkdir()
    _random_map().save(tmp_path / "map" / MapArtifact.GAUSSIANS)
    assert newest_map(tmp_path) == tmp_path / "map" / MapArtifact.GAUSSIANS
    (tmp_path / "refine").mkdir()
    _random_map().save(tmp_path / "refine" / RefineArtifact.GAUSSIANS)
    assert newest_map(tmp_path) == tmp_path / "refine" / RefineArtifact.GAUSSIANS
    (tmp_path / PrecomputeArtifact.OBJECTS).write_text("{not json")
    with pytest.raises(DlreconError, match="damaged"):
        PrecomputeArtifact(tmp_path).objects()


def test_every_stage_declares_its_artifacts():
    by_name = {s.name: s for s in STAGES}
    assert list(by_name) == list(ARTIFACTS)
    for name, stage in by_name.items():
        assert stage.outputs == ARTIFACTS[name].OUTPUTS
    assert by_name["track"].inputs == ("ingest", "precompute") and by_name["track"].optional == ("map",)
    assert by_name["export"].inputs == ("ingest", "precompute", "track", "map", "refine")


def test_no_artifact_file_name_is_spelled_outside_its_module():
    names = ["poses.npz", "gaussians.npz", "gaussians_dynamic.npz", "gt_poses.npz",
             "dynamic_objects.json", "keyframes.json", "frames.json", "intrinsics.json", "merges.json",
             "residuals.json", "object_probability.json", "manifest.json", "run.json", "edit.json",
             "frame.json", "map_3dgs.ply", "map_semantic.ply", "prob_post"]
    pattern = re.compile("|".join(re.escape(f'"{n}') for n in names))
    offenders = []
    for folder in ("dlrecon", "pipelines"):
        for path in sorted((REPO / folder).rglob("*.py")):
            if path.name == "artifacts.py" and path.parent.name == "io":
                continue
            for k, line in enumerate(path.read_text().splitlines(), 1):
                code = line.split("#", 1)[0]
                if pattern.search(code) and '"""' not in line:
                    offenders.append(f"{path.relative_to(REPO)}:{k}: {line.strip()}")
    assert not offenders, "\n".join(offenders)


def _loop_chain(calls, feedback_value):
    """ingest -> b -> c, where b reads c when it is there (the feedback loop of track and map, in miniature)."""
    from dlrecon.io.artifacts import Artifact

    class A(Artifact):
        STAGE, OUTPUTS = "ingest", ("value.txt",)

    class B(Artifact):
        STAGE, OUTPUTS = "b", ("value.txt",)

    class C(Artifact):
        STAGE, OUTPUTS = "c", ("value.txt",)

    def ingest(ctx):
        (ctx.out / "value.txt").write_text("a")

    def b(ctx):
        fed = ctx.read_optional(C)
        calls.append(("b", fed is not None))
        seen = (fed.folder / "value.txt").read_text() if fed is not None else "-"
        (ctx.out / "value.txt").write_text(f"b after {seen}")

    def c(ctx):
        (ctx.out / "value.txt").write_text(f"c{feedback_value[0]} of {(ctx.read(B).folder / 'value.txt').read_text()}")

    return [declare(A, (), ("ingest",), ingest), declare(B, (A,), ("track",), b, optional=(C,)),
            declare(C, (B,), ("map",), c)]


def test_an_optional_input_is_recorded_shown_and_never_makes_the_loop_stale(tmp_path, video):
    calls, value = [], [0]
    folder = RunFolder(tmp_path / "run", _loop_chain(calls, value))
    folder.create()
    folder.set_source(video)
    config = Config()
    with folder.lock():
        for stage in folder.stages:
            folder.run_stage(stage, config)
    assert folder.manifest("b")["optional_inputs"] == {"c": None}  # the first pass had no c to read
    c_first = folder.manifest("c")["id"]
    with folder.lock():  # a feedback round: b reads c, then c is made again from the new b
        folder.run_stage(folder.by_name["b"], config)
        assert folder.manifest("b")["optional_inputs"] == {"c": c_first}
        notes = {r.stage: r.extra for r in status_table(folder, config)}
        assert notes["b"] == {"c": f"read c {c_first}"}
        value[0] = 1
        folder.run_stage(folder.by_name["c"], config)
    assert calls == [("b", False), ("b", True)]
    assert [s.state for s in folder.states(config)] == ["done"] * 3  # the loop is not staleness
    notes = {r.stage: r.extra for r in status_table(folder, config)}
    assert notes["b"] == {"c": f"read c {c_first} (since made again)"}


def test_a_stage_reads_only_what_it_declares(tmp_path):
    ctx = StageContext(tmp_path, tmp_path / "out", Config(), {"ingest": tmp_path / "ingest"})
    with pytest.raises(DlreconError, match="not one of its inputs"):
        ctx.read(TrackArtifact)
    with pytest.raises(DlreconError, match="not one of its optional inputs"):
        ctx.read_optional(MapArtifact)
    assert isinstance(Stage("x", (), (), lambda c: None), Stage)  # the plain form stays for hand-made chains


def test_feedback_is_recorded_in_the_track_manifest_and_status(tmp_path, video, cli):
    run = tmp_path / "run"
    cli("process", video, "-o", run, "--feedback", "1", check=0, timeout=600)
    import json
    track = json.loads((run / "track" / "manifest.json").read_text())
    first_map = track["optional_inputs"]["map"]
    assert first_map is not None and track["summary"]["feedback_used"] > 0
    now = json.loads((run / "map" / "manifest.json").read_text())["id"]
    status = cli("status", run, check=0).stdout
    line = next(x for x in status.splitlines() if x.startswith("track"))
    assert f"read map {first_map}" in line
    assert ("since made again" in line) == (now != first_map)
    assert Path(run / "report.html").is_file()

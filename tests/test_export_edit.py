"""Scene editing: removing a class removes exactly its Gaussians; bad arguments are one-line errors."""

import hashlib
import json

import numpy as np
import pytest
from export_world import OBJECTS, make_run, make_world
from test_export_formats import random_map

from dlrecon.editing import EditRequest, select_gaussians
from dlrecon.errors import DlreconError
from dlrecon.export.ply import read_gaussian_ply
from dlrecon.io.gaussians import read_gaussians
from pipelines import cli


def test_select_by_class_label_and_keep():
    g = random_map(600)
    table = {"3": {"class": "chair"}, "7": {"class": "Chair"}, "12": {"class": "table"}}
    keep, summary = select_gaussians(g, table, EditRequest(remove_classes=["chair"]))
    np.testing.assert_array_equal(keep, ~np.isin(g.label, [3, 7]))  # class names match case-insensitively
    assert sorted(summary["removed"]) == ["3", "7"] and summary["kept"] == keep.sum()
    assert summary["removed"]["3"]["gaussians"] == (g.label == 3).sum()
    keep, _ = select_gaussians(g, table, EditRequest(remove_labels=[12], remove_classes=["chair"]))
    np.testing.assert_array_equal(keep, g.label == 0)
    keep, summary = select_gaussians(g, table, EditRequest(keep_labels=[12]))
    np.testing.assert_array_equal(keep, g.label == 12)
    assert sorted(summary["removed"]) == ["3", "7"] and summary["removed_unlabelled"] == (g.label == 0).sum()


@pytest.mark.parametrize("request_, message", [
    (EditRequest(), "edit needs at least one of"),
    (EditRequest(remove_labels=[5]), r"--remove-label 5: no object 5 in the map \(objects: 3 chair, 7 unknown, 12 table\)"),
    (EditRequest(keep_labels=[0]), "--keep-label 0: no object 0"),
    (EditRequest(remove_classes=["sofa"]), r"--remove-class sofa: no object of class 'sofa' in the map \(classes: chair, table, unknown\)"),
    (EditRequest(keep_labels=[3], remove_labels=[7]), "--keep-label cannot be combined"),
])
def test_select_errors(request_, message):
    g = random_map(300)
    with pytest.raises(DlreconError, match=message):
        select_gaussians(g, {"3": {"class": "chair"}, "12": {"class": "table"}}, request_)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("edit")
    (root / "source").mkdir()
    (root / "source" / "clip.mp4").write_bytes(b"stand-in")
    world = make_world(spacing=0.1, frames=4, width=64, height=48)
    folder, stages = make_run(root / "run", world, root / "source")
    return world, folder, stages


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_cli_remove_class_writes_a_new_version_beside_the_original(run, monkeypatch):
    world, folder, stages = run
    monkeypatch.setattr(cli, "STAGES", stages)
    original = folder.path / "map" / "gaussians.npz"
    before = _sha(original)
    assert cli.main(["-q", "edit", str(folder.path), "--remove-class", "chair", "--name", "no-chair",
                     "--format", "ply,objects"]) == 0
    out = folder.path / "edits" / "no-chair"
    edited = read_gaussians(out / "gaussians.npz")
    keep = world.gmap.label != 7
    for k, v in world.gmap.arrays().items():
        np.testing.assert_array_equal(getattr(edited, k), v[keep])
    assert _sha(original) == before
    back = read_gaussian_ply(out / "export" / "map_3dgs.ply")  # the run's frame (map.ply: levelled, +Y up)
    np.testing.assert_array_equal(back.means, world.gmap.means[keep])
    frame = json.loads((out / "export" / "frame.json").read_text())
    m = np.linalg.inv(next(v["file_from_world"] for k, v in frame["files"].items() if k.startswith("map.ply")))
    up = read_gaussian_ply(out / "export" / "map.ply").means
    np.testing.assert_allclose(up @ m[:3, :3].T + m[:3, 3], world.gmap.means[keep], atol=1e-5)
    assert not (out / "export" / "objects" / "0007_chair.ply").exists()
    assert (out / "export" / "objects" / "0003_table.ply").exists()
    record = json.loads((out / "edit.json").read_text())
    assert record["removed"] == {"7": {"class": "chair", "gaussians": int((~keep).sum())}}
    assert record["kept"] == keep.sum() and record["request"] == "remove-class chair"
    assert not list((folder.path / "edits").glob(".tmp-*"))


def test_cli_keep_label_and_timestamp_name(run, monkeypatch):
    world, folder, stages = run
    monkeypatch.setattr(cli, "STAGES", stages)
    assert cli.main(["-q", "edit", str(folder.path), "--keep-label", "3", "--keep-label", "7", "--format", "tum"]) == 0
    made = [p for p in (folder.path / "edits").iterdir() if p.name != "no-chair" and not p.name.startswith(".")]
    assert len(made) == 1
    edited = read_gaussians(made[0] / "gaussians.npz")
    assert set(np.unique(edited.label)) == {3, 7}
    assert len(edited) == np.isin(world.gmap.label, [3, 7]).sum()
    assert (made[0] / "export" / "trajectory.tum").is_file()


@pytest.mark.parametrize("args, message", [
    (["--remove-label", "42"], "--remove-label 42: no object 42 in the map (objects: 1 wall, 2 floor, 3 table, 7 chair)"),
    (["--remove-class", "sofa"], "--remove-class sofa: no object of class 'sofa' in the map (classes: chair, floor, table, wall)"),
    (["--remove-class", "person"], "--remove-class person: no object of class 'person' in the map"),
    (["--keep-label", "3", "--remove-class", "chair"], "--keep-label cannot be combined"),
    ([], "edit needs at least one of --remove-label, --remove-class, --keep-label"),
    (["--remove-label", "chair"], "argument --remove-label: invalid int value: 'chair'"),
    (["--remove-label", "3", "--name", "../up"], "--name '../up': use letters, digits"),
    (["--remove-label", "3", "--format", "fbx"], "--format: unknown format fbx"),
])
def test_cli_edit_errors_are_one_line(run, monkeypatch, capsys, args, message):
    _, folder, stages = run
    monkeypatch.setattr(cli, "STAGES", stages)
    try:
        rc = cli.main(["-q", "edit", str(folder.path), *args])
    except SystemExit as exc:  # argparse usage errors exit through Parser.error
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert message in err[0]
    assert "person" in OBJECTS["9"]["class"]  # in the object table, but pruned from the map


def test_cli_edit_never_overwrites(run, monkeypatch, capsys):
    _, folder, stages = run
    monkeypatch.setattr(cli, "STAGES", stages)
    assert cli.main(["-q", "edit", str(folder.path), "--remove-label", "3", "--name", "once", "--format", "tum"]) == 0
    stamp = _sha(folder.path / "edits" / "once" / "gaussians.npz")
    assert cli.main(["-q", "edit", str(folder.path), "--remove-label", "7", "--name", "once", "--format", "tum"]) == 2
    assert "exists already" in capsys.readouterr().err
    assert _sha(folder.path / "edits" / "once" / "gaussians.npz") == stamp


def test_cli_edit_needs_a_mapped_run(tmp_path, monkeypatch, capsys):
    from export_world import fake_stages

    from pipelines import export
    from pipelines.runner import RunFolder

    stages = fake_stages(make_world(spacing=0.2, frames=2, width=32, height=24))
    stages.append(export.make_stage(s.name for s in stages))
    monkeypatch.setattr(cli, "STAGES", stages)
    (tmp_path / "run").mkdir()
    RunFolder(tmp_path / "run", stages).set_source(tmp_path)
    assert cli.main(["-q", "edit", str(tmp_path / "run"), "--remove-label", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "edit needs stage ingest, which is missing" in err[0]

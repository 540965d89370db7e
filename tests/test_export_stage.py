"""The export stage on a run of a box room with known geometry: every format read back and checked against the map."""

import json
import re

import numpy as np
import pytest
import trimesh
from export_world import BOXES, box_distance, make_run, make_world, surface_distance

from dlrecon.config import Config
from dlrecon.export.colmap import read_colmap
from dlrecon.export.ply import read_gaussian_ply
from dlrecon.io.exr import read_exr
from dlrecon.io.tum import read_trajectory, write_trajectory
from pipelines import cli


def to_world(folder, group: str, points: np.ndarray) -> np.ndarray:
    """Points of an export file back in the run's frame, with the file_from_world that frame.json records."""
    frame = json.loads((folder.path / "export" / "frame.json").read_text())
    m = np.linalg.inv(np.asarray(frame["files"][group]["file_from_world"]))
    return np.asarray(points, np.float64) @ m[:3, :3].T + m[:3, 3]


PLY_GROUP, GLB_GROUP = "map.ply, map_semantic.ply, objects/, mesh/*.ply, mesh/*.obj", "mesh/*.glb"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    (root / "source").mkdir()
    (root / "source" / "clip.mp4").write_bytes(b"stand-in")
    world = make_world(spacing=0.06, frames=8, width=160, height=120)
    folder, stages = make_run(root / "run", world, root / "source")
    with folder.lock():
        manifest = folder.run_stage(stages[-1], Config())
    return world, folder, stages, manifest


def test_stage_writes_every_format(exported):
    _, folder, _, manifest = exported
    out = folder.path / "export"
    for f in ("map.ply", "map_3dgs.ply", "map_semantic.ply", "objects/objects.json", "mesh/mesh.ply",
              "mesh/mesh.obj", "mesh/mesh.glb", "colmap/sparse/0/images.bin", "trajectory.tum", "report.html"):
        assert (out / f).is_file(), f
    assert manifest["summary"]["formats"] == Config().export.formats
    assert set(manifest["summary"]["timings_s"]) >= {"ply", "mesh", "exr", "colmap", "tum", "render"}
    assert folder.state("export", Config()).state == "done"


def test_ply_equals_the_map(exported):
    world, folder, _, _ = exported
    back = read_gaussian_ply(folder.path / "export" / "map.ply")
    g = world.gmap
    # map.ply is in the levelled +Y-up frame (export.up=y): the box room's floor (y = +1.25, y down) at y = 0
    assert b"comment dlrecon up y" in (folder.path / "export" / "map.ply").read_bytes()[:1000]
    assert np.percentile(back.means[g.label == 2][:, 1], [1, 99]) == pytest.approx([0.0, 0.0], abs=2e-3)
    assert back.means[:, 1].max() == pytest.approx(2.5, abs=0.05)  # the ceiling, 2.5 above
    np.testing.assert_allclose(to_world(folder, PLY_GROUP, back.means), g.means, atol=1e-5)
    np.testing.assert_array_equal(back.log_scales, g.log_scales)
    np.testing.assert_array_equal(back.opacity_logits, g.opacity_logits)
    np.testing.assert_allclose(back.colors, g.colors, atol=1e-6)
    np.testing.assert_array_equal(back.prob, g.prob)
    np.testing.assert_array_equal(back.label, g.label)
    strict = read_gaussian_ply(folder.path / "export" / "map_3dgs.ply")  # the COLMAP model's (run's) frame
    np.testing.assert_array_equal(strict.means, g.means)
    np.testing.assert_array_equal(strict.quats, g.quats)


def test_object_plys_partition_the_labelled_gaussians(exported):
    world, folder, _, _ = exported
    out = folder.path / "export" / "objects"
    table = json.loads((out / "objects.json").read_text())
    assert {o["file"] for o in table} == {"0001_wall.ply", "0002_floor.ply", "0003_table.ply", "0007_chair.ply"}
    for o in table:
        part = read_gaussian_ply(out / o["file"])
        assert (part.label == o["id"]).all() and len(part) == (world.gmap.label == o["id"]).sum() == o["gaussians"]
        np.testing.assert_allclose(to_world(folder, PLY_GROUP, part.means), world.gmap.means[world.gmap.label == o["id"]],
                                   atol=1e-5)


def test_mesh_lies_on_the_true_surfaces(exported):
    _, folder, _, manifest = exported
    mesh = trimesh.load(folder.path / "export" / "mesh" / "mesh.ply")
    d = surface_distance(to_world(folder, PLY_GROUP, mesh.vertices))
    assert len(d) > 5000
    assert np.median(d) < 0.01 and np.percentile(d, 95) < 0.03, np.percentile(d, [50, 95, 99])
    # the other two formats hold the same surface
    for ext in ("obj", "glb"):
        other = trimesh.load(folder.path / "export" / "mesh" / f"mesh.{ext}", force="mesh")
        assert len(other.faces) == len(mesh.faces)
        assert abs(other.area - mesh.area) < 1e-3 * mesh.area
    assert manifest["summary"]["mesh_triangles"] == len(mesh.faces)


def test_object_meshes_from_label_renders(exported):
    _, folder, _, _ = exported
    mesh_dir = folder.path / "export" / "mesh"
    table = {o["id"]: o for o in json.loads((mesh_dir / "objects.json").read_text())}
    for oid in BOXES:
        assert oid in table
        m = trimesh.load(mesh_dir / table[oid]["files"][0])
        d = box_distance(to_world(folder, PLY_GROUP, m.vertices), oid)
        assert np.median(d) < 0.01 and np.percentile(d, 90) < 0.03, (oid, np.percentile(d, [50, 90]))


def test_keyframe_exrs_hold_p_ppost_and_depth(exported):
    world, folder, _, _ = exported
    exr_dir = folder.path / "export" / "exr"
    assert sorted(p.stem for p in exr_dir.glob("*.exr")) == [f"{k:06d}" for k in world.keyframes]
    for k in world.keyframes:
        ch = read_exr(exr_dir / f"{k:06d}.exr")
        assert set(ch) == {"RGB", "P", "P_post", "Z", "opacity"}  # read_exr groups R, G, B into one [H, W, 3]
        np.testing.assert_array_equal(ch["P"], read_exr(folder.path / "track" / "prob" / f"{k:06d}.exr")["P"])
        np.testing.assert_array_equal(ch["P_post"], read_exr(folder.path / "map" / "prob_post" / f"{k:06d}.exr")["P"])
        # rendered depth, back-projected, lies on the room
        K = world.intrinsics
        z = ch["Z"]
        v, u = np.nonzero(z > 0)
        pc = np.stack([(u - K.cx) / K.fx * z[v, u], (v - K.cy) / K.fy * z[v, u], z[v, u]], 1)
        T = world.poses[k]
        assert np.median(surface_distance(pc @ T[:3, :3].T + T[:3, 3])) < 0.005


def test_colmap_has_the_poses_intrinsics_and_images(exported):
    world, folder, _, _ = exported
    root = folder.path / "export" / "colmap"
    model = read_colmap(root / "sparse" / "0")
    assert model.names == [f"{k:06d}.png" for k in world.keyframes]
    np.testing.assert_allclose(model.poses_c2w, world.poses[world.keyframes], atol=1e-9)
    k = world.intrinsics
    assert (model.intrinsics.fx, model.intrinsics.fy, model.intrinsics.cx, model.intrinsics.cy) == \
        pytest.approx((k.fx, k.fy, k.cx, k.cy))
    assert len(model.points) == len(world.gmap)  # fewer than colmap_max_points, all opaque
    for name in model.names:
        assert (root / "images" / name).read_bytes() == (folder.path / "ingest" / "frames" / name).read_bytes()


def test_tum_trajectory(exported):
    world, folder, _, _ = exported
    t, poses = read_trajectory(folder.path / "export" / "trajectory.tum")
    np.testing.assert_allclose(poses, world.poses, atol=1e-8)
    np.testing.assert_allclose(t, 1.0 + np.arange(len(world.poses)) / 10)
    _, kf = read_trajectory(folder.path / "export" / "trajectory_keyframes.tum")
    np.testing.assert_allclose(kf, world.poses[world.keyframes], atol=1e-8)


def _check_self_contained(html: str) -> None:
    assert "<img" in html
    srcs = re.findall(r'src="([^"]*)"', html)
    assert srcs and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert "http://" not in html and "https://" not in html and "<link" not in html
    assert not re.search(r"<script[^>]*\bsrc=", html)  # the 3D view's scripts are inline


def test_stage_report_is_self_contained_with_relative_links(exported):
    _, folder, _, _ = exported
    path = folder.path / "export" / "report.html"
    html = path.read_text()
    _check_self_contained(html)
    for title in ("Stages", "Trajectory", "ate_rmse_m", "estimate (aligned) against ground truth", "Keyframes", "Removed dynamic objects", "person", "map renders",
                  "pixel probability P_k", "rendered labels", "segment labels"):
        assert title in html, title
    hrefs = re.findall(r'href="([^"]*)"', html)
    assert "map.ply" in hrefs and "colmap/" in hrefs
    for href in hrefs:
        assert not href.startswith("/") and (path.parent / href).exists(), href


def test_independent_readers_open_every_export(exported, tmp_path):
    """tools/check_exports.py: plyfile, trimesh, Open3D, pygltflib (+Y up), pycolmap, OpenEXR and evo_ape against
    a ground truth in the export's clock, with no offset given to evo."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("check_exports", Path(__file__).parents[1] / "tools" / "check_exports.py")
    check_exports = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check_exports)
    world, folder, _, _ = exported
    gt = tmp_path / "gt"
    gt.mkdir()
    write_trajectory(gt / "groundtruth.txt", 1.0 + np.arange(len(world.poses)) / 10, world.poses)
    checks = check_exports.check_run(folder.path, gt)
    names = {name for _, name, _ in checks}
    assert {"plyfile map.ply", "plyfile map.ply upright (+Y up)", "open3d mesh.ply clean", "pygltflib mesh.glb +Y up",
            "pycolmap model", "OpenEXR channels", "evo_ape tum GT trajectory.tum -as"} <= names, names
    failed = [(name, detail) for ok, name, detail in checks if not ok]
    assert not failed, failed


def test_cli_export_report_and_formats(exported, monkeypatch, capsys):
    _, folder, stages, _ = exported
    monkeypatch.setattr(cli, "STAGES", stages)
    assert cli.main(["-q", "export", str(folder.path), "--format", "ply,tum"]) == 0
    out = folder.path / "export"
    assert (out / "map.ply").is_file() and (out / "trajectory.tum").is_file()
    assert not (out / "mesh").exists()  # the stage folder is replaced whole
    report = folder.path / "report.html"
    html = report.read_text()
    _check_self_contained(html)
    hrefs = re.findall(r'href="([^"]*)"', html)
    assert "export/map.ply" in hrefs
    assert all((report.parent / h).exists() for h in hrefs)
    assert "ply" in html and "export" in html
    assert cli.main(["-q", "export", str(folder.path), "--format", "ply,gltf"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--format: unknown format gltf" in err[0]
    assert cli.main(["-q", "report", str(folder.path)]) == 0
    assert (folder.path / "export" / "renders").is_dir()
    assert cli.main(["-q", "export", str(folder.path), "--format", "ply", "--set", "export.report_thumbnails=0"]) == 0
    assert not (folder.path / "export" / "renders").exists()
    # --up z: +Z up, the floor (label 2) at z = 0; saved in the run's config
    assert cli.main(["-q", "export", str(folder.path), "--format", "ply", "--up", "z"]) == 0
    assert b"comment dlrecon up z" in (out / "map.ply").read_bytes()[:1000]
    back = read_gaussian_ply(out / "map.ply")
    assert np.abs(back.means[back.label == 2][:, 2]).max() < 2e-3 and back.means[:, 2].max() == pytest.approx(2.5, abs=0.05)
    assert folder.load_config().export.up == "z"
    assert manifest_rendered(folder) == 0


def manifest_rendered(folder) -> int:
    return json.loads((folder.path / "export" / "manifest.json").read_text())["summary"]["rendered_views"]


"""Each export format on its own: PLY, COLMAP, EXR and TUM written and read back by independent readers."""

import numpy as np
import pytest
from plyfile import PlyData

from dlrecon.errors import DlreconError
from dlrecon.export.colmap import map_points, read_colmap, write_colmap
from dlrecon.export.exr import write_keyframe_exr
from dlrecon.export.objects import iter_objects, object_class, object_stem
from dlrecon.export.ply import SH_C0, STANDARD, read_gaussian_ply, rgb_to_sh, sh_to_rgb, write_gaussian_ply
from dlrecon.geometry.camera import Intrinsics
from dlrecon.io.exr import read_exr
from dlrecon.io.gaussians import GaussianArrays, read_gaussians, write_gaussians
from dlrecon.io.pictures import label_colors
from dlrecon.io.tum import read_trajectory, write_trajectory


def random_map(n=500, seed=0) -> GaussianArrays:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return GaussianArrays(means=rng.normal(size=(n, 3)) * 2, log_scales=rng.uniform(-5, -1, (n, 3)),
                       quats=q / np.linalg.norm(q, axis=1, keepdims=True), opacity_logits=rng.normal(size=n) * 3,
                       colors=rng.uniform(0, 1, (n, 3)), prob=rng.uniform(0, 1, n),
                       label=rng.choice([0, 3, 7, 12], n), created_kf=rng.integers(0, 9, n))


def random_poses(m, seed=1):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (m, 1, 1))
    T[:, :3, :3] = Rotation.random(m, random_state=seed).as_matrix()
    T[:, :3, 3] = rng.normal(size=(m, 3))
    return T


def test_sh_dc_known_answer():
    assert SH_C0 == pytest.approx(0.5 / np.sqrt(np.pi))
    np.testing.assert_allclose(rgb_to_sh([0.5, 1.0, 0.0]), [0.0, 0.5 / SH_C0, -0.5 / SH_C0], rtol=1e-6)
    np.testing.assert_allclose(sh_to_rgb(rgb_to_sh([0.2, 0.7, 0.9])), [0.2, 0.7, 0.9], atol=1e-6)


def test_gaussians_npz_round_trip_and_errors(tmp_path):
    g = random_map()
    write_gaussians(tmp_path / "g.npz", g)
    back = read_gaussians(tmp_path / "g.npz")
    for k, v in g.arrays().items():
        np.testing.assert_array_equal(getattr(back, k), v)
    assert back.label.dtype == np.int32
    np.savez(tmp_path / "bad.npz", means=np.zeros((3, 3)))
    with pytest.raises(DlreconError, match="lacks log_scales"):
        read_gaussians(tmp_path / "bad.npz")
    with pytest.raises(DlreconError, match="not found"):
        read_gaussians(tmp_path / "none.npz")


def test_ply_round_trip_with_plyfile_standard_names_only(tmp_path):
    g = random_map()
    write_gaussian_ply(tmp_path / "map.ply", g)
    ply = PlyData.read(str(tmp_path / "map.ply"))
    assert ply.byte_order == "<" and not ply.text
    v = ply["vertex"]
    assert [p.name for p in v.properties] == STANDARD + ["dyn_prob", "label"]
    assert all(p.val_dtype in ("f4", "float32", "float") for p in v.properties[:-1])
    # a 3DGS loader reads by name and ignores the rest
    xyz = np.stack([v[k] for k in "xyz"], 1)
    np.testing.assert_array_equal(xyz, g.means)
    np.testing.assert_array_equal(np.stack([v[f"scale_{i}"] for i in range(3)], 1), g.log_scales)
    np.testing.assert_array_equal(np.stack([v[f"rot_{i}"] for i in range(4)], 1), g.quats)
    np.testing.assert_array_equal(v["opacity"], g.opacity_logits)
    rgb = np.stack([v[f"f_dc_{i}"] for i in range(3)], 1) * SH_C0 + 0.5
    np.testing.assert_allclose(rgb, g.colors, atol=1e-6)
    assert all((v[f"f_rest_{i}"] == 0).all() for i in range(45))
    assert all((v[f"n{a}"] == 0).all() for a in "xyz")
    np.testing.assert_array_equal(v["label"], g.label)
    np.testing.assert_array_equal(v["dyn_prob"], g.prob)
    back = read_gaussian_ply(tmp_path / "map.ply")
    np.testing.assert_array_equal(back.label, g.label)
    np.testing.assert_allclose(back.colors, g.colors, atol=1e-6)


def test_ply_strict_layout_is_fixed_size_records(tmp_path):
    """Without extras every vertex is 62 float32 in the standard order (what record-copying viewers need)."""
    g = random_map(50)
    path = tmp_path / "map_3dgs.ply"
    write_gaussian_ply(path, g, extras=False)
    raw = path.read_bytes()
    body = raw[raw.index(b"end_header\n") + len(b"end_header\n"):]
    assert len(body) == 50 * 62 * 4
    records = np.frombuffer(body, "<f4").reshape(50, 62)
    np.testing.assert_array_equal(records[:, :3], g.means)
    np.testing.assert_array_equal(records[:, 54], g.opacity_logits)
    np.testing.assert_array_equal(records[:, 58:62], g.quats)
    assert read_gaussian_ply(path).label.sum() == 0


def test_ply_read_by_independent_readers(tmp_path):
    import open3d as o3d
    import trimesh

    g = random_map()
    write_gaussian_ply(tmp_path / "map.ply", g)
    pc = trimesh.load(tmp_path / "map.ply")
    np.testing.assert_allclose(np.asarray(pc.vertices), g.means, atol=1e-6)
    cloud = o3d.io.read_point_cloud(str(tmp_path / "map.ply"))
    np.testing.assert_allclose(np.asarray(cloud.points), g.means, atol=1e-6)


def test_semantic_colours_follow_labels():
    labels = np.array([0, 3, 3, 7, 12, 0])
    c = label_colors(labels)
    assert c.shape == (6, 3) and c.dtype == np.float32
    np.testing.assert_array_equal(c[1], c[2])
    np.testing.assert_array_equal(c[0], [0.5, 0.5, 0.5])
    assert len({tuple(x) for x in c[[1, 3, 4]]}) == 3
    np.testing.assert_array_equal(label_colors(np.array([[3]]))[0, 0], c[1])  # fixed: same id, same colour


def test_objects_split_and_names():
    g = random_map()
    objs = dict(iter_objects(g))
    assert sorted(objs) == [3, 7, 12]
    assert sum(m.sum() for m in objs.values()) == (g.label > 0).sum()
    table = {"7": {"class": "chair"}, "12": {"class": "potted plant"}}
    assert object_stem(7, object_class(table, 7)) == "0007_chair"
    assert object_stem(12, object_class(table, 12)) == "0012_potted-plant"
    assert object_stem(3, object_class(table, 3)) == "0003_unknown"


def test_colmap_round_trip(tmp_path):
    k = Intrinsics(300.0, 305.0, 159.5, 119.25, 320, 240)
    poses = random_poses(5)
    names = [f"{i:06d}.png" for i in range(5)]
    g = random_map(400)
    pts, cols = map_points(g, max_points=100, min_opacity=0.5)
    assert len(pts) == 100 and (g.opacity[np.isin(g.means[:, 0], pts[:, 0])] >= 0.5).all()
    images = []
    for n in names:
        images.append(tmp_path / n)
        images[-1].write_bytes(b"png" + n.encode())
    model = write_colmap(tmp_path / "colmap", k, names, poses, pts, cols, images)
    assert model == tmp_path / "colmap" / "sparse" / "0"
    for f in ("cameras", "images", "points3D"):
        assert (model / f"{f}.bin").is_file() and (model / f"{f}.txt").is_file()
    assert (tmp_path / "colmap" / "images" / names[2]).read_bytes() == images[2].read_bytes()
    for text in (False, True):
        back = read_colmap(model, text=text)
        assert back.names == names
        np.testing.assert_allclose(back.poses_c2w, poses, atol=1e-9)
        assert (back.intrinsics.fx, back.intrinsics.fy, back.intrinsics.cx, back.intrinsics.cy) == \
            pytest.approx((k.fx, k.fy, k.cx, k.cy))
        assert (back.intrinsics.width, back.intrinsics.height) == (320, 240)
        np.testing.assert_allclose(back.points, pts, atol=1e-6)
        np.testing.assert_array_equal(back.colors, cols)


def test_colmap_stores_world_to_camera_and_half_pixel_centres(tmp_path):
    """The text model's numbers, by hand: COLMAP's t is world-to-camera, its principal point is at +0.5."""
    import pycolmap

    k = Intrinsics(100.0, 100.0, 31.5, 23.5, 64, 48)
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 2.0, 3.0]  # camera at (1, 2, 3), axes aligned with the world
    model = write_colmap(tmp_path, k, ["a.png"], pose[None], np.zeros((1, 3)), np.zeros((1, 3), np.uint8))
    rec = pycolmap.Reconstruction(str(model))
    img = rec.images[1]
    np.testing.assert_allclose(img.cam_from_world().translation, [-1.0, -2.0, -3.0])
    np.testing.assert_allclose(img.projection_center(), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(rec.cameras[1].params, [100.0, 100.0, 32.0, 24.0])
    # the image centre projects to the principal point in COLMAP's pixel convention
    np.testing.assert_allclose(rec.cameras[1].img_from_cam(np.array([0.0, 0.0, 1.0])), [32.0, 24.0])


def test_colmap_read_errors(tmp_path):
    with pytest.raises(DlreconError, match="not found"):
        read_colmap(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DlreconError, match="cannot read COLMAP model"):
        read_colmap(tmp_path / "empty")


def test_keyframe_exr_round_trips_exactly(tmp_path):
    rng = np.random.default_rng(3)
    planes = {"P": rng.uniform(0, 1, (37, 53)).astype(np.float32),
              "P_post": rng.uniform(0, 1, (37, 53)).astype(np.float32),
              "Z": rng.uniform(0.1, 20, (37, 53)).astype(np.float32)}
    planes["Z"][0, 0] = 0.0
    names = write_keyframe_exr(tmp_path / "k.exr", planes["P"], planes["P_post"], planes["Z"])
    assert names == ["P", "P_post", "Z"]
    back = read_exr(tmp_path / "k.exr")
    assert sorted(back) == ["P", "P_post", "Z"]
    for name, plane in planes.items():
        assert back[name].dtype == np.float32
        np.testing.assert_array_equal(back[name], plane)
    assert write_keyframe_exr(tmp_path / "z.exr", None, None, planes["Z"]) == ["Z"]


def test_tum_round_trip(tmp_path):
    poses = random_poses(6)
    stamps = np.arange(6) * 0.1 + 3.0
    write_trajectory(tmp_path / "t.tum", stamps, poses)
    t, back = read_trajectory(tmp_path / "t.tum")
    np.testing.assert_allclose(t, stamps)
    np.testing.assert_allclose(back, poses, atol=1e-8)

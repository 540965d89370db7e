"""The generator's ground truth agrees with itself: depth, poses, intrinsics, labels, clean plates."""

import json

import cv2
import numpy as np
import pytest

from dlrecon.io.tum import read_file_list, read_trajectory
from dlrecon.scenes import build_scene, points_inside_dynamic, render_view, write_scene
from dlrecon.scenes.dynamic import dynamic_records
from dlrecon.scenes.layout import ROOM_HI, ROOM_LO

W, H = 160, 120


@pytest.fixture(scope="module")
def scene():
    return build_scene("moved_box", W, H, frames=30, fps=15, seed=3)


@pytest.fixture(scope="module")
def views(scene):
    return {i: render_view(scene, i) for i in (0, 4, 12, 20)}


def backproject(depth, K, pose):
    v, u = np.mgrid[0:depth.shape[0], 0:depth.shape[1]].astype(float)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], -1).reshape(-1, 3)
    return cam @ pose[:3, :3].T + pose[:3, 3]


def project(points, K, pose):
    cam = (points - pose[:3, 3]) @ pose[:3, :3]
    return K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2], K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2], cam[:, 2]


def static_ids(scene):
    return [o.obj_id for o in scene.objects.values() if o.motion == "static"]


@pytest.mark.parametrize("a,b", [(0, 4), (4, 12)])
def test_reprojection_lands_on_same_colour(scene, views, a, b):
    va, vb = views[a], views[b]
    pa, pb = scene.camera(a), scene.camera(b)
    pts = backproject(va.depth.astype(float), scene.K, pa)
    u, v, z = project(pts, scene.K, pb)
    ui, vi = np.round(u).astype(int), np.round(v).astype(int)
    ok = (ui >= 2) & (ui < W - 2) & (vi >= 2) & (vi < H - 2) & ~va.dynamic_cover.reshape(-1)
    # visible in b: the reprojected depth matches b's depth (not occluded), no mover there
    ok[ok] &= np.abs(vb.depth[vi[ok], ui[ok]] - z[ok]) < 0.01 * z[ok]
    ok[ok] &= ~vb.dynamic_cover[vi[ok], ui[ok]]
    assert ok.sum() > 0.3 * W * H
    src = va.rgb.reshape(-1, 3)[ok]
    warped = cv2.remap(vb.rgb, u.reshape(H, W).astype(np.float32), v.reshape(H, W).astype(np.float32),
                       cv2.INTER_LINEAR).reshape(-1, 3)[ok]
    err = np.abs(src - warped).mean(1)
    # a wrong pose (2 cm off) must do clearly worse: the textures carry the signal
    pb_wrong = pb.copy()
    pb_wrong[:3, 3] += [0.02, 0.0, 0.0]
    uw, vw, _ = project(pts, scene.K, pb_wrong)
    wrong = cv2.remap(vb.rgb, uw.reshape(H, W).astype(np.float32), vw.reshape(H, W).astype(np.float32),
                      cv2.INTER_LINEAR).reshape(-1, 3)[ok]
    err_wrong = np.abs(src - wrong).mean(1)
    assert np.median(err) < 0.02
    assert np.median(err_wrong) > 1.5 * np.median(err)


def test_labels_agree_with_depth(scene, views):
    view = views[4]
    pts = backproject(view.depth.astype(float), scene.K, scene.camera(4)).reshape(H, W, 3)
    room = scene.static_prims[0]
    planes = [(0, ROOM_LO[0]), (0, ROOM_HI[0]), (1, ROOM_LO[1]), (1, ROOM_HI[1]), (2, ROOM_LO[2]), (2, ROOM_HI[2])]
    seen = 0
    for oid, (axis, value) in zip(room.ids, planes):
        m = view.labels == oid
        if m.sum() > 20:
            seen += 1
            assert np.abs(pts[m][:, axis] - value).max() < 2e-3  # a wall label sits on its wall plane
    assert seen >= 3
    # strong depth jumps between neighbours come with a change of instance id (self-occlusion aside)
    d, lab = view.depth, view.labels.astype(int)
    jump = np.abs(np.diff(d, axis=1)) > 0.15 * np.minimum(d[:, 1:], d[:, :-1])
    change = np.diff(lab, axis=1) != 0
    assert jump.sum() > 20
    assert (jump & change).sum() / jump.sum() > 0.8
    assert view.labels.min() > 0 and view.depth.min() > 0  # a closed room: every ray hits


def test_clean_plates_equal_frames_without_movers(scene, views):
    for view in views.values():
        free = ~view.dynamic_cover
        np.testing.assert_array_equal(view.rgb[free], view.clean[free])
    assert any((np.abs(v.rgb - v.clean).max(-1) > 0.05).sum() > 50 for v in views.values())


def test_points_inside_dynamic(scene, views):
    data = dynamic_records(scene)
    movers = [o.obj_id for o in scene.objects.values() if o.motion != "static"]
    view = views[12]
    pts = backproject(view.depth.astype(float), scene.K, scene.camera(12))
    on_mover = np.isin(view.labels.reshape(-1), movers)
    assert on_mover.sum() > 20
    assert points_inside_dynamic(pts[on_mover], data, frame=12, margin=0.01).mean() > 0.99
    static_pts = pts[np.isin(view.labels.reshape(-1), static_ids(scene)) & ~view.dynamic_cover.reshape(-1)]
    assert points_inside_dynamic(static_pts, data, frame=12, margin=0.01).mean() < 0.01
    # over the whole sequence more space is swept than at one frame
    assert points_inside_dynamic(static_pts, data).sum() >= points_inside_dynamic(static_pts, data, frame=12).sum()


def test_written_folder_and_determinism(tmp_path):
    kw = dict(width=48, height=36, frames=4, fps=15.0, workers=1)
    s = write_scene(tmp_path / "a", "moved_box", seed=5, **kw)
    write_scene(tmp_path / "b", "moved_box", seed=5, **kw)
    write_scene(tmp_path / "c", "moved_box", seed=6, **kw)
    a = tmp_path / "a"
    for sub in ("rgb", "depth", "labels", "clean"):
        names = sorted(p.name for p in (a / sub).iterdir())
        assert names == [f"{i:06d}.png" for i in range(4)]
        for n in names:
            assert (a / sub / n).read_bytes() == (tmp_path / "b" / sub / n).read_bytes(), (sub, n)
    assert (a / "rgb/000000.png").read_bytes() != (tmp_path / "c/rgb/000000.png").read_bytes()
    rgb_list = read_file_list(a / "rgb.txt")
    assert [t for t, _ in rgb_list] == pytest.approx([1.0 + i / 15 for i in range(4)], abs=1e-6)
    stamps, poses = read_trajectory(a / "groundtruth.txt")
    np.testing.assert_allclose(poses, np.stack([s.camera(i) for i in range(4)]), atol=1e-6)
    calib = json.loads((a / "calibration.json").read_text())
    assert calib["depth_factor"] == 5000 and calib["width"] == 48 and calib["fx"] == pytest.approx(s.K[0, 0])
    objects = json.loads((a / "objects.json").read_text())
    motions = [o["motion"] for o in objects.values()]
    assert motions.count("moved") == 1 and motions.count("moving") == 1
    depth = cv2.imread(str(a / "depth/000000.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16
    np.testing.assert_allclose(depth / 5000.0, render_view(s, 0).depth, atol=1.1e-4)
    labels = cv2.imread(str(a / "labels/000000.png"), cv2.IMREAD_UNCHANGED)
    assert labels.dtype == np.uint16 and set(np.unique(labels)) <= {int(k) for k in objects}
    # same noise on frame and clean plate: identical bytes wherever no mover is
    v = render_view(s, 0)
    rgb = cv2.imread(str(a / "rgb/000000.png"))
    clean = cv2.imread(str(a / "clean/000000.png"))
    np.testing.assert_array_equal(rgb[~v.dynamic_cover], clean[~v.dynamic_cover])
    cap = cv2.VideoCapture(str(a / "video.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 4
    dyn = json.loads((a / "dynamic_poses.json").read_text())
    assert len(dyn["timestamps"]) == 4 and all(len(o["frames"]) == 4 for o in dyn["objects"].values())


def test_presets_and_camera_motion():
    static = build_scene("static", 32, 24, frames=10)
    assert not static.movers
    crowd = build_scene("crowd", 32, 24, frames=10)
    assert sum(o.cls == "person" for o in crowd.objects.values()) >= 4
    poses = np.stack([static.camera(i) for i in range(10)])
    travel = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum()
    assert 2.0 < travel < 4.0
    fwd = poses[:, :3, 2]
    yaw = np.degrees(np.arctan2(fwd[:, 1], fwd[:, 0]))
    pitch = np.degrees(np.arcsin(fwd[:, 2]))
    assert np.ptp(yaw) > 20 and np.ptp(pitch) > 3
    hues = [static.static_prims[0].textures[k].image.mean((0, 1)) for k in range(6)]
    assert len({tuple(np.round(h, 3)) for h in hues}) == 6

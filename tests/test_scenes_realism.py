"""The generator's camera effects, paths, field of view and second world, and ingest's undistortion."""

import dataclasses
import hashlib
import json

import cv2
import numpy as np
import pytest

from dlrecon.config import Config
from dlrecon.io.frames import FrameSet, write_frameset
from dlrecon.io.sources import open_source
from dlrecon.scenes import (
    LEVELS,
    CameraEffects,
    build_scene,
    effects_for,
    points_inside_dynamic,
    render_view,
    write_scene,
)
from dlrecon.scenes.dynamic import dynamic_records
from dlrecon.scenes.layout import ROOM_HI, ROOM_LO, intrinsics
from dlrecon.scenes.realism import distort_normalized, distort_pixels, undistort_normalized
from dlrecon.scenes.render import SUB_OFFSETS, _render_rays, camera_directions, sensor_noise, to_uint8
from dlrecon.scenes.writer import camera_images

LEVEL2 = LEVELS[2]
# every effect of level 2 alone: (field, value)
SINGLE = [("blur", LEVEL2.blur), ("rolling_shutter", LEVEL2.rolling_shutter), ("distortion", LEVEL2.distortion),
          ("vignetting", LEVEL2.vignetting), ("exposure_drift", LEVEL2.exposure_drift), ("wb_drift", LEVEL2.wb_drift),
          ("noise", LEVEL2.noise)]


def original_frame(scene, i):
    view = render_view(scene, i)
    noise = sensor_noise(scene.seed, i, scene.height, scene.width)
    return to_uint8(view.rgb + noise), to_uint8(view.clean + noise)


def test_realism0_room_unchanged():
    """Pixels, labels, depth and poses of a tiny room scene hash to what the generator gave before the realism
    levels, worlds and paths were added (computed with that code)."""
    h = hashlib.sha256()
    for preset in ("moved_box", "crowd"):
        s = build_scene(preset, 48, 36, frames=3, fps=15.0, seed=5)
        for i in range(3):
            v = render_view(s, i)
            rgb, clean = original_frame(s, i)
            for a in (rgb, clean, v.labels, np.round(v.depth * 5000).astype(np.uint16)):
                h.update(np.ascontiguousarray(a).tobytes())
        h.update(np.round(np.stack([s.camera(i) for i in range(3)]), 9).tobytes())
    assert h.hexdigest() == "e5bdd61753dbd066752762ae6de037622149a9af1281586ba0de1b2000a90598"


def test_lens_model_round_trips():
    K = build_scene("static", 160, 120, frames=2).K
    dist = LEVEL2.distortion
    v, u = np.mgrid[0:120:7, 0:160:7].astype(np.float64)
    uv = np.stack([u.ravel(), v.ravel()], 1)
    d = distort_pixels(uv, K, dist)
    assert np.abs(d - uv).max() > 2.0  # the lens moves the corners by pixels: the round trip means something
    back = cv2.undistortPoints(d.reshape(-1, 1, 2), K, np.array(dist), P=K).reshape(-1, 2)  # what ingest uses
    assert np.abs(back - uv).max() < 0.01
    x, y = (uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]
    xu, yu = undistort_normalized(*distort_normalized(x, y, dist), dist)  # the renderer's own inverse
    assert max(np.abs(xu - x).max(), np.abs(yu - y).max()) * K[0, 0] < 1e-3


def test_every_effect_switchable_and_off_is_realism0(tmp_path):
    scene = build_scene("moved_box", 48, 36, frames=8, fps=15.0, seed=2)
    i = 5
    base, _ = original_frame(scene, i)
    off = CameraEffects(**{**LEVEL2.to_dict(), **{f: (0.0, 0.0, 0.0, 0.0) if f == "distortion" else 0.0
                                                   for f, _ in SINGLE}, "h264_crf": None})
    assert not off.any
    for field, value in SINGLE:
        fx = dataclasses.replace(CameraEffects(), **{field: value})
        _, rgb, _ = camera_images(scene, i, fx)
        assert np.abs(rgb.astype(int) - base).mean() > 0.3, field
    kw = dict(width=48, height=36, frames=2, fps=15.0, seed=2, workers=1)
    write_scene(tmp_path / "r0", "moved_box", **kw)
    write_scene(tmp_path / "off", "moved_box", effects=effects_for(2, **{f: (0, 0, 0, 0) if f == "distortion" else 0
                                                                       for f, _ in SINGLE}, h264_crf=-1), **kw)
    files = sorted(p.relative_to(tmp_path / "r0") for p in (tmp_path / "r0").rglob("*") if p.is_file())
    for rel in files:
        if rel.name != "video.mp4":
            assert (tmp_path / "r0" / rel).read_bytes() == (tmp_path / "off" / rel).read_bytes(), rel
    write_scene(tmp_path / "h264", "moved_box", effects=effects_for(0, h264_crf=LEVEL2.h264_crf), **kw)
    assert json.loads((tmp_path / "h264/scene.json").read_text())["video_codec"].startswith("h264")
    cap = cv2.VideoCapture(str(tmp_path / "h264/video.mp4"))
    assert cap.get(cv2.CAP_PROP_FOURCC) != cv2.VideoCapture(str(tmp_path / "r0/video.mp4")).get(cv2.CAP_PROP_FOURCC)
    ok, frame = cap.read()
    assert ok and frame.shape == (36, 48, 3)


def test_clean_plates_aligned_under_all_effects():
    scene = build_scene("moved_box", 64, 48, frames=30, fps=15.0, seed=3)
    movers_seen = 0
    for i in (9, 14):
        view, rgb, clean = camera_images(scene, i, LEVEL2)
        free = ~view.dynamic_cover
        # before the photometric effects: the static scene is the same render; after: the same camera effects
        np.testing.assert_array_equal(view.rgb[free], view.clean[free])
        np.testing.assert_array_equal(rgb[free], clean[free])
        movers_seen += int((np.abs(rgb.astype(int) - clean).max(-1) > 12).sum() > 20)
        assert 0.05 < free.mean() < 0.999
    assert movers_seen == 2


def test_level2_renders_every_path():
    base = build_scene("walk", 32, 24, frames=4, fps=15.0, seed=1)
    for path in ("handheld", "walk", "fast"):
        scene = dataclasses.replace(base, path=path)  # the path changes only the camera
        view, rgb, _ = camera_images(scene, 2, dataclasses.replace(LEVEL2, rs_bands=6))  # fewer bands: quicker
        assert rgb.shape == (24, 32, 3) and view.labels.min() > 0 and view.depth.min() > 0


def test_paths_and_fov():
    n = 60
    arc = build_scene("static", 32, 24, frames=n, seed=4)
    assert build_scene("static", 32, 24, frames=n, seed=4, path="fast").path == "fast"
    scenes = {p: dataclasses.replace(arc, path=p) for p in ("arc", "handheld", "walk", "fast")}
    poses = {p: np.stack([s.camera(i) for i in range(n)]) for p, s in scenes.items()}
    np.testing.assert_allclose(poses["arc"], np.stack([arc.camera(i) for i in range(n)]))
    for p, ps in poses.items():
        assert np.all((ps[:, :3, 3] > ROOM_LO + 0.3) & (ps[:, :3, 3] < ROOM_HI - 0.3)), p
        np.testing.assert_allclose(np.einsum("nij,nkj->nik", ps[:, :3, :3], ps[:, :3, :3]), np.eye(3)[None] * np.ones((n, 1, 1)),
                                   atol=1e-9)

    def turn_deg(ps):  # per-frame rotation angle
        rel = np.einsum("nji,njk->nik", ps[:-1, :3, :3], ps[1:, :3, :3])
        return np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))

    def steps(ps):
        return np.linalg.norm(np.diff(ps[:, :3, 3], axis=0), axis=1)

    assert turn_deg(poses["fast"]).max() > 2.5 * turn_deg(poses["arc"]).max()
    assert steps(poses["fast"]).max() > 2.0 * steps(poses["arc"]).max()
    assert 0.003 < np.abs(poses["handheld"][:, :3, 3] - poses["arc"][:, :3, 3]).max() < 0.03
    assert np.ptp(poses["walk"][:, 2, 3] - poses["arc"][:, 2, 3]) > 0.02  # step bob
    k40 = build_scene("static", 32, 24, frames=2, fov_deg=40.0).K
    assert 2 * np.degrees(np.arctan(16.0 / k40[0, 0])) == pytest.approx(40.0)
    assert intrinsics(320, 240)[0, 0] == pytest.approx(256.0)  # the original camera


def test_ingest_undistorts_frames_depth_and_labels(tmp_path):
    W, H = 160, 120
    fx = effects_for(0, distortion=LEVEL2.distortion)
    scene = write_scene(tmp_path / "scene", "moved_box", W, H, 2, 15.0, seed=3, workers=1, video=False, effects=fx)
    calib = json.loads((tmp_path / "scene/calibration.json").read_text())
    assert [calib[k] for k in ("k1", "k2", "p1", "p2")] == list(LEVEL2.distortion)
    cfg = Config().ingest
    src = open_source(tmp_path / "scene", cfg.depth_factor, cfg.max_time_diff, cfg.fps)
    (tmp_path / "ing").mkdir()
    write_frameset(tmp_path / "ing", src, cfg)
    fs = FrameSet(tmp_path / "ing")
    k = fs.intrinsics
    np.testing.assert_allclose(k.K, scene.K)  # barrel distortion: the pinhole frames keep the calibration's K
    # known 3D points (ground-truth depth of the lens-free camera) land, through the generator's lens, where
    # ingest's undistortion samples the source for the pixel the ingested intrinsics project them to
    gt = render_view(scene, 1)
    v, u = np.mgrid[0:H:5, 0:W:5].astype(float)
    d = gt.depth[::5, ::5].astype(float)
    X = np.stack([(u - k.cx) / k.fx * d, (v - k.cy) / k.fy * d, d], -1).reshape(-1, 3)  # camera frame, metres
    p = np.stack([k.fx * X[:, 0] / X[:, 2] + k.cx, k.fy * X[:, 1] / X[:, 2] + k.cy], 1)
    q = distort_pixels(p, scene.K, LEVEL2.distortion)
    sampled = np.stack([src.undistortion.map_x[::5, ::5].ravel(), src.undistortion.map_y[::5, ::5].ravel()], 1)
    assert np.abs(sampled - q).max() < 0.01
    pinhole = render_view(scene, 1)  # the same camera without a lens: what the undistorted frame must be
    raw = render_view(scene, 1, effects=fx)

    def corner_shift(img_a, img_b):
        worst = 0.0
        for v0, u0 in ((4, 4), (4, W - 36), (H - 36, 4), (H - 36, W - 36)):
            a = cv2.cvtColor(np.float32(img_a[v0:v0 + 32, u0:u0 + 32]), cv2.COLOR_RGB2GRAY)
            b = cv2.cvtColor(np.float32(img_b[v0:v0 + 32, u0:u0 + 32]), cv2.COLOR_RGB2GRAY)
            (du, dv), _ = cv2.phaseCorrelate(np.float64(a), np.float64(b))
            worst = max(worst, float(np.hypot(du, dv)))
        return worst

    und = fs.rgb(1).astype(np.float32) / 255.0
    assert corner_shift(raw.rgb, pinhole.rgb) > 1.5  # the lens moves the corners
    assert corner_shift(und, pinhole.rgb) < 0.5  # undistorted with the written intrinsics: on the pinhole pixels
    lab = fs.label(1)
    assert (lab == pinhole.labels).mean() > 0.97
    depth = fs.depth(1)
    # the undistorted depth is the lens-free camera's (nearest neighbour: within a pixel's ray of it)
    same = lab == pinhole.labels
    rel = np.abs(depth - pinhole.depth)[same] / pinhole.depth[same]
    assert np.median(rel) < 2e-3 and np.mean(rel < 0.01) > 0.95
    clean = fs.clean(1).astype(np.float32) / 255.0
    free = ~pinhole.dynamic_cover
    assert np.abs(clean - und)[free].mean() < 0.01


def test_second_world_labels_agree_with_depth():
    scene = build_scene("moved_box", 96, 72, frames=30, fps=15.0, seed=7, world="hall")
    assert scene.world == "hall"
    classes = {o.cls for o in scene.objects.values()}
    assert {"column", "cart", "person", "box"} <= classes
    view = render_view(scene, 12)
    assert view.labels.min() > 0 and view.depth.min() > 0  # closed: every ray hits
    K, pose = scene.K, scene.camera(12)
    v, u = np.mgrid[0:72, 0:96].astype(float)
    d = view.depth.astype(float)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], -1).reshape(-1, 3)
    pts = cam @ pose[:3, :3].T + pose[:3, 3]
    lab = view.labels.reshape(-1)
    room = scene.static_prims[0]
    lo, hi = room.lo, room.hi
    planes = [(0, lo[0]), (0, hi[0]), (1, lo[1]), (1, hi[1]), (2, lo[2]), (2, hi[2])]
    seen = 0
    for oid, (axis, value) in zip(room.ids, planes):
        m = lab == oid
        if m.sum() > 20:
            seen += 1
            assert np.abs(pts[m][:, axis] - value).max() < 2e-3
    assert seen >= 3
    for prim in scene.static_prims[1:]:  # every other static pixel lies on the surface of the primitive it names
        m = lab == prim.obj_id
        if hasattr(prim, "contains") and m.any():
            near = np.zeros(m.sum(), bool)
            for p in scene.static_prims[1:]:
                if p.obj_id == prim.obj_id:
                    near |= p.contains(pts[m], margin=3e-3)
            assert near.mean() > 0.99
    jump = np.abs(np.diff(view.depth, axis=1)) > 0.15 * np.minimum(view.depth[:, 1:], view.depth[:, :-1])
    change = np.diff(view.labels.astype(int), axis=1) != 0
    assert jump.sum() > 10 and (jump & change).sum() / jump.sum() > 0.8
    movers = [o.obj_id for o in scene.objects.values() if o.motion != "static"]
    data = dynamic_records(scene)  # the cart's wheels are cylinders in dynamic_poses.json
    for i in (3, 12, 25):
        vi = render_view(scene, i)
        di = vi.depth.astype(float).reshape(-1)
        ci = np.stack([(u.ravel() - K[0, 2]) / K[0, 0] * di, (v.ravel() - K[1, 2]) / K[1, 1] * di, di], -1)
        pi = ci @ scene.camera(i)[:3, :3].T + scene.camera(i)[:3, 3]
        on = np.isin(vi.labels.reshape(-1), movers)
        if on.sum() > 20:
            assert points_inside_dynamic(pi[on], data, frame=i, margin=0.01).mean() > 0.99
    assert any(p["shape"] == "cylinder" for o in data["objects"].values() for p in o["frames"][0]["parts"])
    # the textures are not the room's: a world with its own look
    room_scene = build_scene("moved_box", 96, 72, frames=30, fps=15.0, seed=7)
    assert np.abs(render_view(room_scene, 12).rgb - view.rgb).mean() > 0.05


def test_rolling_shutter_and_blur_sample_the_right_instants():
    """Each row band is the camera at its readout instant; a blurred frame is the mean over its exposure."""
    scene = build_scene("static", 64, 48, frames=20, fps=15.0, seed=4)
    i = 9
    rs = render_view(scene, i, effects=effects_for(0, rolling_shutter=0.6, rs_bands=4))
    for b, (r0, r1) in enumerate(((0, 12), (36, 48))):
        tau = 0.6 * ((r0 + r1) / 2 / 48 - 0.5)
        at = render_view(scene, i, pose=scene.camera_at(i + tau))
        np.testing.assert_allclose(rs.depth[r0:r1], at.depth[r0:r1], rtol=1e-4)
        assert np.abs(rs.depth[r0:r1] - render_view(scene, i).depth[r0:r1]).max() > 1e-3  # not the global shutter
    fx = effects_for(0, blur=0.8, blur_samples=4)
    blurred = render_view(scene, i, effects=fx)
    # colour ray k: sub-pixel offset k % 4, instant (k + 1/2) / n - 1/2 of the exposure; the frame is their mean
    expected = np.zeros_like(blurred.rgb)
    for k in range(4):
        pose = scene.camera_at(i + 0.8 * ((k + 0.5) / 4 - 0.5))
        cam = camera_directions(scene.K, 64, 48, SUB_OFFSETS[1 + k:2 + k].astype(np.float64))
        col = _render_rays(scene, [], pose[:3, 3], cam @ pose[:3, :3].T.astype(np.float32), pose)[0]
        expected += col[0] / 4
    np.testing.assert_allclose(blurred.rgb, expected, atol=1e-5)
    assert np.abs(blurred.rgb - render_view(scene, i).rgb).mean() > 0.01
    np.testing.assert_allclose(blurred.depth, render_view(scene, i).depth, rtol=1e-4)  # depth: mid-exposure


def test_make_scene_cli_refuses_bad_effects(tmp_path, capsys):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("make_scene", Path(__file__).parents[1] / "tools" / "make_scene.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    for bad in (["--fov", "200"], ["--realism", "2", "--vignetting", "1.5"], ["--blur", "2"], ["--h264-crf", "99"]):
        assert tool.main([str(tmp_path / "out"), "--frames", "1", "--width", "16", "--height", "12", *bad]) == 2, bad
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1, err
    with pytest.raises(SystemExit):
        tool.main([str(tmp_path / "out"), "--distortion", "0.1,0.2"])

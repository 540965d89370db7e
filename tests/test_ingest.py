import json
import math

import cv2
import numpy as np
import pytest
from conftest import textured_frame, write_tum_folder, write_video

from dlrecon.config import Config, apply_overrides
from dlrecon.errors import DlreconError
from dlrecon.io.frames import FrameSet, working_size, write_frameset
from dlrecon.io.sources import open_source
from dlrecon.io.tum import associate


def ingest(src, out, *overrides):
    cfg = apply_overrides(Config(), list(overrides)).ingest
    source = open_source(src, cfg.depth_factor, cfg.max_time_diff, cfg.fps)
    out.mkdir()
    write_frameset(out, source, cfg)
    return FrameSet(out)


def test_video_round_trip(tmp_path):
    src = write_video(tmp_path / "v.mp4", 10, fps=12.5)
    fs = ingest(src, tmp_path / "out")
    assert (fs.count, fs.width, fs.height) == (10, 320, 240)
    np.testing.assert_allclose(fs.timestamps, np.arange(10) / 12.5)
    for i in (0, 9):  # mp4v is lossy: close, not equal
        assert np.abs(fs.rgb(i).astype(int) - textured_frame(i)).mean() < 6
    k = fs.intrinsics
    assert k.source == "fov-guess"
    assert math.isclose(2 * math.degrees(math.atan(0.5 * 320 / k.fx)), 65.0, rel_tol=1e-9)
    assert fs.depth(0) is None and fs.ground_truth() is None


def test_image_folder_selection_resize_and_user_intrinsics(tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(12):
        cv2.imwrite(str(folder / f"img{i}.png"), cv2.cvtColor(textured_frame(i), cv2.COLOR_RGB2BGR))
    fs = ingest(folder, tmp_path / "out", "ingest.start=2", "ingest.stride=3", "ingest.max_frames=3",
                "ingest.long_side=160", "ingest.intrinsics=[300,310,159.5,119.5]")
    assert (fs.count, fs.width, fs.height) == (3, 160, 120)
    assert fs.names == ["img2.png", "img5.png", "img8.png"]  # natural order, not img10 before img2
    expected = cv2.resize(textured_frame(5), (160, 120), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(fs.rgb(1), expected)
    k = fs.intrinsics
    assert k.source == "user"
    assert (k.fx, k.fy, k.cx, k.cy) == pytest.approx((150.0, 155.0, 79.5, 59.5))


def test_tum_folder_depth_ground_truth_and_calibration(tmp_path):
    src = write_tum_folder(tmp_path / "scene", n=6)
    fs = ingest(src, tmp_path / "out")
    assert fs.count == 6 and fs.has_depth
    d = fs.depth(3)
    assert d.dtype == np.float32 and d[0, 0] == 0.0
    np.testing.assert_allclose(d[1:, 1:], 1.3, rtol=1e-6)
    poses, valid = fs.ground_truth()
    assert valid.all()
    np.testing.assert_allclose(poses[:, 0, 3], 0.1 * np.arange(6))
    assert (fs.intrinsics.fx, fs.intrinsics.fy, fs.intrinsics.source) == (60.0, 61.0, "dataset")


def test_tum_published_intrinsics_by_sequence_name(tmp_path):
    src = write_tum_folder(tmp_path / "rgbd_dataset_freiburg1_xyz", n=2, calibration=False, width=64, height=48)
    fs = ingest(src, tmp_path / "out")
    assert fs.intrinsics.fx == pytest.approx(517.3 * 64 / 640)
    assert fs.intrinsics.cy == pytest.approx((255.3 + 0.5) * 48 / 480 - 0.5)


def test_associate_is_one_to_one_closest_first():
    a = np.array([1.0, 1.1, 1.2])
    b = np.array([1.101, 1.105, 1.5, 0.99])
    assert dict(zip(*associate(a, b, 0.02))) == {1: 0, 0: 3}


def test_working_size_never_upscales():
    assert working_size(1920, 1080, 640) == (640, 360)
    assert working_size(320, 240, 640) == (320, 240)


def _text_as_video(p):
    (p / "notes.mp4").write_text("hello")
    return p / "notes.mp4"


def _single_image(p):
    cv2.imwrite(str(p / "one.png"), textured_frame(0))
    return p / "one.png"


def _empty_video(p):
    w = cv2.VideoWriter(str(p / "empty.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10, (64, 48))
    w.release()
    return p / "empty.mp4"


@pytest.mark.parametrize("make, message", [
    (lambda p: p / "missing.mp4", "input not found"),
    (_text_as_video, "not a video"),
    (_single_image, "single image"),
    (_empty_video, "not a video|no frames"),
])
def test_bad_sources(tmp_path, make, message):
    with pytest.raises(DlreconError, match=message):
        open_source(make(tmp_path))


def test_image_folder_errors(tmp_path):
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    cv2.imwrite(str(mixed / "a.png"), textured_frame(0))
    cv2.imwrite(str(mixed / "b.png"), textured_frame(1, 64, 48))
    cfg = Config().ingest
    with pytest.raises(DlreconError, match="b.png is 64x48"):
        write_frameset(tmp_path / "o1", open_source(mixed), cfg)
    (mixed / "b.png").unlink()
    (mixed / "readme.txt").write_text("x")
    with pytest.raises(DlreconError, match="not an image: readme.txt"):
        open_source(mixed)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DlreconError, match="no images"):
        open_source(empty)


@pytest.mark.parametrize("line, message", [
    ("1.0 ../outside.png", "points outside the dataset folder"),
    ("1.0 /etc/passwd", "points outside"),
    ("1.0", "expected 'timestamp path'"),
    ("abc rgb/x.png", "is not a number"),
    ("1.0 rgb/missing.png", "does not exist"),
])
def test_broken_tum_lists(tmp_path, line, message):
    src = write_tum_folder(tmp_path / "scene", n=2)
    (tmp_path / "outside.png").write_bytes(b"")
    with open(src / "rgb.txt", "a") as f:
        f.write(line + "\n")
    with pytest.raises(DlreconError, match=message):
        open_source(src)


def test_broken_calibration_and_ground_truth(tmp_path):
    src = write_tum_folder(tmp_path / "scene", n=2)
    (src / "calibration.json").write_text("{\"fx\": 1}")
    with pytest.raises(DlreconError, match="calibration.json must be JSON"):
        open_source(src)
    (src / "calibration.json").unlink()
    (src / "groundtruth.txt").write_text("1.0 0 0 0 0 0 0\n")
    with pytest.raises(DlreconError, match="groundtruth.txt:1"):
        open_source(src)


def test_selection_that_keeps_nothing(tmp_path):
    src = write_video(tmp_path / "v.mp4", 4)
    with pytest.raises(DlreconError, match="keeps no frame"):
        ingest(src, tmp_path / "out", "ingest.start=10")


def test_calibration_distortion_is_undone_or_refused(tmp_path):
    src = write_tum_folder(tmp_path / "scene", n=2)
    calib = json.loads((src / "calibration.json").read_text())
    (src / "calibration.json").write_text(json.dumps({**calib, "k1": "strong"}))
    with pytest.raises(DlreconError, match="distortion"):
        open_source(src)
    (src / "calibration.json").write_text(json.dumps({**calib, "k1": float("nan")}))
    with pytest.raises(DlreconError, match="finite"):
        open_source(src)
    # pincushion: the calibration's K would leave undistorted pixels outside the source, so the pinhole
    # camera is OpenCV's optimal one, and every remapped pixel reads inside the image
    (src / "calibration.json").write_text(json.dumps({**calib, "k1": 0.2, "p1": 0.001}))
    fs = ingest(src, tmp_path / "out")
    u = open_source(src).undistortion
    assert u is not None and u.map_x.min() >= -0.5 and u.map_x.max() <= 63.5 and u.map_y.max() <= 47.5
    assert fs.intrinsics.fx > 60.0  # zoomed in: no invalid border
    assert fs.depth(1)[10:-10, 10:-10] == pytest.approx(1.1, rel=1e-6)  # depth remapped by nearest neighbour
    (src / "calibration.json").write_text(json.dumps({**calib, "k1": 0.0}))  # all zero: nothing to undo
    assert open_source(src).undistortion is None and ingest(src, tmp_path / "out2").intrinsics.fx == 60.0

"""Input sources: a video file, an image folder, or a TUM-layout RGB-D folder.

A TUM-layout folder has `rgb.txt` (and optionally `depth.txt`, `groundtruth.txt`,
`calibration.json`, and, for generated scenes, `labels/`, `clean/`, `objects.json`).
Every source yields `SourceFrame`s at its own resolution; ingest resizes them.
"""

from __future__ import annotations

import abc
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional

import cv2
import numpy as np

from dlrecon.errors import DlreconError
from dlrecon.geometry.camera import Intrinsics
from dlrecon.io.tum import associate, read_file_list, read_trajectory

# FFmpeg's own log lines ("moov atom not found") would break our one-line errors; a user may still turn them on.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

VIDEO_EXTENSIONS = {".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg"}
IMAGE_EXTENSIONS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}

# TUM RGB-D's published colour intrinsics (640x480), chosen by the sequence name.
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
TUM_DEFAULT_INTRINSICS = (525.0, 525.0, 319.5, 239.5)  # the ROS default TUM recommends for unknown sequences
BONN_INTRINSICS = (542.822841, 542.576870, 315.593520, 237.756098)


@dataclass
class SourceFrame:
    index: int                      # index in the source (before stride/start)
    timestamp: float                # seconds
    name: str                       # source file name or "frame_N"
    rgb: np.ndarray                 # uint8 [H, W, 3], RGB
    depth: Optional[np.ndarray] = None   # float32 [H, W] metres, 0 = none
    label: Optional[np.ndarray] = None   # uint16 [H, W]
    clean: Optional[np.ndarray] = None   # uint8 [H, W, 3], RGB clean plate


def natural_key(name: str) -> list:
    """Sort key so that frame2 < frame10."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def select_indices(count: int, start: int, end: Optional[int], stride: int, max_frames: Optional[int]) -> list[int]:
    """Source frame indices kept by the start / end / stride / max_frames options."""
    stop = count if end is None else min(end, count)
    indices = list(range(start, stop, stride))
    return indices[:max_frames] if max_frames is not None else indices


def read_image_rgb(path: Path) -> np.ndarray:
    """An 8-bit RGB image; a clear error when the file is not one."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DlreconError(f"cannot read image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_image_raw(path: Path) -> np.ndarray:
    """An image as stored (16-bit depth and label PNGs stay 16-bit)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DlreconError(f"cannot read image {path}")
    return img


class Source(abc.ABC):
    """What every source offers: frames at source resolution, and what it knows of the camera."""

    kind = "source"
    path: Path
    width: int
    height: int

    @abc.abstractmethod
    def count(self) -> int:
        """Number of frames in the source."""

    def intrinsics(self) -> Optional[Intrinsics]:
        return None

    def ground_truth(self) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """(timestamps [M], camera-to-world poses [M, 4, 4]) when the source has them."""
        return None

    def objects(self) -> Optional[dict]:
        return None

    def has_depth(self) -> bool:
        return False

    @abc.abstractmethod
    def frames(self, indices: list[int]) -> Iterator[SourceFrame]:
        """The frames at the given source indices, in order."""


class VideoSource(Source):
    kind = "video"

    def __init__(self, path: Path):
        self.path = path
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise DlreconError(f"{path} is not a video that OpenCV can read")
        ok, frame = cap.read()
        if not ok or frame is None:
            cap.release()
            raise DlreconError(f"video {path} has no frames")
        self.height, self.width = frame.shape[:2]
        fps = cap.get(cv2.CAP_PROP_FPS)
        self.fps = float(fps) if fps and np.isfinite(fps) and fps > 0 else 30.0
        self._count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        cap.release()

    def count(self) -> int:
        if self._count <= 0:  # some containers do not say: count by decoding
            cap = cv2.VideoCapture(str(self.path))
            n = 0
            while cap.grab():
                n += 1
            cap.release()
            self._count = n
        return self._count

    def frames(self, indices: list[int]) -> Iterator[SourceFrame]:
        wanted = set(indices)
        last = max(indices) if indices else -1
        cap = cv2.VideoCapture(str(self.path))
        try:
            i = 0
            while i <= last:
                if i in wanted:
                    ok, bgr = cap.read()
                    if not ok:
                        break
                    if bgr.shape[:2] != (self.height, self.width):
                        raise DlreconError(f"video {self.path}: frame {i} changes size to {bgr.shape[1]}x{bgr.shape[0]}")
                    yield SourceFrame(i, i / self.fps, f"frame_{i:06d}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
                elif not cap.grab():
                    break
                i += 1
        finally:
            cap.release()


class ImageFolderSource(Source):
    kind = "images"

    def __init__(self, path: Path, fps: float):
        self.path = path
        self.fps = fps
        files = sorted((p for p in path.iterdir() if not p.name.startswith(".")), key=lambda p: natural_key(p.name))
        others = [p.name for p in files if p.is_dir() or p.suffix.lower() not in IMAGE_EXTENSIONS]
        if others:
            raise DlreconError(f"image folder {path} holds something that is not an image: {others[0]}")
        if not files:
            raise DlreconError(f"image folder {path} holds no images")
        self.files = files
        first = read_image_rgb(files[0])
        self.height, self.width = first.shape[:2]

    def count(self) -> int:
        return len(self.files)

    def frames(self, indices: list[int]) -> Iterator[SourceFrame]:
        for i in indices:
            rgb = read_image_rgb(self.files[i])
            if rgb.shape[:2] != (self.height, self.width):
                raise DlreconError(f"image folder {self.path}: {self.files[i].name} is {rgb.shape[1]}x{rgb.shape[0]}, "
                                   f"the first image is {self.width}x{self.height}")
            yield SourceFrame(i, i / self.fps, self.files[i].name, rgb)


def _read_list(folder: Path, name: str) -> list[tuple[float, Path]]:
    """A TUM list file (`timestamp path` lines); paths must stay inside the folder and exist."""
    entries = []
    root = folder.resolve()
    for stamp, rel in read_file_list(folder / name):
        target = (folder / rel).resolve()
        if Path(rel).is_absolute() or not target.is_relative_to(root):
            raise DlreconError(f"{folder / name}: path '{rel}' points outside the dataset folder")
        if not target.is_file():
            raise DlreconError(f"{folder / name}: file '{rel}' does not exist")
        entries.append((stamp, target))
    if not entries:
        raise DlreconError(f"{folder / name} lists no files")
    return entries


DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3")  # OpenCV's radial-tangential model, in calibration.json


@dataclass
class Undistortion:
    """Undoes calibration.json's lens distortion: remap tables from the undistorted (pinhole) frame to the source.

    The pinhole camera keeps the calibration's K when every undistorted pixel sees inside the source image
    (barrel distortion), else it is OpenCV's optimal new matrix with no invalid pixels (alpha 0)."""

    coefficients: np.ndarray   # [5] k1 k2 p1 p2 k3
    intrinsics: Intrinsics     # of the undistorted frames, source resolution
    map_x: np.ndarray          # [H, W] float32 source column of each undistorted pixel
    map_y: np.ndarray          # [H, W] float32 source row

    @staticmethod
    def from_calibration(calib: dict, camera: Intrinsics, where: Path) -> "Optional[Undistortion]":
        try:
            coeffs = np.array([float(calib.get(k, 0.0)) for k in DISTORTION_KEYS])
        except (TypeError, ValueError):
            raise DlreconError(f"{where}: distortion {', '.join(DISTORTION_KEYS)} must be numbers") from None
        if not np.all(np.isfinite(coeffs)):
            raise DlreconError(f"{where}: distortion coefficients must be finite")
        if not np.any(coeffs):
            return None
        size = (camera.width, camera.height)
        K = camera.K
        map_x, map_y = cv2.initUndistortRectifyMap(K, coeffs, None, K, size, cv2.CV_32FC1)
        if not (map_x.min() >= 0 and map_y.min() >= 0 and map_x.max() <= size[0] - 1 and map_y.max() <= size[1] - 1):
            K, _ = cv2.getOptimalNewCameraMatrix(K, coeffs, size, 0.0, size)
            map_x, map_y = cv2.initUndistortRectifyMap(camera.K, coeffs, None, K, size, cv2.CV_32FC1)
        pinhole = Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), size[0], size[1],
                             camera.source)
        return Undistortion(coeffs, pinhole, map_x, map_y)

    def image(self, img: Optional[np.ndarray]) -> Optional[np.ndarray]:
        """Colour (frames, clean plates): bilinear."""
        if img is None:
            return None
        return cv2.remap(img, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def nearest(self, img: Optional[np.ndarray]) -> Optional[np.ndarray]:
        """Labels and depth: nearest neighbour, so no id or depth is blended across an edge."""
        if img is None:
            return None
        return cv2.remap(img, self.map_x, self.map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)


class TumSource(Source):
    kind = "tum"

    def __init__(self, path: Path, depth_factor: float, max_time_diff: float):
        self.path = path
        self.rgb = _read_list(path, "rgb.txt")
        self.depth_factor = depth_factor
        self.calibration = None
        calib = path / "calibration.json"
        if calib.exists():
            try:
                self.calibration = json.loads(calib.read_text())
                for key in ("fx", "fy", "cx", "cy"):
                    float(self.calibration[key])
            except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                raise DlreconError(f"{calib} must be JSON with fx, fy, cx, cy (and width, height, depth_factor)") from None
            self.depth_factor = float(self.calibration.get("depth_factor", depth_factor))
        self.depth_of: dict[int, Path] = {}
        if (path / "depth.txt").exists():
            depth = _read_list(path, "depth.txt")
            ia, ib = associate(np.array([t for t, _ in self.rgb]), np.array([t for t, _ in depth]), max_time_diff)
            self.depth_of = {int(i): depth[j][1] for i, j in zip(ia, ib)}
            if not self.depth_of:
                raise DlreconError(f"{path}: no depth image lies within {max_time_diff} s of an rgb image")
        self._gt = None
        if (path / "groundtruth.txt").exists():
            self._gt = read_trajectory(path / "groundtruth.txt")
        first = read_image_rgb(self.rgb[0][1])
        self.height, self.width = first.shape[:2]
        self.undistortion = None
        if self.calibration is not None:
            self.undistortion = Undistortion.from_calibration(self.calibration, self._calibrated_intrinsics(), calib)

    def count(self) -> int:
        return len(self.rgb)

    def has_depth(self) -> bool:
        return bool(self.depth_of)

    def _calibrated_intrinsics(self) -> Intrinsics:
        """calibration.json's camera at the source resolution."""
        c = self.calibration
        intr = Intrinsics(float(c["fx"]), float(c["fy"]), float(c["cx"]), float(c["cy"]),
                          int(c.get("width", self.width)), int(c.get("height", self.height)), "dataset")
        return intr.scaled(self.width, self.height) if (intr.width, intr.height) != (self.width, self.height) else intr

    def intrinsics(self) -> Intrinsics:
        if self.undistortion is not None:
            return self.undistortion.intrinsics  # the pinhole camera of the undistorted frames
        if self.calibration is not None:
            intr = self._calibrated_intrinsics()
        else:
            name = self.path.resolve().name.lower()
            values = next((v for key, v in TUM_INTRINSICS.items() if key in name),
                          BONN_INTRINSICS if "bonn" in name else TUM_DEFAULT_INTRINSICS)
            intr = Intrinsics(*values, 640, 480, "dataset")
        if (intr.width, intr.height) != (self.width, self.height):
            intr = intr.scaled(self.width, self.height)
        return intr

    def ground_truth(self):
        return self._gt

    def objects(self) -> Optional[dict]:
        f = self.path / "objects.json"
        return json.loads(f.read_text()) if f.exists() else None

    def frames(self, indices: list[int]) -> Iterator[SourceFrame]:
        labels_dir, clean_dir = self.path / "labels", self.path / "clean"
        for i in indices:
            stamp, rgb_path = self.rgb[i]
            rgb = read_image_rgb(rgb_path)
            if rgb.shape[:2] != (self.height, self.width):
                raise DlreconError(f"{rgb_path} is {rgb.shape[1]}x{rgb.shape[0]}, the first image is {self.width}x{self.height}")
            depth = None
            if i in self.depth_of:
                raw = read_image_raw(self.depth_of[i])
                if raw.ndim != 2 or raw.shape != (self.height, self.width):
                    raise DlreconError(f"depth image {self.depth_of[i]} must be single-channel {self.width}x{self.height}")
                depth = raw.astype(np.float32) / self.depth_factor
            elif self.depth_of:
                depth = np.zeros((self.height, self.width), np.float32)  # this frame has no depth: all missing
            stem = rgb_path.stem
            label = clean = None
            if labels_dir.is_dir():
                lp = labels_dir / f"{stem}.png"
                if lp.exists():
                    label = read_image_raw(lp).astype(np.uint16)
            if clean_dir.is_dir():
                cands = [p for p in (clean_dir / f"{stem}.png", clean_dir / f"{stem}.jpg") if p.exists()]
                if cands:
                    clean = read_image_rgb(cands[0])
            if self.undistortion is not None:
                u = self.undistortion
                rgb, clean = u.image(rgb), u.image(clean)
                depth, label = u.nearest(depth), u.nearest(label)
            yield SourceFrame(i, stamp, rgb_path.name, rgb, depth, label, clean)


def open_source(path: Path, depth_factor: float = 5000.0, max_time_diff: float = 0.02, fps: float = 30.0) -> Source:
    """Open a video file, an image folder or a TUM-layout folder; a one-line error for anything else."""
    path = Path(path)
    if not path.exists():
        raise DlreconError(f"input not found: {path}")
    if path.is_file():
        if path.suffix.lower() in IMAGE_EXTENSIONS:
            raise DlreconError(f"{path} is a single image; point dlrecon at the folder of images instead")
        return VideoSource(path)
    if (path / "rgb.txt").exists():
        return TumSource(path, depth_factor, max_time_diff)
    return ImageFolderSource(path, fps)

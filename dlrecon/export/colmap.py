"""A COLMAP sparse model of the run: one pinhole camera, the registered images, points from the map.

Layout (what COLMAP-based trainers such as 3DGS expect):
`FOLDER/images/NAME.png` and `FOLDER/sparse/0/{cameras,images,points3D,rigs,frames}.{bin,txt}`.
COLMAP stores world-to-camera poses and puts pixel centres at +0.5 (the
image spans [0, W] x [0, H]), while dlrecon's intrinsics put them at integers:
the principal point is shifted by half a pixel on the way in and out.
The 3D points carry no tracks (no 2D observations): they are the map's
Gaussian centres with their colours, an initialisation for a trainer.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import pycolmap

from dlrecon.errors import DlreconError
from dlrecon.geometry.camera import Intrinsics
from dlrecon.io.gaussians import GaussianArrays

CAMERA_ID = 1


@dataclass
class ColmapModel:
    """What a COLMAP sparse model holds, in dlrecon conventions."""

    intrinsics: Intrinsics  # OpenCV convention (pixel centres at integers)
    names: list[str]        # image names, in image-id order
    poses_c2w: np.ndarray   # [M, 4, 4] camera-to-world, same order as names
    points: np.ndarray      # [P, 3] float64 world
    colors: np.ndarray      # [P, 3] uint8 RGB


def map_points(gmap: GaussianArrays, max_points: int, min_opacity: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Centres [P, 3] and uint8 colours [P, 3] of up to `max_points` Gaussians at least `min_opacity` opaque."""
    idx = np.flatnonzero(gmap.opacity >= min_opacity)
    if len(idx) > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(idx, max_points, replace=False))
    colors = np.round(np.clip(gmap.colors[idx], 0.0, 1.0) * 255).astype(np.uint8)
    return gmap.means[idx].astype(np.float64), colors


def build_reconstruction(intrinsics: Intrinsics, names: Sequence[str], poses_c2w: np.ndarray,
                         points: np.ndarray, colors: np.ndarray) -> pycolmap.Reconstruction:
    """A pycolmap Reconstruction: camera 1 (PINHOLE), images 1..M with trivial rig frames, points without tracks."""
    poses_c2w = np.asarray(poses_c2w, np.float64)
    assert poses_c2w.ndim == 3 and poses_c2w.shape[1:] == (4, 4), f"poses_c2w: expected [M,4,4], got {poses_c2w.shape}"
    assert len(names) == len(poses_c2w), f"{len(names)} names for {len(poses_c2w)} poses"
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(CAMERA_ID, "PINHOLE", float(intrinsics.fx),
                                                 int(intrinsics.width), int(intrinsics.height))
    cam.params = [intrinsics.fx, intrinsics.fy, intrinsics.cx + 0.5, intrinsics.cy + 0.5]
    rec.add_camera_with_trivial_rig(cam)
    for image_id, (name, c2w) in enumerate(zip(names, poses_c2w), start=1):
        w2c = np.linalg.inv(c2w)
        # Image.cam_from_world is read-only in pycolmap 4: the pose goes in through the image's trivial frame
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(w2c[:3, :3]), w2c[:3, 3])
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=CAMERA_ID, image_id=image_id),
                                         cam_from_world)
    empty = pycolmap.Track()
    for xyz, rgb in zip(np.asarray(points, np.float64), np.asarray(colors, np.uint8)):
        rec.add_point3D(xyz, empty, rgb)
    return rec


def write_colmap(folder: Path, intrinsics: Intrinsics, names: Sequence[str], poses_c2w: np.ndarray,
                 points: np.ndarray, colors: np.ndarray, image_files: Optional[Sequence[Path]] = None) -> Path:
    """Write the model (binary and text) to folder/sparse/0 and copy `image_files` to folder/images/NAME.

    Returns the model folder.
    """
    folder = Path(folder)
    model = folder / "sparse" / "0"
    model.mkdir(parents=True, exist_ok=True)
    rec = build_reconstruction(intrinsics, names, poses_c2w, points, colors)
    rec.write_binary(str(model))
    rec.write_text(str(model))
    if image_files is not None:
        assert len(image_files) == len(names), f"{len(image_files)} image files for {len(names)} names"
        (folder / "images").mkdir(exist_ok=True)
        for name, src in zip(names, image_files):
            shutil.copyfile(src, folder / "images" / name)
    return model


def read_colmap(model: Path, text: bool = False) -> ColmapModel:
    """Read a sparse model folder (binary, or text with `text=True`) back into dlrecon conventions."""
    model = Path(model)
    if not model.is_dir():
        raise DlreconError(f"COLMAP model folder not found: {model}")
    rec = pycolmap.Reconstruction()
    try:
        rec.read_text(str(model)) if text else rec.read_binary(str(model))
    except Exception as exc:  # pycolmap raises bare RuntimeError/ValueError with C++ messages
        raise DlreconError(f"cannot read COLMAP model {model}: {exc}") from None
    if rec.num_cameras() != 1:
        raise DlreconError(f"COLMAP model {model} has {rec.num_cameras()} cameras, expected 1")
    cam = next(iter(rec.cameras.values()))
    fx, fy, cx, cy = (float(p) for p in cam.params[:4])
    intrinsics = Intrinsics(fx, fy, cx - 0.5, cy - 0.5, int(cam.width), int(cam.height))
    ids = sorted(rec.images)
    poses = []
    for i in ids:
        w2c = np.eye(4)
        w2c[:3] = rec.images[i].cam_from_world().matrix()
        poses.append(np.linalg.inv(w2c))
    pids = sorted(rec.points3D)
    points = np.array([rec.points3D[p].xyz for p in pids], np.float64).reshape(-1, 3)
    colors = np.array([rec.points3D[p].color for p in pids], np.uint8).reshape(-1, 3)
    return ColmapModel(intrinsics, [rec.images[i].name for i in ids], np.array(poses).reshape(-1, 4, 4), points, colors)

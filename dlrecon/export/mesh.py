"""Triangle meshes from rendered depth: TSDF fusion (Open3D) and PLY / OBJ / GLB files (trimesh).

Open3D's `ScalableTSDFVolume` (0.19) integrates each view's depth and colour
into a sparse voxel grid of truncated signed distances; marching cubes turns its
zero level into triangles. Depth outside a mask is dropped, which gives one mesh
per object from the label renders.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import open3d as o3d
import trimesh

from dlrecon.geometry.camera import Intrinsics

MESH_FORMATS = ("ply", "obj", "glb")


def auto_voxel(depths: list[np.ndarray], fx: float, fraction: float) -> float:
    """A voxel size (map units) from rendered depths [H, W] (0 = none) and the focal length fx (pixels).

    `fraction` of the median depth, but never below two pixel footprints at that
    depth: finer voxels than the depth samples leave holes and noise.
    """
    valid = np.concatenate([d[d > 0].ravel() for d in depths]) if depths else np.zeros(0)
    if len(valid) == 0:
        return fraction  # nothing seen: any size gives an empty mesh
    return float(np.median(valid)) * max(fraction, 2.0 / fx)


class TSDFFusion:
    """One TSDF volume; integrate views, then extract a mesh.

    voxel: voxel edge (map units); trunc: truncation distance of the signed distance (map units);
    depth_max: depths beyond it are ignored (map units).
    """

    def __init__(self, intrinsics: Intrinsics, voxel: float, trunc: float, depth_max: float):
        if voxel <= 0 or trunc <= 0:
            raise ValueError(f"voxel and trunc must be positive, got {voxel}, {trunc}")
        self.intrinsics = intrinsics
        self.depth_max = depth_max
        self.frames = 0
        # OpenCV and Open3D both put pixel centres at integers
        self._o3d_intrinsics = o3d.camera.PinholeCameraIntrinsic(intrinsics.width, intrinsics.height, intrinsics.fx,
                                                                 intrinsics.fy, intrinsics.cx, intrinsics.cy)
        self._volume = o3d.pipelines.integration.ScalableTSDFVolume(
            voxel_length=float(voxel), sdf_trunc=float(trunc),
            color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)

    def integrate(self, depth: np.ndarray, color: np.ndarray, pose_c2w: np.ndarray,
                  mask: Optional[np.ndarray] = None) -> None:
        """Add one view: depth [H, W] (0 = none), colour [H, W, 3] in [0, 1] or uint8, pose [4, 4], mask [H, W] bool."""
        depth = np.asarray(depth, np.float32)
        if mask is not None:
            depth = np.where(mask, depth, 0.0).astype(np.float32)
        if not (depth > 0).any():
            return
        if color.dtype != np.uint8:
            color = np.round(np.clip(color, 0.0, 1.0) * 255).astype(np.uint8)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(color)), o3d.geometry.Image(np.ascontiguousarray(depth)),
            depth_scale=1.0, depth_trunc=float(self.depth_max), convert_rgb_to_intensity=False)
        self._volume.integrate(rgbd, self._o3d_intrinsics, np.linalg.inv(np.asarray(pose_c2w, np.float64)))
        self.frames += 1

    def mesh(self) -> trimesh.Trimesh:
        """The fused surface with vertex colours (an empty mesh when nothing was integrated)."""
        if self.frames == 0:
            return trimesh.Trimesh()
        m = self._volume.extract_triangle_mesh()
        vertices = np.asarray(m.vertices)
        faces = np.asarray(m.triangles)
        if len(faces) == 0:
            return trimesh.Trimesh()
        colors = np.round(np.asarray(m.vertex_colors) * 255).astype(np.uint8)
        rgba = np.concatenate([colors, np.full((len(colors), 1), 255, np.uint8)], 1)
        return trimesh.Trimesh(vertices=vertices, faces=faces, vertex_colors=rgba, process=False)


def write_mesh(mesh: trimesh.Trimesh, folder: Path, stem: str, formats: tuple[str, ...] = MESH_FORMATS) -> list[Path]:
    """Write `mesh` as folder/stem.{ply,obj,glb}; returns the paths written."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for fmt in formats:
        path = folder / f"{stem}.{fmt}"
        if fmt == "obj":
            # vertex colours go on the `v` lines; no material file
            path.write_text(trimesh.exchange.obj.export_obj(mesh, include_color=True, include_texture=False))
        else:
            mesh.export(path, file_type=fmt)
        paths.append(path)
    return paths

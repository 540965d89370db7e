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


def _split_nonmanifold_vertices(mesh: trimesh.Trimesh) -> int:
    """Give each fan of faces around a vertex its own copy of that vertex (in place); returns the copies made.

    A vertex is manifold when the faces around it form one fan (each next to the other across an
    edge through the vertex). Marching cubes leaves vertices where two sheets touch at a point;
    DCC tools (Blender's, MeshLab's checks) flag those.
    """
    o3 = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(mesh.vertices, np.float64).view(np.ndarray)),
                                   o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32).view(np.ndarray)))
    bad = np.asarray(o3.get_non_manifold_vertices(), np.int64)
    if len(bad) == 0:
        return 0
    faces = np.array(mesh.faces, dtype=np.int64)  # a plain array: indexing a TrackedArray row by row is slow
    vertices = [mesh.vertices]
    colors = [mesh.visual.vertex_colors] if mesh.visual.kind == "vertex" else None
    next_index = len(mesh.vertices)
    incident = {int(v): [] for v in bad}
    rows, cols = np.nonzero(np.isin(faces, bad))
    for f, c in zip(rows.tolist(), cols.tolist()):
        incident[int(faces[f, c])].append(f)
    added = 0
    for v, fs in incident.items():
        parent = {f: f for f in fs}

        def root(f: int) -> int:
            while parent[f] != f:
                parent[f] = parent[parent[f]]
                f = parent[f]
            return f
        by_edge: dict[int, int] = {}
        for f in fs:  # two faces around v are in one fan when they share the edge (v, w)
            for w in faces[f]:
                if w == v:
                    continue
                if int(w) in by_edge:
                    parent[root(f)] = root(by_edge[int(w)])
                else:
                    by_edge[int(w)] = f
        fans: dict[int, list[int]] = {}
        for f in fs:
            fans.setdefault(root(f), []).append(f)
        for fan in list(fans.values())[1:]:
            for f in fan:
                faces[f][faces[f] == v] = next_index
            vertices.append(mesh.vertices[v:v + 1])
            if colors is not None:
                colors.append(colors[0][v:v + 1])
            next_index += 1
            added += 1
    visual = {"vertex_colors": np.concatenate(colors)} if colors is not None else {}
    cleaned = trimesh.Trimesh(np.concatenate(vertices), faces, process=False, **visual)
    mesh.vertices, mesh.faces = cleaned.vertices, cleaned.faces
    if colors is not None:
        mesh.visual = cleaned.visual
    return added


FRAGMENT_MARGIN = 0.25  # ours: a piece whose centre lies this share of the main piece's extent outside it is dropped


def _drop_far_fragments(mesh: trimesh.Trimesh) -> int:
    """Remove connected pieces whose centre lies outside the largest piece's box grown by FRAGMENT_MARGIN (in place).

    TSDF fusion of rendered depth leaves a few floaters far from the scene (stray Gaussians seen at the edge of a
    view); viewers frame a mesh by its bounding box, so one of them shrinks the scene to a speck.
    Returns the faces removed."""
    # pieces joined by a vertex count as one (a vertex-connected component)
    vertex_piece = trimesh.graph.connected_component_labels(mesh.edges, node_count=len(mesh.vertices))
    face_piece = vertex_piece[mesh.faces[:, 0]]
    counts = np.bincount(face_piece)
    if (counts > 0).sum() < 2:
        return 0
    main = face_piece == counts.argmax()
    v = mesh.vertices[np.unique(mesh.faces[main])]
    lo, hi = v.min(0), v.max(0)
    margin = FRAGMENT_MARGIN * float((hi - lo).max())
    centres = np.zeros((len(counts), 3))
    np.add.at(centres, face_piece, mesh.triangles_center)
    centres /= np.maximum(counts, 1)[:, None]
    inside = ((centres >= lo - margin) & (centres <= hi + margin)).all(1)
    keep = inside[face_piece]
    removed = int((~keep).sum())
    if removed:
        mesh.update_faces(keep)
        mesh.remove_unreferenced_vertices()
    return removed


def clean_mesh(mesh: trimesh.Trimesh) -> dict:
    """Clean a fused mesh in place for DCC tools; returns what changed.

    Duplicate vertices are merged (same position), degenerate faces (zero area or a repeated
    vertex) and duplicate faces removed, unreferenced vertices dropped, pieces far outside the
    scene dropped (`_drop_far_fragments`), vertices where several fans
    of faces meet split (vertex-manifold), and area-weighted vertex normals computed.
    """
    before_v, before_f = len(mesh.vertices), len(mesh.faces)
    if before_f == 0:
        return {"vertices": before_v, "faces": 0}
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    # zero-area faces, also those that the files' float32 coordinates would make so (1e-4 of a typical edge)
    mesh.update_faces(mesh.nondegenerate_faces(height=1e-4 * float(np.median(mesh.edges_unique_length))))
    mesh.update_faces(mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    floaters = _drop_far_fragments(mesh)
    split = _split_nonmanifold_vertices(mesh)
    _ = mesh.vertex_normals  # computed now (the TSDF's winding: normals point to free space), written by every format
    return {"vertices_before": before_v, "faces_before": before_f, "vertices": len(mesh.vertices),
            "faces": len(mesh.faces), "split_vertices": split, "far_fragment_faces": floaters}


def _ply_with_comments(data: bytes, comments: list[str]) -> bytes:
    """A PLY file's bytes with `comment` lines inserted after its `format` line."""
    head, sep, rest = data.partition(b"\n")  # "ply"
    fmt, sep2, rest = rest.partition(b"\n")
    lines = b"".join(f"comment {c}\n".encode("ascii", "replace") for c in comments)
    return head + sep + fmt + sep2 + lines + rest


def write_mesh(mesh: trimesh.Trimesh, folder: Path, stem: str, formats: tuple[str, ...] = MESH_FORMATS,
               transforms: Optional[dict[str, np.ndarray]] = None,
               comments: Optional[dict[str, list[str]]] = None) -> list[Path]:
    """Write `mesh` as folder/stem.{ply,obj,glb}; returns the paths written.

    transforms: per format a 4x4 applied to the mesh first (ExportFrame.file_from_world);
    comments: per format header lines (PLY `comment`, OBJ `#`; GLB records its frame in asset.extras).
    Vertex normals are written in every format.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    transforms, comments = transforms or {}, comments or {}
    paths = []
    for fmt in formats:
        path = folder / f"{stem}.{fmt}"
        m = mesh
        if fmt in transforms and not np.allclose(transforms[fmt], np.eye(4)):
            m = mesh.copy()
            m.apply_transform(transforms[fmt])
        notes = comments.get(fmt, [])
        if fmt == "obj":
            # vertex colours go on the `v` lines; no material file
            text = trimesh.exchange.obj.export_obj(m, include_normals=True, include_color=True, include_texture=False,
                                                   header=None)
            path.write_text("".join(f"# {c}\n" for c in notes) + text)
        elif fmt == "ply":
            data = trimesh.exchange.ply.export_ply(m, encoding="binary", vertex_normal=True)
            path.write_bytes(_ply_with_comments(data, notes) if notes else data)
        elif fmt == "glb":
            scene = trimesh.Scene(m)
            if notes:
                scene.metadata["dlrecon"] = " ".join(notes)
            path.write_bytes(trimesh.exchange.gltf.export_glb(scene, include_normals=True))
        else:
            m.export(path, file_type=fmt)
        paths.append(path)
    return paths

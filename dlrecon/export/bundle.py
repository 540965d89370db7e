"""The export bundle: the static map and the run's results as files other tools open.

`load_inputs` reads the newest map (refine/ when that stage ran, else map/), the poses and P_k
of track, P_post of map, the frames and intrinsics of ingest and the object table
of precompute. Writes into the export folder (see docs/EXPORTS.md):
`map.ply`, `map_3dgs.ply`, `map_semantic.ply`, `objects/`, `mesh/`, `exr/`,
`colmap/`, `trajectory.tum`, `renders/`, `frame.json` (the files' up axis and floor levelling,
dlrecon.export.frame); the export stage (pipelines/export.py) adds `report.html` (dlrecon.export.run_report).
`export_run` is shared with `dlrecon edit`, which exports an edited map.
"""

from __future__ import annotations

import json
import logging
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Optional

import cv2
import numpy as np

from dlrecon.config import ExportConfig
from dlrecon.errors import DlreconError
from dlrecon.export.frame import DESCRIPTION, ExportFrame, transform_gaussians
from dlrecon.export.objects import iter_objects, object_class, object_stem
from dlrecon.export.ply import write_gaussian_ply
from dlrecon.geometry.camera import Intrinsics
from dlrecon.io.artifacts import ExportArtifact, MapArtifact, PrecomputeArtifact, TrackArtifact, frame_name, newest_map
from dlrecon.io.frames import FrameSet
from dlrecon.io.gaussians import GaussianArrays, read_gaussians
from dlrecon.io.pictures import depth_picture, label_colors, label_image, write_png
from dlrecon.io.tum import write_trajectory
from dlrecon.progress import progress

log = logging.getLogger("dlrecon")

@dataclass
class RunInputs:
    """Everything export reads from the earlier artifact folders."""

    frames: FrameSet
    intrinsics: Intrinsics
    gmap: GaussianArrays
    map_file: Path
    poses: np.ndarray          # [N, 4, 4] camera-to-world, every frame
    timestamps: np.ndarray     # [N] seconds
    keyframes: np.ndarray      # [K] frame indices
    objects: dict              # precompute objects.json: "<id>" -> {"class", ...}
    track: TrackArtifact       # P_k per keyframe
    map: MapArtifact           # P_post per keyframe
    dynamic_objects: list = field(default_factory=list)
    source_kind: str = ""      # ingest frames.json "source_kind" (video, images, tum, ...)


def load_inputs(inputs: dict[str, Path], map_file: Optional[Path] = None) -> RunInputs:
    """Read the artifacts export needs; `map_file` overrides the newest map (an edited one)."""
    for name in ("ingest", "track", "map"):
        if name not in inputs:
            raise DlreconError(f"export needs the {name} stage, which is not on this build's stage list")
    frames = FrameSet(inputs["ingest"])
    map_file = Path(map_file) if map_file is not None else newest_map(inputs)
    gmap = read_gaussians(map_file)
    track, mapped = TrackArtifact(inputs["track"]), MapArtifact(inputs["map"])
    traj = track.trajectory()
    if len(traj.poses) != frames.count:
        raise DlreconError(f"{track.poses_file} has {len(traj.poses)} poses for {frames.count} frames")
    objects = PrecomputeArtifact(inputs["precompute"]).objects() if "precompute" in inputs else {}
    return RunInputs(frames, frames.intrinsics, gmap, map_file, traj.poses, traj.timestamps, traj.keyframes, objects,
                     track, mapped, mapped.dynamic_objects(), frames.source_kind)


def _plane(plane: Optional[np.ndarray], shape: tuple[int, int]) -> Optional[np.ndarray]:
    """A probability plane at the render size [H, W] (None stays None)."""
    if plane is not None and plane.shape != shape:
        plane = cv2.resize(plane, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)
    return plane


GLB_FILES = f"{ExportArtifact.MESH}/*.glb"  # frame.json's key for the GLB files' frame


def thumbnail_keyframes(keyframes: np.ndarray, count: int) -> list[int]:
    """Up to `count` keyframe indices spread evenly over the sequence."""
    if len(keyframes) == 0:
        return []
    picks = np.unique(np.round(np.linspace(0, len(keyframes) - 1, min(count, len(keyframes)))).astype(int))
    return [int(keyframes[i]) for i in picks]


class Timer:
    """Seconds spent per export part, accumulated over the keyframe loop."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    def add(self, part: str, start: float) -> None:
        self.seconds[part] += time.perf_counter() - start


def frame_comments(up: str) -> list[str]:
    """Header lines that name a file's frame (PLY `comment`, OBJ `#`), pointing at frame.json."""
    return [f"dlrecon up {up}: {DESCRIPTION[up]}", "dlrecon frame: file_from_world and the floor in frame.json"]


def _export_plys(inp: RunInputs, out: Path, formats: list[str], frame: ExportFrame, up: str, timer: Timer) -> dict:
    info = {}
    gmap = transform_gaussians(frame.file_from_world(up), inp.gmap)
    notes = frame_comments(up)
    if "ply" in formats:
        t = time.perf_counter()
        write_gaussian_ply(out / ExportArtifact.MAP_PLY, gmap, comments=notes)
        # the COLMAP model's frame, so that map_3dgs.ply and colmap/ open together (SIBR, trainers)
        write_gaussian_ply(out / ExportArtifact.MAP_3DGS, inp.gmap, extras=False, comments=frame_comments("opencv"))
        timer.add("ply", t)
    if "semantic-ply" in formats:
        t = time.perf_counter()
        write_gaussian_ply(out / ExportArtifact.MAP_SEMANTIC, gmap, colors=label_colors(gmap.label), comments=notes)
        timer.add("semantic-ply", t)
    if "objects" in formats:
        t = time.perf_counter()
        objects = out / ExportArtifact.OBJECTS
        objects.mkdir()
        table = []
        for label, mask in iter_objects(inp.gmap):
            cls = object_class(inp.objects, label)
            name = f"{object_stem(label, cls)}.ply"
            write_gaussian_ply(objects / name, gmap.subset(mask), comments=notes)
            table.append({"id": label, "class": cls, "gaussians": int(mask.sum()), "file": name})
        (objects / ExportArtifact.OBJECTS_TABLE).write_text(json.dumps(table, indent=1))
        info["objects"] = len(table)
        timer.add("objects", t)
    return info


def _export_views(inp: RunInputs, out: Path, cfg: ExportConfig, formats: list[str], frame: ExportFrame,
                  timer: Timer) -> dict:
    """Render the map at the keyframes; feed the TSDF volumes, the EXR files and the preview pictures."""
    from dlrecon.export.views import render_views

    want_mesh, want_exr = "mesh" in formats, "exr" in formats
    thumbs = set(thumbnail_keyframes(inp.keyframes, cfg.report_thumbnails))
    frames = [int(k) for k in inp.keyframes] if (want_mesh or want_exr) else sorted(thumbs)
    info: dict = {"rendered_views": len(frames)}
    if not frames:
        return info
    fusion = None
    object_fusion: dict = {}
    object_ids = [label for label, _ in iter_objects(inp.gmap)] if (want_mesh and cfg.mesh_objects) else []
    if want_mesh:
        from dlrecon.export.mesh import TSDFFusion, auto_voxel
    if want_exr:
        from dlrecon.export.exr import write_keyframe_exr
        (out / ExportArtifact.EXR).mkdir()
    shape = (inp.intrinsics.height, inp.intrinsics.width)
    views = render_views(inp.gmap, (inp.poses[k] for k in frames), inp.intrinsics, cfg.min_alpha)
    t = time.perf_counter()
    for k, view in progress(zip(frames, views), len(frames), "export views"):
        timer.add("render", t)
        if want_mesh:
            t = time.perf_counter()
            if fusion is None and (view.depth > 0).any():
                voxel = cfg.mesh_voxel or auto_voxel([view.depth], inp.intrinsics.fx, cfg.mesh_voxel_fraction)
                trunc, depth_max = cfg.mesh_trunc_voxels * voxel, 1e4 * voxel
                info["mesh_voxel"] = voxel
                fusion = TSDFFusion(inp.intrinsics, voxel, trunc, depth_max)
                object_fusion = {o: TSDFFusion(inp.intrinsics, voxel, trunc, depth_max) for o in object_ids}
            if fusion is not None:
                fusion.integrate(view.depth, view.color, inp.poses[k])
                ids, counts = np.unique(view.label, return_counts=True)
                for o, c in zip(ids, counts):
                    if int(o) in object_fusion and c >= cfg.mesh_object_min_pixels:
                        object_fusion[int(o)].integrate(view.depth, view.color, inp.poses[k], view.label == o)
            timer.add("mesh", t)
        if want_exr:
            t = time.perf_counter()
            write_keyframe_exr(out / ExportArtifact.EXR / frame_name(k, "exr"), _plane(inp.track.prob(k), shape),
                               _plane(inp.map.post(k), shape), view.depth, view.alpha, view.color)
            timer.add("exr", t)
        if k in thumbs:
            t = time.perf_counter()
            art = ExportArtifact(out)
            (out / art.RENDERS).mkdir(exist_ok=True)
            write_png(art.render_path("color", k), view.color)
            write_png(art.render_path("label", k), label_image(view.label))
            write_png(art.render_path("depth", k), depth_picture(view.depth))
            timer.add("renders", t)
        t = time.perf_counter()
    if want_mesh:
        from dlrecon.export.mesh import clean_mesh, write_mesh

        t = time.perf_counter()
        # PLY / OBJ in the chosen frame, GLB always in glTF's (+Y up)
        transforms = {"ply": frame.file_from_world(cfg.up), "obj": frame.file_from_world(cfg.up),
                      "glb": frame.file_from_world("y")}
        notes = {"ply": frame_comments(cfg.up), "obj": frame_comments(cfg.up), "glb": frame_comments("y")}
        mesh_dir = out / ExportArtifact.MESH
        mesh_dir.mkdir()
        if fusion is None:
            log.warning("export: the map covers no pixel of any keyframe; the mesh is empty")
        scene = fusion.mesh() if fusion is not None else None
        if scene is not None and len(scene.faces):
            info["mesh_cleaning"] = clean_mesh(scene)
            write_mesh(scene, mesh_dir, ExportArtifact.MESH_STEM, transforms=transforms, comments=notes)
            info["mesh_triangles"] = int(len(scene.faces))
        meshes = []
        for o, f in object_fusion.items():
            m = f.mesh()
            if len(m.faces):
                stem = object_stem(o, object_class(inp.objects, o))
                clean_mesh(m)
                write_mesh(m, mesh_dir / ExportArtifact.OBJECTS, stem, transforms=transforms, comments=notes)
                meshes.append({"id": o, "class": object_class(inp.objects, o), "triangles": int(len(m.faces)),
                               "files": [f"objects/{stem}.{ext}" for ext in ("ply", "obj", "glb")]})
        (mesh_dir / ExportArtifact.OBJECTS_TABLE).write_text(json.dumps(meshes, indent=1))
        info["object_meshes"] = len(meshes)
        timer.add("mesh", t)
    return info


def _export_colmap(inp: RunInputs, out: Path, cfg: ExportConfig, timer: Timer) -> dict:
    from dlrecon.export.colmap import map_points, write_colmap

    t = time.perf_counter()
    frames = [int(k) for k in inp.keyframes] if cfg.colmap_frames == "keyframes" else list(range(inp.frames.count))
    names = [frame_name(k, "png") for k in frames]
    points, colors = map_points(inp.gmap, cfg.colmap_max_points, cfg.colmap_min_opacity)
    files = [inp.frames.frame_path(k) for k in frames] if cfg.copy_images else None
    write_colmap(out / ExportArtifact.COLMAP, inp.intrinsics, names, inp.poses[frames], points, colors, files)
    timer.add("colmap", t)
    return {"colmap_images": len(frames), "colmap_points": int(len(points))}


def export_frame(inp: RunInputs, cfg: ExportConfig) -> ExportFrame:
    """The files' frame: levelled on the floor found among the map's opaque centres under the cameras."""
    if not cfg.level_floor:
        return ExportFrame.identity()
    opaque = inp.gmap.opacity >= 0.5
    return ExportFrame.estimate(inp.gmap.means[opaque], inp.poses)


def tum_stamps(inp: RunInputs, cfg: ExportConfig) -> tuple[np.ndarray, str]:
    """The TUM files' timestamps (the frames' plus export.time_offset) and a header line saying whose clock."""
    if cfg.time_offset is not None:
        return (inp.timestamps + cfg.time_offset,
                f"clock: the ground truth's (frame stamps + {cfg.time_offset:.6f} s, export.time_offset); "
                "world: the first camera's OpenCV axes")
    if inp.source_kind == "video":
        return (inp.timestamps, "clock: the video's, from 0 s; against a ground truth in its own clock give evo "
                "--t_offset (its first stamp), or export with --gt; world: the first camera's OpenCV axes")
    return inp.timestamps, "clock: the input's own stamps; world: the first camera's OpenCV axes"


def export_run(inp: RunInputs, out: Path, cfg: ExportConfig, formats: Optional[Iterable[str]] = None) -> dict:
    """Write the chosen formats (default: cfg.formats) of `inp` into the folder `out`; returns a summary."""
    formats = list(cfg.formats if formats is None else formats)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timer = Timer()
    summary: dict = {"formats": formats, "map": str(inp.map_file), "gaussians": len(inp.gmap)}
    t = time.perf_counter()
    frame = export_frame(inp, cfg)
    E = ExportArtifact
    ups = {f"{E.MAP_PLY}, {E.MAP_SEMANTIC}, {E.OBJECTS}/, {E.MESH}/*.ply, {E.MESH}/*.obj": cfg.up, GLB_FILES: "y",
           f"{E.MAP_3DGS}, {E.COLMAP}/, trajectory*.tum": "opencv"}
    (out / ExportArtifact.FRAME).write_text(json.dumps(frame.to_json(ups), indent=1))
    summary["frame"] = {"up": cfg.up, "levelled_by": frame.up_source}
    timer.add("frame", t)
    summary.update(_export_plys(inp, out, formats, frame, cfg.up, timer))
    summary.update(_export_views(inp, out, cfg, formats, frame, timer))
    if "colmap" in formats:
        summary.update(_export_colmap(inp, out, cfg, timer))
    if "tum" in formats:
        t = time.perf_counter()
        stamps, note = tum_stamps(inp, cfg)
        write_trajectory(out / ExportArtifact.TUM, stamps, inp.poses, header=note)
        kf = inp.keyframes
        write_trajectory(out / ExportArtifact.TUM_KEYFRAMES, stamps[kf], inp.poses[kf], header=note)
        summary["tum_time_offset_s"] = float(stamps[0] - inp.timestamps[0]) if len(stamps) else 0.0
        timer.add("tum", t)
    summary["timings_s"] = {k: round(v, 3) for k, v in timer.seconds.items()}
    return summary

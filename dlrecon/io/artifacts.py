"""Every stage's artifact folder, declared once: its file names, its npz and JSON layouts, a typed reader and
writer (docs/ARTIFACTS.md says what each file holds).

A class per stage (`IngestArtifact`, `PrecomputeArtifact`, `TrackArtifact`, `MapArtifact`, `RefineArtifact`,
`ExportArtifact`) wraps one folder. Its `STAGE` is the folder's name in a run, `OUTPUTS` the glob patterns a
complete artifact always holds (the runner refuses a manifest without them). No other module spells these file
names or npz keys: the stages, export, report, eval and edit all go through these classes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Optional

import cv2
import numpy as np

from dlrecon.errors import DlreconError
from dlrecon.io.exr import read_exr_channel, write_exr
from dlrecon.io.gaussians import GaussianArrays, read_gaussians
from dlrecon.io.pictures import probability_picture, trajectory_picture, write_png

MANIFEST = "manifest.json"  # in every stage folder (pipelines/runner.py writes it)
# at the top of a run folder, beside one folder per stage
RUN_JSON = "run.json"                  # the input's path, the temporary entries (pipelines/runner.py)
RUN_CONFIG = "config.yaml"             # the full config the run used
RUN_REPORT = "report.html"             # the report, once export is in place
RUN_EVAL, RUN_EVAL_PLOT = "eval.json", "eval_trajectory.png"  # `dlrecon eval`
EDITS = "edits"                        # `dlrecon edit`: EDITS/NAME/ = EditArtifact


def frame_name(index: int, ext: str) -> str:
    """The file name of ingested frame `index`: 000042.png."""
    return f"{index:06d}.{ext}"


def _json(path: Path, default=None):
    """A JSON file's content; `default` when the file is missing."""
    if not path.is_file():
        return default
    try:
        return json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise DlreconError(f"{path} is damaged (not JSON: {exc})") from None


def write_json(path: Path, value, indent: Optional[int] = None) -> None:
    Path(path).write_text(json.dumps(value, indent=indent))


def run_source(run_dir: Path) -> str:
    """The input path a run folder records ('' when unknown)."""
    try:
        return str(json.loads((Path(run_dir) / RUN_JSON).read_text()).get("source", ""))
    except (OSError, ValueError, AttributeError):
        return ""


class Artifact:
    """One stage's folder. `Artifact.in_run(RUN)` is RUN/<STAGE>."""

    STAGE: ClassVar[str] = ""
    OUTPUTS: ClassVar[tuple[str, ...]] = ()

    def __init__(self, folder: Path):
        self.folder = Path(folder)

    @classmethod
    def in_run(cls, run_dir: Path):
        return cls(Path(run_dir) / cls.STAGE)

    def manifest(self) -> Optional[dict]:
        try:
            m = json.loads((self.folder / MANIFEST).read_text())
        except (OSError, ValueError):
            return None
        return m if isinstance(m, dict) else None

    def complete(self) -> bool:
        m = self.manifest()
        return m is not None and m.get("status") == "complete"

    def _frame(self, sub: str, index: int, ext: str) -> Path:
        return self.folder / sub / frame_name(index, ext)

    def _plane(self, sub: str, channel: str, index: int) -> Optional[np.ndarray]:
        p = self._frame(sub, index, "exr")
        return read_exr_channel(p, channel) if p.is_file() else None

    def _write_probability(self, sub: str, index: int, prob: np.ndarray, rgb: Optional[np.ndarray] = None) -> None:
        """A probability plane float32 [H, W] as sub/NNNNNN.exr (channel P) and its picture as .png, beside the
        frame rgb uint8 [H, W, 3] when given."""
        (self.folder / sub).mkdir(exist_ok=True)
        write_exr(self._frame(sub, index, "exr"), {"P": prob})
        pic = probability_picture(prob)
        write_png(self._frame(sub, index, "png"), pic if rgb is None else np.concatenate([rgb, pic], 1))

    def write_gaussian_rows(self, name: str, parts: list[dict]) -> None:
        """Rows of Gaussians (dicts of arrays in the gaussians.npz layout), concatenated, compressed."""
        np.savez_compressed(self.folder / name, **{k: np.concatenate([p[k] for p in parts]) for k in parts[0]})

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.folder)!r})"


# ----------------------------------------------------------------------------------------------- ingest
class IngestArtifact(Artifact):
    """frames/NNNNNN.png, frames.json, intrinsics.json, and with the input's ground truth: depth/NNNNNN.npy,
    gt_poses.npz (poses, valid, timestamps), labels/NNNNNN.png, objects.json, clean/NNNNNN.png.
    `dlrecon.io.frames` writes it (`write_frameset`) and reads it (`FrameSet`)."""

    STAGE = "ingest"
    FRAMES, META, INTRINSICS = "frames", "frames.json", "intrinsics.json"
    DEPTH, GT_POSES, LABELS, OBJECTS, CLEAN = "depth", "gt_poses.npz", "labels", "objects.json", "clean"
    OUTPUTS = (META, INTRINSICS, f"{FRAMES}/*")

    def frame_path(self, index: int) -> Path:
        return self._frame(self.FRAMES, index, "png")

    def depth_path(self, index: int) -> Path:
        return self._frame(self.DEPTH, index, "npy")

    def label_path(self, index: int) -> Path:
        return self._frame(self.LABELS, index, "png")

    def clean_path(self, index: int) -> Path:
        return self._frame(self.CLEAN, index, "png")

    def has(self, part: str) -> bool:
        """Whether the optional folder `part` (DEPTH, LABELS, CLEAN) was written."""
        return (self.folder / part).is_dir()

    def meta(self) -> dict:
        meta = _json(self.folder / self.META)
        if meta is None:
            raise DlreconError(f"{self.folder} is not an ingest folder ({self.META} missing)")
        return meta

    def source_kind(self) -> str:
        return str((_json(self.folder / self.META) or {}).get("source_kind", ""))

    def objects(self) -> Optional[dict]:
        return _json(self.folder / self.OBJECTS)

    def write_meta(self, meta: dict, intrinsics: dict) -> None:
        write_json(self.folder / self.META, meta)
        write_json(self.folder / self.INTRINSICS, intrinsics, indent=1)

    def write_ground_truth(self, poses: np.ndarray, valid: np.ndarray, timestamps: np.ndarray) -> None:
        np.savez(self.folder / self.GT_POSES, poses=poses, valid=valid, timestamps=timestamps)

    def write_objects(self, objects: dict) -> None:
        write_json(self.folder / self.OBJECTS, objects, indent=1)

    def ground_truth(self) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """(poses [N, 4, 4] camera-to-world per frame, valid [N] bool), or None."""
        stamped = self.stamped_ground_truth()
        return None if stamped is None else stamped[1:]

    def stamped_ground_truth(self) -> Optional[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """(timestamps [N], poses [N, 4, 4], valid [N] bool) per frame, or None."""
        f = self.folder / self.GT_POSES
        if not f.is_file():
            return None
        data = np.load(f)
        valid = data["valid"].astype(bool) if "valid" in data.files else np.ones(len(data["poses"]), bool)
        return np.asarray(data["timestamps"], float), data["poses"], valid

    def timestamps(self) -> np.ndarray:
        """The frames' timestamps [N]; empty when the folder has no frames.json."""
        return np.asarray((_json(self.folder / self.META) or {}).get("timestamps", []), float)


# ----------------------------------------------------------------------------------------------- precompute
class PrecomputeArtifact(Artifact):
    """labels/NNNNNN.png (uint16 object ids, every frame), objects.json, depth/NNNNNN.exr (channel Z, when a
    depth provider ran), preview.png."""

    STAGE = "precompute"
    LABELS, OBJECTS, DEPTH, PREVIEW = "labels", "objects.json", "depth", "preview.png"
    OUTPUTS = (OBJECTS,)

    def label_path(self, index: int) -> Path:
        return self._frame(self.LABELS, index, "png")

    def depth_path(self, index: int) -> Path:
        return self._frame(self.DEPTH, index, "exr")

    @property
    def labels_dir(self) -> Path:
        return self.folder / self.LABELS

    @property
    def has_labels(self) -> bool:
        return self.labels_dir.is_dir()

    @property
    def has_depth(self) -> bool:
        return (self.folder / self.DEPTH).is_dir()

    def labels(self, index: int) -> Optional[np.ndarray]:
        """uint16 [H, W] object ids of frame `index`, None where the file is missing."""
        p = self.label_path(index)
        if not p.is_file():
            return None
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise DlreconError(f"cannot read label map {p}")
        return img

    def depth(self, index: int) -> Optional[np.ndarray]:
        return self._plane(self.DEPTH, "Z", index)

    def objects(self) -> dict:
        """{"<id>": {"class", "first_frame", "last_frame", "frames", "pixels"}}; {} without the file."""
        return _json(self.folder / self.OBJECTS, {})

    def classes(self) -> dict[int, str]:
        return {int(k): str(v.get("class", "unknown")) for k, v in self.objects().items()}

    def make_folders(self, depth: bool) -> None:
        self.labels_dir.mkdir(parents=True)
        if depth:
            (self.folder / self.DEPTH).mkdir()

    def write_labels(self, index: int, ids: np.ndarray) -> None:
        write_png(self.label_path(index), ids)

    def write_depth(self, index: int, depth: np.ndarray) -> None:
        write_exr(self.depth_path(index), {"Z": depth})

    def write_objects(self, objects: dict) -> None:
        write_json(self.folder / self.OBJECTS, objects, indent=1)


# ----------------------------------------------------------------------------------------------- track
@dataclass
class Trajectory:
    """track/poses.npz: a camera-to-world pose per frame and which frames are keyframes."""

    poses: np.ndarray       # [N, 4, 4] float64 camera-to-world
    timestamps: np.ndarray  # [N] seconds
    keyframes: np.ndarray   # [K] int64 frame indices
    metric: bool            # poses in metres (every keyframe had a depth prior), else up to scale


class TrackArtifact(Artifact):
    """poses.npz, trajectory.tum, keyframes.json, prob/NNNNNN.exr (P_k, channel P, + .png previews),
    depth/NNNNNN.exr (BA depth, channel Z), residuals.json, trajectory.png, and intrinsics.json when the
    track stage estimated the focal length."""

    STAGE = "track"
    POSES, TUM, KEYFRAMES, PROB, DEPTH = "poses.npz", "trajectory.tum", "keyframes.json", "prob", "depth"
    RESIDUALS, TRAJECTORY_PNG, INTRINSICS = "residuals.json", "trajectory.png", "intrinsics.json"
    OUTPUTS = (POSES, KEYFRAMES, TUM)

    @property
    def poses_file(self) -> Path:
        return self.folder / self.POSES

    @property
    def prob_dir(self) -> Path:
        return self.folder / self.PROB

    @property
    def has_depth(self) -> bool:
        return (self.folder / self.DEPTH).is_dir()

    def trajectory(self) -> Trajectory:
        f = self.poses_file
        if not f.is_file():
            raise DlreconError(f"no camera poses in {self.folder} ({self.POSES} missing): run the track stage first")
        data = np.load(f)
        poses = np.asarray(data["poses"], np.float64)
        stamps = np.asarray(data["timestamps"], np.float64) if "timestamps" in data.files else np.arange(len(poses),
                                                                                                          dtype=float)
        kf = np.asarray(data["keyframes"], np.int64) if "keyframes" in data.files else np.arange(len(poses))
        metric = bool(data["metric"]) if "metric" in data.files else False
        return Trajectory(poses, stamps, kf, metric)

    def has_metric_flag(self) -> bool:
        return self.poses_file.is_file() and "metric" in np.load(self.poses_file).files

    def prob(self, index: int) -> Optional[np.ndarray]:
        """P_k of keyframe `index` [H, W], None where it has none."""
        return self._plane(self.PROB, "P", index)

    def depth(self, index: int) -> Optional[np.ndarray]:
        return self._plane(self.DEPTH, "Z", index)

    def write(self, result, timestamps: np.ndarray, rgb) -> None:
        """Write a TrackResult (dlrecon.tracking.tracker): the poses, the TUM file, the keyframe graph, P_k and
        BA depth per keyframe (with their previews beside `rgb(frame)`), the BA log and the top view."""
        from dlrecon.io.tum import write_trajectory

        out = self.folder
        np.savez(out / self.POSES, poses=result.cam_to_world, timestamps=timestamps,
                 keyframes=np.array(result.keyframes, np.int64), metric=np.array(result.metric))
        write_trajectory(out / self.TUM, timestamps, result.cam_to_world)
        write_json(out / self.KEYFRAMES, {"keyframes": result.keyframes, "edges": result.edges})
        (out / self.PROB).mkdir()
        (out / self.DEPTH).mkdir()
        for f in result.keyframes:
            self._write_probability(self.PROB, f, result.prob[f], rgb(f))
            if result.depth.get(f) is not None:
                write_exr(self._frame(self.DEPTH, f, "exr"), {"Z": result.depth[f]})
        write_json(out / self.RESIDUALS, result.residuals)
        write_png(out / self.TRAJECTORY_PNG, trajectory_picture(result.cam_to_world, result.keyframes, title="track"))
        if result.intrinsics is not None and result.intrinsics.source == "track-estimate":
            write_json(out / self.INTRINSICS, result.intrinsics.to_dict(), indent=1)


# ----------------------------------------------------------------------------------------------- segment
class SegmentArtifact(PrecomputeArtifact):
    """segment.json (`{"enabled": bool, "keyframes": [frames labelled]}`), and with `segment.enabled`
    labels/NNNNNN.png (uint16 object ids, keyframes only), objects.json, preview.png: precompute's layout, from
    the rigid cue of the track stage's poses and BA depth (dlrecon/semantics/posed.py); prob/NNNNNN.exr (P_seg,
    channel P, + .png previews): the pass's own dynamic probability per keyframe (posed.dynamic_probability)."""

    STAGE = "segment"
    RECORD, PROB = "segment.json", "prob"
    OUTPUTS = (RECORD,)

    @property
    def has_prob(self) -> bool:
        return (self.folder / self.PROB).is_dir()

    def prob(self, index: int) -> Optional[np.ndarray]:
        """P_seg of keyframe `index` float32 [H, W], None where the pass wrote none."""
        return self._plane(self.PROB, "P", index)

    def write_record(self, enabled: bool, keyframes: list[int]) -> None:
        write_json(self.folder / self.RECORD, {"enabled": enabled, "keyframes": keyframes})

    def write_prob(self, index: int, prob: np.ndarray, rgb: np.ndarray) -> None:
        """P_seg float32 [H, W] of keyframe `index` as EXR, and its preview beside the frame rgb uint8 [H, W, 3]."""
        self._write_probability(self.PROB, index, prob, rgb)


# ----------------------------------------------------------------------------------------------- map
class MapArtifact(Artifact):
    """gaussians.npz (the static map, dlrecon.io.gaussians layout), gaussians_dynamic.npz (what left it as
    dynamic: the confirmed objects' Gaussians as they were when removed, and the Gaussians whose p_i stayed
    high), dynamic_objects.json (the confirmed objects), prob_post/NNNNNN.exr
    (P_post, channel P, + .png), renders/NNNNNN.png, preview.png, losses.json/.png, object_probability.json."""

    STAGE = "map"
    GAUSSIANS, DYNAMIC = "gaussians.npz", "gaussians_dynamic.npz"
    DYNAMIC_OBJECTS, PROB_POST, RENDERS, PREVIEW = "dynamic_objects.json", "prob_post", "renders", "preview.png"
    LOSSES, LOSSES_PNG, OBJECT_PROBABILITY = "losses.json", "losses.png", "object_probability.json"
    OUTPUTS = (GAUSSIANS, DYNAMIC_OBJECTS)

    @property
    def gaussians_file(self) -> Path:
        return self.folder / self.GAUSSIANS

    @property
    def post_dir(self) -> Path:
        return self.folder / self.PROB_POST

    def post(self, index: int) -> Optional[np.ndarray]:
        """P_post of keyframe `index` [H, W], None where the map wrote none."""
        return self._plane(self.PROB_POST, "P", index)

    def dynamic_objects(self) -> list[dict]:
        """[{"id", "class", "confirmed_keyframe", "confirmed_frame", "gaussians_removed"}]; [] without the file."""
        return _json(self.folder / self.DYNAMIC_OBJECTS, [])

    def dynamic(self) -> Optional[GaussianArrays]:
        """Every Gaussian that left the static map; None without the file (nothing left it)."""
        f = self.folder / self.DYNAMIC
        return read_gaussians(f) if f.is_file() else None

    def removed_objects(self) -> Optional[GaussianArrays]:
        """The confirmed objects' Gaussians (the rows of gaussians_dynamic.npz labelled with an id of
        dynamic_objects.json); None when no object was removed."""
        ids = [int(d["id"]) for d in self.dynamic_objects() if "id" in d]
        rows = self.dynamic() if ids else None
        if rows is None:
            return None
        keep = np.isin(rows.label, ids)
        return rows.subset(keep) if keep.any() else None

    def write_dynamic_objects(self, removals: list[dict]) -> None:
        write_json(self.folder / self.DYNAMIC_OBJECTS, removals, indent=1)


    def write_post(self, index: int, post: np.ndarray) -> None:
        self._write_probability(self.PROB_POST, index, post)

    def render_path(self, index: int) -> Path:
        (self.folder / self.RENDERS).mkdir(exist_ok=True)
        return self._frame(self.RENDERS, index, "png")


class RefineArtifact(Artifact):
    """gaussians.npz (the refined map, same layout as map's), merges.json (the label merges), and
    gaussians_dynamic.npz when refine's clean-up took Gaussians whose p_i rose above map.static_max_prob out of
    the static map (map's layout; map/gaussians_dynamic.npz holds what left it before)."""

    STAGE = "refine"
    GAUSSIANS, MERGES, DYNAMIC = "gaussians.npz", "merges.json", MapArtifact.DYNAMIC
    OUTPUTS = (GAUSSIANS,)

    @property
    def gaussians_file(self) -> Path:
        return self.folder / self.GAUSSIANS

    def write_merges(self, merges: list) -> None:
        write_json(self.folder / self.MERGES, merges, indent=1)


def newest_map(run_or_inputs) -> Path:
    """The map the user gets: refine/gaussians.npz when the refine stage wrote one, else map/gaussians.npz.
    `run_or_inputs`: a run folder, or a stage name -> folder mapping (a stage's inputs)."""
    folders = (run_or_inputs if isinstance(run_or_inputs, dict)
               else {s: Path(run_or_inputs) / s for s in ("refine", "map")})
    for cls in (RefineArtifact, MapArtifact):
        folder = folders.get(cls.STAGE)
        if folder is not None and cls(folder).gaussians_file.is_file():
            return cls(folder).gaussians_file
    if "map" not in folders:
        raise DlreconError("export needs the map stage, which is not on this build's stage list")
    raise DlreconError(f"no Gaussian map in {folders['map']} ({MapArtifact.GAUSSIANS} missing)")


# ----------------------------------------------------------------------------------------------- export
class ExportArtifact(Artifact):
    """The files other tools open (docs/EXPORTS.md)."""

    STAGE = "export"
    MAP_PLY, MAP_3DGS, MAP_SEMANTIC, FRAME = "map.ply", "map_3dgs.ply", "map_semantic.ply", "frame.json"
    OBJECTS, OBJECTS_TABLE, MESH, EXR, COLMAP, RENDERS = "objects", "objects.json", "mesh", "exr", "colmap", "renders"
    MESH_STEM = "mesh"  # mesh/mesh.ply, .obj, .glb; per-object meshes in mesh/objects/
    TUM, TUM_KEYFRAMES, REPORT = "trajectory.tum", "trajectory_keyframes.tum", "report.html"
    OUTPUTS = ()

    def render_path(self, kind: str, index: int) -> Path:
        """renders/<kind>_NNNNNN.png, kind = color | label | depth."""
        return self.folder / self.RENDERS / f"{kind}_{frame_name(index, 'png')}"

    def render_frames(self) -> list[int]:
        return [int(p.stem.split("_")[1]) for p in sorted((self.folder / self.RENDERS).glob("color_*.png"))]

    def frame(self) -> Optional[dict]:
        return _json(self.folder / self.FRAME)

    def objects(self) -> Optional[list]:
        return _json(self.folder / self.OBJECTS / self.OBJECTS_TABLE)


class EditArtifact(Artifact):
    """RUN/edits/NAME/: gaussians.npz (the edited map, map's layout), edit.json (what was asked, what went) and
    export/ (an ExportArtifact of the edited map)."""

    GAUSSIANS, RECORD, EXPORT = "gaussians.npz", "edit.json", "export"


# the artifact class of each stage, in chain order
ARTIFACTS: dict[str, type[Artifact]] = {c.STAGE: c for c in (IngestArtifact, PrecomputeArtifact, TrackArtifact,
                                                               SegmentArtifact, MapArtifact, RefineArtifact, ExportArtifact)}

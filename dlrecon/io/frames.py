"""The ingest artifact: frames at the working resolution, timestamps, intrinsics, depth, ground truth.

`write_frameset` turns a `Source` into the folder layout of docs/ARTIFACTS.md;
`FrameSet` reads it back for every later stage.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Optional

import cv2
import numpy as np

from dlrecon.config import IngestConfig
from dlrecon.errors import DlreconError
from dlrecon.geometry.camera import Intrinsics
from dlrecon.io.artifacts import IngestArtifact
from dlrecon.io.pictures import write_png
from dlrecon.io.sources import Source, select_indices
from dlrecon.io.tum import associate


def working_size(width: int, height: int, long_side: int) -> tuple[int, int]:
    """(width, height) with the long side at most `long_side`, aspect kept; never upscaled."""
    scale = min(1.0, long_side / max(width, height))
    return max(1, round(width * scale)), max(1, round(height * scale))


@dataclass
class IngestSummary:
    count: int
    width: int
    height: int
    intrinsics: Intrinsics
    has_depth: bool
    has_ground_truth: bool
    has_labels: bool


def resolve_intrinsics(source: Source, cfg: IngestConfig) -> Intrinsics:
    """Intrinsics at source resolution: the user's, else the dataset's, else a field-of-view guess."""
    if cfg.intrinsics is not None:
        if len(cfg.intrinsics) != 4 or min(cfg.intrinsics[0], cfg.intrinsics[1]) <= 0:
            raise DlreconError("intrinsics must be four numbers fx,fy,cx,cy with fx, fy > 0")
        fx, fy, cx, cy = cfg.intrinsics
        return Intrinsics(fx, fy, cx, cy, source.width, source.height, "user")
    given = source.intrinsics()
    if given is not None:
        return given
    return Intrinsics.from_fov(source.width, source.height, cfg.fov_deg)


def write_frameset(out: Path, source: Source, cfg: IngestConfig,
                   progress: Callable[[Iterable, int, str], Iterable] = lambda it, total, desc: it) -> IngestSummary:
    """Write the frames `cfg` selects from `source` into `out` (an empty folder)."""
    indices = select_indices(source.count(), cfg.start, cfg.end, cfg.stride, cfg.max_frames)
    if not indices:
        raise DlreconError(f"the frame selection (start {cfg.start}, end {cfg.end}, stride {cfg.stride}) "
                           f"keeps no frame of {source.count()}")
    width, height = working_size(source.width, source.height, cfg.long_side)
    resize = (width, height) != (source.width, source.height)
    intrinsics = resolve_intrinsics(source, cfg).scaled(width, height)

    art = IngestArtifact(out)
    (out / art.FRAMES).mkdir(parents=True)
    stamps, names = [], []
    has_depth = source.has_depth()
    has_labels = has_clean = False
    for k, frame in enumerate(progress(source.frames(indices), len(indices), "ingest")):
        rgb = cv2.resize(frame.rgb, (width, height), interpolation=cv2.INTER_AREA) if resize else frame.rgb
        write_png(art.frame_path(k), rgb)
        if frame.depth is not None:
            depth = cv2.resize(frame.depth, (width, height), interpolation=cv2.INTER_NEAREST) if resize else frame.depth
            (out / art.DEPTH).mkdir(exist_ok=True)
            np.save(art.depth_path(k), depth.astype(np.float32))
        if frame.label is not None:
            label = cv2.resize(frame.label, (width, height), interpolation=cv2.INTER_NEAREST) if resize else frame.label
            (out / art.LABELS).mkdir(exist_ok=True)
            write_png(art.label_path(k), label.astype(np.uint16))
            has_labels = True
        if frame.clean is not None:
            clean = cv2.resize(frame.clean, (width, height), interpolation=cv2.INTER_AREA) if resize else frame.clean
            (out / art.CLEAN).mkdir(exist_ok=True)
            write_png(art.clean_path(k), clean)
            has_clean = True
        stamps.append(frame.timestamp)
        names.append(frame.name)
    if not stamps:
        raise DlreconError(f"{source.path}: no frame could be read")
    if len(stamps) < len(indices):  # a video whose frame count overstated its length
        indices = indices[:len(stamps)]

    meta = {"count": len(stamps), "width": width, "height": height, "timestamps": stamps, "names": names,
            "source_indices": indices, "source_kind": source.kind, "has_clean": has_clean}
    art.write_meta(meta, intrinsics.to_dict())

    gt = source.ground_truth()
    has_gt = False
    if gt is not None:
        gt_stamps, gt_poses = gt
        ia, ib = associate(np.array(stamps), gt_stamps, cfg.max_time_diff)
        poses = np.tile(np.eye(4), (len(stamps), 1, 1))
        valid = np.zeros(len(stamps), bool)
        poses[ia], valid[ia] = gt_poses[ib], True
        art.write_ground_truth(poses, valid, np.array(stamps))
        has_gt = bool(valid.any())
    objects = source.objects()
    if objects is not None:
        art.write_objects(objects)
    return IngestSummary(len(stamps), width, height, intrinsics, has_depth, has_gt, has_labels)


class FrameSet:
    """Read access to an ingest artifact folder (the layout is `IngestArtifact`'s)."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.artifact = art = IngestArtifact(self.folder)
        try:
            meta = json.loads((self.folder / art.META).read_text())
            self.intrinsics = Intrinsics.from_dict(json.loads((self.folder / art.INTRINSICS).read_text()))
        except FileNotFoundError as exc:
            raise DlreconError(f"{self.folder} is not an ingest folder ({Path(exc.filename).name} missing)") from None
        self.count: int = meta["count"]
        self.width: int = meta["width"]
        self.height: int = meta["height"]
        self.timestamps = np.asarray(meta["timestamps"], dtype=np.float64)
        self.names: list[str] = meta["names"]
        self.source_kind: str = meta.get("source_kind", "")
        self.has_depth = art.has(art.DEPTH)
        self.has_labels = art.has(art.LABELS)
        self.has_clean = art.has(art.CLEAN)

    def __len__(self) -> int:
        return self.count

    def _check(self, index: int) -> None:
        if not 0 <= index < self.count:
            raise IndexError(f"frame {index} outside 0..{self.count - 1}")

    def frame_path(self, index: int) -> Path:
        return self.artifact.frame_path(index)

    def rgb(self, index: int) -> np.ndarray:
        """uint8 [H, W, 3] RGB."""
        self._check(index)
        bgr = cv2.imread(str(self.artifact.frame_path(index)), cv2.IMREAD_COLOR)
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def depth(self, index: int) -> Optional[np.ndarray]:
        """float32 [H, W] metres (0 = no measurement), or None without depth."""
        self._check(index)
        if not self.has_depth:
            return None
        return np.load(self.artifact.depth_path(index))

    def label(self, index: int) -> Optional[np.ndarray]:
        """uint16 [H, W] dataset instance ids, or None."""
        self._check(index)
        if not self.has_labels:
            return None
        return cv2.imread(str(self.artifact.label_path(index)), cv2.IMREAD_UNCHANGED)

    def clean(self, index: int) -> Optional[np.ndarray]:
        """uint8 [H, W, 3] clean plate, or None."""
        self._check(index)
        path = self.artifact.clean_path(index)
        if not path.exists():
            return None
        return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

    def objects(self) -> Optional[dict]:
        return self.artifact.objects()

    def ground_truth(self) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """(poses [N, 4, 4] camera-to-world per frame, valid [N] bool), or None."""
        return self.artifact.ground_truth()

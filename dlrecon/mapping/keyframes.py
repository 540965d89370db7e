"""What the map stage reads: keyframes with pose, colour, depth, P_k and L_k, at the mapping resolution.

Artifacts (docs/ARTIFACTS.md): `ingest/` (frames, intrinsics, optional metric depth),
`precompute/` (labels, objects.json, optional depth EXR) and `track/` (poses.npz,
prob/*.exr, depth/*.exr at the BA grid).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import cv2
import numpy as np
import torch
from torch import Tensor

from dlrecon.errors import DlreconError
from dlrecon.gaussians import Camera
from dlrecon.geometry.camera import Intrinsics
from dlrecon.io.artifacts import PrecomputeArtifact, SegmentArtifact, TrackArtifact
from dlrecon.io.frames import FrameSet

log = logging.getLogger("dlrecon")


@dataclass
class Keyframe:
    """One keyframe. Mapping-resolution tensors are [h, w]; `*_full` arrays are at the working resolution [H, W]."""

    ordinal: int  # k, position in the keyframe list
    frame: int  # ingested frame index
    c2w: np.ndarray  # [4, 4] float64 camera-to-world
    rgb: Tensor  # [h, w, 3] float32 in [0, 1]
    depth: Tensor  # [h, w] float32, 0 = no depth (units of the poses)
    prob: Tensor  # [h, w] float32 P_k
    label: Tensor  # [h, w] int64 L_k (0 = none)
    prob_full: np.ndarray  # [H, W] float32 P_k
    label_full: np.ndarray  # [H, W] int64
    # [h, w] float32: the P of the loss weight, the free-space vote and the densify gate, where a false dynamic
    # costs little (map.prob_source=fused_loss: max(P_k, P_seg)); None: P_k, as p_i and pruning read
    loss_prob: Optional[Tensor] = None

    @property
    def weight_prob(self) -> Tensor:
        """[h, w] P of the loss weight 1 - P, the free-space vote and the densify gate: loss_prob, else P_k."""
        return self.prob if self.loss_prob is None else self.loss_prob


@dataclass
class MapInputs:
    keyframes: list[Keyframe]
    intrinsics: Intrinsics  # working resolution
    map_intrinsics: Intrinsics  # mapping resolution
    depth_source: str  # ingest | precompute | track
    metric: bool
    classes: dict[int, str] = field(default_factory=dict)


def camera_for(c2w: np.ndarray, intr: Intrinsics) -> Camera:
    """Rasterizer camera of a pose (camera-to-world) and OpenCV intrinsics (centres at integers -> +0.5)."""
    w2c = torch.from_numpy(np.linalg.inv(c2w)).float()
    return Camera(viewmat=w2c, fx=intr.fx, fy=intr.fy, cx=intr.cx + 0.5, cy=intr.cy + 0.5,
                  width=intr.width, height=intr.height)


def choose_depth_source(wanted: str, frames: FrameSet, precompute_dir: Path, track_dir: Path, metric: bool) -> str:
    """The depth the map uses: `auto` takes measured depth (ingest), then a depth model's (precompute),
    when the poses are metric; otherwise the BA depth of the track stage, which shares the poses' scale."""
    have = {
        "ingest": frames.has_depth,
        "precompute": PrecomputeArtifact(precompute_dir).has_depth,
        "track": TrackArtifact(track_dir).has_depth,
    }
    if wanted != "auto":
        if not have[wanted]:
            raise DlreconError(f"map.depth_source={wanted}: the {wanted} stage wrote no depth")
        if wanted != "track" and not metric:
            log.warning("map: %s depth is metric but the track poses are up to scale", wanted)
        return wanted
    order = ["ingest", "precompute", "track"] if metric else ["track"]
    for name in order:
        if have[name]:
            return name
    raise DlreconError("map: no depth available (no ingest/precompute depth and no track/depth)")


def far_plane(depth: np.ndarray, quantile: float, factor: float) -> float:
    """A keyframe's far plane: factor x the `quantile` of its valid depths (0 when it has none). BA depth has
    rays whose inverse depth went to ~0 (depths of 1e6 in a room 20 deep); a quantile ignores them."""
    valid = depth[depth > 0]
    return float(factor * np.quantile(valid, quantile)) if valid.size else 0.0


def segment_sources(seg: SegmentArtifact, prob_source: str) -> tuple[Optional[SegmentArtifact], Optional[SegmentArtifact], bool]:
    """(labels, seg_prob, loss_only) arguments of `load_inputs` from the segment stage's artifact: its labels when
    it made any, its P_seg when `prob_source` (map.prob_source) is "fused" or "fused_loss" (that needs the stage to
    have written P_seg), and whether P_seg reaches only the loss weight, free space and densify (fused_loss)."""
    fuse = prob_source in ("fused", "fused_loss")
    if fuse and not seg.has_prob:
        raise DlreconError(f"map.prob_source={prob_source} needs the segment stage's P_seg: set segment.enabled=true")
    return (seg if seg.has_labels else None), (seg if fuse else None), prob_source == "fused_loss"


def fuse_probability(p_track: np.ndarray, p_seg: Optional[np.ndarray]) -> np.ndarray:
    """The map's P float32 [H, W] from track's P_k and the segment stage's P_seg (both [H, W] in [0, 1]; None: P_k
    alone): their maximum. P_seg is 0 where no cue of the pass flagged a pixel, so there P_k stands; where the pass
    found a mover that track's flow missed (a walker P_k called static, a box at rest) its evidence is kept."""
    return p_track if p_seg is None else np.maximum(p_track, p_seg).astype(np.float32)


def load_inputs(ingest_dir: Path, precompute_dir: Path, track_dir: Path, scale: float,
                depth_source: str = "auto", far_quantile: float = 0.9, far_factor: float = 1.5,
                labels: Optional[PrecomputeArtifact] = None, seg_prob: Optional[SegmentArtifact] = None,
                loss_only: bool = False) -> MapInputs:
    """Read every keyframe, resized to `scale` x the working resolution; depths beyond the keyframe's
    `far_plane(depth, far_quantile, far_factor)` are clamped to it (far_quantile 1: no clamp). Labels and
    classes come from `labels` (the segment stage's artifact) when given, else from precompute. P is track's
    P_k, fused with `seg_prob`'s P_seg when given (`fuse_probability`; a keyframe without P_seg keeps P_k); with
    `loss_only` the fused P goes to `Keyframe.loss_prob` alone and `prob` / `prob_full` stay P_k."""
    frames = FrameSet(ingest_dir)
    pre, track = PrecomputeArtifact(precompute_dir), TrackArtifact(track_dir)
    lab = pre if labels is None else labels
    traj = track.trajectory()
    poses, metric = traj.poses, traj.metric
    kf_frames = [int(i) for i in traj.keyframes]
    source = choose_depth_source(depth_source, frames, precompute_dir, track_dir, metric)
    intr = frames.intrinsics
    w, h = max(8, round(frames.width * scale)), max(8, round(frames.height * scale))
    mintr = intr.scaled(w, h)
    classes = lab.classes()

    kfs = []
    for k, f in enumerate(kf_frames):
        rgb = cv2.resize(frames.rgb(f), (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        if source == "ingest":
            depth = frames.depth(f)
        else:
            depth = pre.depth(f) if source == "precompute" else track.depth(f)
            if depth is None:
                raise DlreconError(f"map: keyframe {f} has no {source} depth")
        depth = np.nan_to_num(depth.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        if depth.shape != (h, w):
            interp = cv2.INTER_LINEAR if depth.shape[0] < h else cv2.INTER_NEAREST
            valid = cv2.resize((depth > 0).astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
            depth = cv2.resize(depth, (w, h), interpolation=interp) * valid
        if far_quantile < 1.0:
            depth = np.minimum(depth, far_plane(depth, far_quantile, far_factor)).astype(np.float32)
        prob_full = track.prob(f)
        prob_full = np.zeros((frames.height, frames.width), np.float32) if prob_full is None else prob_full
        p_seg = None if seg_prob is None else seg_prob.prob(f)
        p_seg = None if p_seg is None else np.clip(np.nan_to_num(p_seg), 0.0, 1.0)
        prob_full = np.clip(np.nan_to_num(prob_full), 0.0, 1.0).astype(np.float32)
        fused = fuse_probability(prob_full, p_seg)
        if not loss_only:
            prob_full = fused
        label_full = lab.labels(f)
        label_full = (np.zeros((frames.height, frames.width), np.int64) if label_full is None
                      else label_full.astype(np.int64))
        prob = cv2.resize(prob_full, (w, h), interpolation=cv2.INTER_LINEAR)
        loss_prob = torch.from_numpy(cv2.resize(fused, (w, h), interpolation=cv2.INTER_LINEAR)) if loss_only else None
        label = cv2.resize(label_full.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST).astype(np.int64)
        kfs.append(Keyframe(k, f, poses[f].astype(np.float64), torch.from_numpy(rgb), torch.from_numpy(depth),
                            torch.from_numpy(prob), torch.from_numpy(label), prob_full, label_full, loss_prob))
    if not kfs:
        raise DlreconError(f"{track.poses_file} lists no keyframes")
    return MapInputs(kfs, intr, mintr, source, metric, classes)

"""Ground-truth stand-ins for the precompute and track artifacts of a generated scene.

For tests and benchmarks of the later stages in isolation: labels are the scene's
instance ids, poses are the ground truth, and P_k is `p_moving` on the mask of every
object whose volume moved by more than `min_motion` metres between the previous
keyframe and this one (else `p_static`). Layouts follow docs/ARTIFACTS.md.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np

from dlrecon.io.artifacts import PrecomputeArtifact, TrackArtifact
from dlrecon.io.frames import FrameSet
from dlrecon.scenes.dynamic import load_dynamic

BA_DOWNSCALE = 8  # track/depth lies on the 1/8 BA grid


def write_oracle_precompute(ingest_dir: Path, out: Path) -> dict:
    """precompute/labels/*.png and objects.json from the dataset labels that ingest copied."""
    frames = FrameSet(ingest_dir)
    if not frames.has_labels:
        raise ValueError(f"{ingest_dir} has no labels: the oracle needs a generated scene")
    classes = {int(k): v.get("class", "unknown") for k, v in (frames.objects() or {}).items()}
    art = PrecomputeArtifact(out)
    art.make_folders(depth=False)
    table: dict[int, dict] = {}
    for f in range(frames.count):
        lab = frames.label(f)
        art.write_labels(f, lab.astype(np.uint16))
        ids, counts = np.unique(lab, return_counts=True)
        for i, c in zip(ids.tolist(), counts.tolist()):
            if i == 0:
                continue
            row = table.setdefault(i, {"class": classes.get(i, "unknown"), "first_frame": f, "last_frame": f,
                                       "frames": 0, "pixels": 0})
            row["last_frame"], row["frames"], row["pixels"] = f, row["frames"] + 1, row["pixels"] + c
    art.write_objects({str(k): v for k, v in sorted(table.items())})
    return {"objects": len(table)}


def moving_objects(dynamic: dict, frame: int, previous: int, min_motion: float) -> set[int]:
    """Ids whose volume (AABB centre) moved more than min_motion metres between two frames."""
    out = set()
    for oid, obj in dynamic["objects"].items():
        recs = obj["frames"]
        a, b = recs[previous]["aabb"], recs[frame]["aabb"]
        ca, cb = np.mean(np.asarray(a, float), 0), np.mean(np.asarray(b, float), 0)
        if np.linalg.norm(ca - cb) > min_motion:
            out.add(int(oid))
    return out


def write_oracle_track(ingest_dir: Path, scene_dir: Path, out: Path, keyframe_stride: int = 4,
                       p_moving: float = 0.95, p_static: float = 0.05, min_motion: float = 0.01) -> dict:
    """track/poses.npz, keyframes.json, prob/*.exr and depth/*.exr from the ground truth."""
    frames = FrameSet(ingest_dir)
    gt = frames.ground_truth()
    if gt is None:
        raise ValueError(f"{ingest_dir} has no ground-truth poses")
    poses, _ = gt
    dynamic = load_dynamic(scene_dir)
    kfs = list(range(0, frames.count, keyframe_stride))
    probs, depths = {}, {}
    bw, bh = max(1, frames.width // BA_DOWNSCALE), max(1, frames.height // BA_DOWNSCALE)
    moving_log = {}
    for n, f in enumerate(kfs):
        prev = kfs[n - 1] if n else (kfs[1] if len(kfs) > 1 else f)
        moving = moving_objects(dynamic, f, prev, min_motion)
        lab = frames.label(f)
        prob = np.full(lab.shape, p_static, np.float32)
        if moving:
            prob[np.isin(lab, sorted(moving))] = p_moving
        probs[f] = prob
        depth = frames.depth(f)
        depths[f] = None if depth is None else cv2.resize(depth, (bw, bh), interpolation=cv2.INTER_NEAREST)
        moving_log[f] = sorted(moving)
    result = SimpleNamespace(cam_to_world=poses, keyframes=kfs, edges=[[a, b] for a, b in zip(kfs, kfs[1:])],
                             metric=True, prob=probs, depth=depths, residuals=[], intrinsics=None)
    TrackArtifact(out).write(result, frames.timestamps, frames.rgb)
    return {"keyframes": len(kfs), "moving": moving_log}

"""Stage `track`: keyframes, pixel-level dynamic probability P_k and probability-weighted dense BA.

Reads ingest (frames, intrinsics), precompute when present (object labels, metric depth) and, when
`track.use_feedback` is set, the map stage's P_post maps (`RUN/map/prob_post/NNNNNN.exr`) if they exist.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Optional

import cv2
import numpy as np
import torch

from dlrecon.io.exr import read_exr_channel, write_exr
from dlrecon.io.frames import FrameSet, frame_name
from dlrecon.io.tum import write_trajectory
from dlrecon.progress import progress
from dlrecon.tracking.ba import EXTENSION as BA_KERNELS
from dlrecon.tracking.degenerate import check_trackable
from dlrecon.tracking.preview import probability_png, trajectory_png
from dlrecon.tracking.tracker import Tracker, TrackInputs
from pipelines.runner import MANIFEST, Stage, StageContext

log = logging.getLogger("dlrecon")


def _complete(folder: Optional[Path]) -> bool:
    if folder is None or not (folder / MANIFEST).is_file():
        return False
    try:
        return json.loads((folder / MANIFEST).read_text()).get("status") == "complete"
    except json.JSONDecodeError:
        return False


def _reader(folder: Optional[Path], sub: str, ext: str, load):
    """frame -> array from folder/sub/NNNNNN.ext, or None where the file is missing."""
    def read(i: int):
        if folder is None:
            return None
        p = folder / sub / frame_name(i, ext)
        return load(p) if p.is_file() else None
    return read


def run(ctx: StageContext) -> dict:
    cfg = ctx.config.track
    frames = FrameSet(ctx.inputs["ingest"])
    check_trackable(frames.count, frames.rgb, cfg.min_frames, cfg.min_texture, cfg.min_motion_px)  # issue 19
    pre = ctx.inputs.get("precompute", ctx.run_dir / "precompute")
    pre = pre if _complete(pre) else None
    labels = _reader(pre, "labels", "png", lambda p: cv2.imread(str(p), cv2.IMREAD_UNCHANGED))
    depth = _reader(pre, "depth", "exr", lambda p: read_exr_channel(p, "Z"))
    post_dir = ctx.run_dir / "map"
    feedback = _reader(post_dir if cfg.use_feedback else None, "prob_post", "exr", lambda p: read_exr_channel(p, "P"))
    inputs = TrackInputs(frames.count, frames.timestamps, frames.intrinsics, frames.rgb, labels, depth, feedback)

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the window BA's small kernels run faster on one thread than on two
    try:
        BA_KERNELS.available()  # build the C++ kernels (once, with its own message) before the progress bar starts
        result = Tracker(cfg, inputs, progress).run()
    finally:
        torch.set_num_threads(threads)

    out = ctx.out
    np.savez(out / "poses.npz", poses=result.cam_to_world, timestamps=frames.timestamps,
             keyframes=np.array(result.keyframes, np.int64), metric=np.array(result.metric))
    write_trajectory(out / "trajectory.tum", frames.timestamps, result.cam_to_world)
    (out / "keyframes.json").write_text(json.dumps({"keyframes": result.keyframes, "edges": result.edges}))
    (out / "prob").mkdir()
    (out / "depth").mkdir()
    for f in result.keyframes:
        write_exr(out / "prob" / frame_name(f, "exr"), {"P": result.prob[f]})
        probability_png(out / "prob" / frame_name(f, "png"), result.prob[f], frames.rgb(f))
        write_exr(out / "depth" / frame_name(f, "exr"), {"Z": result.depth[f]})
    (out / "residuals.json").write_text(json.dumps(result.residuals))
    trajectory_png(out / "trajectory.png", result.cam_to_world, result.keyframes)

    final = [e for e in result.residuals if e["ba"] == "global"]
    summary = {"frames": frames.count, "keyframes": len(result.keyframes), "edges": len(result.edges),
               "metric": result.metric, "labels": pre is not None and (pre / "labels").is_dir(),
               "depth_prior": result.metric, "use_probability": cfg.use_probability,
               "feedback_used": len(result.feedback_used), "feedback_frames": result.feedback_used,
               "fill_fallbacks": result.fill_fallbacks,
               "global_rmse_px": final[-1]["rmse"] if final else None,
               "tracking_size": [result.size[0], result.size[1]] if result.size else None,
               "focal": result.focal, "sigma_median_px": float(np.median(result.sigmas)) if result.sigmas else None, "seeded_pairs": sum(s["seeded"] for s in result.seeded),
               "failed_pairs": len(result.seeded), "two_view_restarts": len(result.restarts)}
    if "estimate" in result.focal:
        log.info("track: focal length %.1f px estimated from the first frames (ingest guessed %.1f from the field of "
                 "view; %s; tracking pixels)", result.focal["estimate"], result.focal["guess"],
                 "used" if cfg.use_focal_estimate else "not used: track.use_focal_estimate=false")
    if result.intrinsics is not None and result.intrinsics.source == "track-estimate":
        (out / "intrinsics.json").write_text(json.dumps(result.intrinsics.to_dict(), indent=1))
    log.info("track: %d frames, %d keyframes, %d edges, %s%s", frames.count, len(result.keyframes), len(result.edges),
             "metric" if result.metric else "up to scale",
             f", P_post used for {len(result.feedback_used)} keyframes" if result.feedback_used else "")
    return summary


STAGE = Stage("track", inputs=("ingest", "precompute"), sections=("track",), run=run,
              summary="keyframes, pixel-level dynamic probability, probability-weighted dense BA, poses")

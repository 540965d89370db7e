"""Poses of the frames between keyframes.

Each non-keyframe was matched by flow against the keyframe before it while keyframes were chosen;
its pose is a motion-only BA against that keyframe's final pose and BA depth, started from the
interpolated pose. Where that fails (too few confident pixels, a non-finite fit), the documented fallback is SE(3) interpolation
between the neighbouring keyframes by timestamp.
"""

from __future__ import annotations

import torch

from dlrecon.geometry import se3


def interpolate(Ta: torch.Tensor, Tb: torch.Tensor, alpha: float) -> torch.Tensor:
    """Pose a fraction alpha in [0, 1] of the way from Ta to Tb [4, 4] along the geodesic: Ta exp(alpha log(Ta^-1 Tb))."""
    return Ta @ se3.exp(alpha * se3.log(se3.inverse(Ta) @ Tb))


def interpolated_world_to_cam(stamps: torch.Tensor, kf_frames: list[int], kf_poses: torch.Tensor, frame: int) -> torch.Tensor:
    """World-to-camera pose of `frame` interpolated between the keyframes around it (held past the ends)."""
    after = [n for n, f in enumerate(kf_frames) if f >= frame]
    if not after:
        return kf_poses[-1]
    b = after[0]
    if kf_frames[b] == frame or b == 0:
        return kf_poses[b]
    a = b - 1
    ta, tb, t = float(stamps[kf_frames[a]]), float(stamps[kf_frames[b]]), float(stamps[frame])
    alpha = (t - ta) / (tb - ta) if tb > ta else 0.5
    # interpolate camera-to-world (the camera's path), then invert back
    Ca, Cb = se3.inverse(kf_poses[a]), se3.inverse(kf_poses[b])
    return se3.inverse(interpolate(Ca, Cb, min(max(alpha, 0.0), 1.0)))

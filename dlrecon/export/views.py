"""Renders of a Gaussian map at given camera poses: colour, depth, opacity and the label vote."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Iterator

import numpy as np
import torch

from dlrecon.gaussians import Camera, rasterize
from dlrecon.geometry.camera import Intrinsics
from dlrecon.io.gaussians import GaussianArrays


@dataclass
class View:
    """One rendered view at the working resolution H x W."""

    color: np.ndarray  # [H, W, 3] float32 RGB in [0, 1] over a black background
    depth: np.ndarray  # [H, W] float32 camera z (map units), 0 where alpha < min_alpha (see render_views)
    alpha: np.ndarray  # [H, W] float32 accumulated opacity
    label: np.ndarray  # [H, W] int32 object id with the largest blended weight, 0 where none


def camera_for(pose_c2w: np.ndarray, intrinsics: Intrinsics) -> Camera:
    """The rasterizer's camera for a camera-to-world pose [4, 4] and OpenCV intrinsics (centres at integers)."""
    viewmat = torch.from_numpy(np.linalg.inv(np.asarray(pose_c2w, np.float64))).float()
    # the rasterizer puts pixel centres at +0.5 (gsplat's convention), OpenCV intrinsics at integers
    return Camera(viewmat=viewmat, fx=intrinsics.fx, fy=intrinsics.fy, cx=intrinsics.cx + 0.5,
                  cy=intrinsics.cy + 0.5, width=intrinsics.width, height=intrinsics.height)


def _quat_matrices(quats: np.ndarray) -> np.ndarray:
    """Unit (w, x, y, z) quaternions [M, 4] -> rotation matrices [M, 3, 3]."""
    q = quats / np.linalg.norm(quats, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], 1)


def whitening(gmap: GaussianArrays) -> np.ndarray:
    """Per Gaussian, W = diag(1/s) R^T [N, 3, 3] float32, so that Sigma^-1 = W^T W."""
    rot = _quat_matrices(gmap.quats.astype(np.float64))
    return (np.swapaxes(rot, 1, 2) * np.exp(-gmap.log_scales.astype(np.float64))[:, :, None]).astype(np.float32)


def surface_depth(gmap: GaussianArrays, top: np.ndarray, pose_c2w: np.ndarray, intrinsics: Intrinsics,
                  white: np.ndarray | None = None) -> np.ndarray:
    """Camera z [H, W] of the density peak along each pixel's ray of its most-contributing Gaussian (-1: none -> 0).

    Along the ray o + t d (d with camera z = 1) the Gaussian (mu, Sigma) peaks at
    t* = d^T Sigma^-1 (mu - o) / d^T Sigma^-1 d; for a flat Gaussian that is the
    ray's intersection with its plane. The blended centre depth is biased towards
    the camera on slanted surfaces by a good part of a Gaussian's radius, t* is not.
    `white` is `whitening(gmap)`, computed once when the caller renders many views of one map.
    """
    h, w = top.shape
    vv, uu = np.nonzero(top >= 0)
    idx = top[vv, uu]
    wi = (white if white is not None else whitening(gmap))[idx]
    pose = np.asarray(pose_c2w, np.float64)
    rays_c = np.stack([(uu - intrinsics.cx) / intrinsics.fx, (vv - intrinsics.cy) / intrinsics.fy,
                       np.ones(len(uu))], 1)
    rays_w = (rays_c @ pose[:3, :3].T).astype(np.float32)
    offset = gmap.means[idx] - pose[:3, 3].astype(np.float32)  # mu - o, float32 (3-4x faster than float64)
    a = np.einsum("mij,mj->mi", wi, rays_w)          # Sigma^-1/2 d, in the Gaussian's whitened frame
    b = np.einsum("mij,mj->mi", wi, offset)          # Sigma^-1/2 (mu - o)
    t = (a * b).sum(1) / np.maximum((a * a).sum(1), 1e-30)
    # a ray grazing a flat Gaussian could peak far from it: stay within 3 sigma of the centre's depth
    centre_z = offset @ pose[:3, 2].astype(np.float32)
    reach = 3.0 * np.exp(gmap.log_scales[idx].max(1))
    t = np.clip(t, centre_z - reach, centre_z + reach)
    depth = np.zeros((h, w), np.float32)
    depth[vv, uu] = np.maximum(t, 0.0)
    return depth


def render_views(gmap: GaussianArrays, poses_c2w: Iterable[np.ndarray], intrinsics: Intrinsics,
                 min_alpha: float = 0.5, backend: str = "auto", depth_mode: str = "surface") -> Iterator[View]:
    """Render `gmap` at each camera-to-world pose [4, 4]; yields one View per pose, in order.

    depth_mode "surface": `surface_depth` of the most-contributing Gaussian; "blend": the
    alpha-normalised blend of the Gaussians' centre depths, sum d_i a_i T_i / sum a_i T_i.
    """
    if depth_mode not in ("surface", "blend"):
        raise ValueError(f"depth_mode must be surface or blend, got {depth_mode!r}")
    t = {k: torch.from_numpy(v) for k, v in gmap.arrays().items()}
    labels = t["label"].long()
    white = whitening(gmap) if depth_mode == "surface" and len(gmap) else None
    with torch.no_grad():
        for pose in poses_c2w:
            if len(gmap) == 0:
                h, w = intrinsics.height, intrinsics.width
                yield View(np.zeros((h, w, 3), np.float32), np.zeros((h, w), np.float32),
                           np.zeros((h, w), np.float32), np.zeros((h, w), np.int32))
                continue
            out = rasterize(t["means"], t["log_scales"], t["quats"], t["opacity_logits"], t["colors"],
                            camera_for(pose, intrinsics), labels=labels, backend=backend)
            alpha = out.alpha.numpy().astype(np.float32)
            if depth_mode == "surface":
                depth = surface_depth(gmap, out.top_index.numpy(), pose, intrinsics, white)
            else:
                depth = out.depth.numpy() / np.maximum(alpha, 1e-6)
            depth = np.where(alpha >= min_alpha, depth, 0.0)
            yield View(np.clip(out.color.numpy(), 0.0, 1.0).astype(np.float32), depth.astype(np.float32), alpha,
                       out.label.numpy().astype(np.int32))

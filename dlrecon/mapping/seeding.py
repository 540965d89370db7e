"""Growth of the map: new Gaussians from a keyframe's pixels.

Pixels on a stride seed Gaussians where the current map renders little (alpha below
`seed_alpha`) or where the observation lies clearly in front of the rendered surface
(something new, e.g. an object that moved there). Moving pixels seed too: dynamic
objects are removed in 3D, by label. Labels of the global dynamic set seed nothing.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from dlrecon.geometry.camera import Intrinsics

from .keyframes import Keyframe


def seed_mask(kf: Keyframe, alpha: Tensor | None, depth_render: Tensor | None, stride: int, seed_alpha: float,
              depth_ratio: float, skip_labels: set[int], max_prob: float | None = None) -> Tensor:
    """[h, w] bool: the pixels that seed a Gaussian. alpha, depth_render: the map's render at kf ([h, w]) or None;
    max_prob: pixels whose P_k exceeds it seed nothing (None: every pixel may seed, as in the paper)."""
    h, w = kf.depth.shape
    grid = torch.zeros((h, w), dtype=torch.bool)
    grid[stride // 2::stride, stride // 2::stride] = True
    mask = grid & (kf.depth > 0)
    if alpha is not None:
        surface = depth_render / alpha.clamp(min=1e-6)
        new = (alpha < seed_alpha) | (kf.depth < depth_ratio * surface)
        mask &= new
    if max_prob is not None:
        mask &= kf.prob <= max_prob
    if skip_labels:
        skip = torch.tensor(sorted(skip_labels), dtype=torch.int64)
        mask &= ~torch.isin(kf.label, skip)
    return mask


def seed_gaussians(kf: Keyframe, intr: Intrinsics, mask: Tensor, stride: int, init_opacity: float) -> dict[str, Tensor]:
    """New Gaussians for the pixels of `mask` ([h, w] bool), in the layout `GaussianMap.add` takes.

    Centre: the pixel back-projected at its depth (world frame of kf.c2w). Scale: isotropic, the
    footprint of `stride` pixels at that depth (metres). Colour, p_i, l_i from the pixel; k_i = kf.ordinal.
    """
    v, u = torch.nonzero(mask, as_tuple=True)
    z = kf.depth[v, u].double()
    x = (u.double() - intr.cx) / intr.fx * z
    y = (v.double() - intr.cy) / intr.fy * z
    cam = torch.stack([x, y, z], dim=1)
    c2w = torch.from_numpy(kf.c2w)
    world = cam @ c2w[:3, :3].T + c2w[:3, 3]
    m = world.shape[0]
    sigma = z * stride / (0.5 * (intr.fx + intr.fy))
    quats = torch.zeros((m, 4))
    quats[:, 0] = 1.0
    return {
        "means": world.float(),
        "log_scales": torch.log(sigma.float())[:, None].expand(m, 3).clone(),
        "quats": quats,
        "opacity_logits": torch.full((m,), math.log(init_opacity / (1 - init_opacity))),
        "colors": kf.rgb[v, u].float(),
        "prob": kf.prob[v, u].float(),
        "label": kf.label[v, u].int(),
        "created_kf": torch.full((m,), kf.ordinal, dtype=torch.int32),
    }


def sample_points(kf: Keyframe, intr: Intrinsics, count: int, seed: int = 0) -> np.ndarray:
    """[M, 3] world points back-projected from up to `count` random pixels with depth (for covisibility)."""
    v, u = np.nonzero(kf.depth.numpy() > 0)
    if len(v) > count:
        pick = np.random.default_rng(seed + kf.ordinal).choice(len(v), count, replace=False)
        v, u = v[pick], u[pick]
    z = kf.depth.numpy()[v, u].astype(np.float64)
    cam = np.stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z], 1)
    return cam @ kf.c2w[:3, :3].T + kf.c2w[:3, 3]


def covisibility(points: np.ndarray, c2w: np.ndarray, intr: Intrinsics) -> float:
    """Share of world points [M, 3] that fall inside the view c2w ([4, 4]) in front of the camera."""
    if len(points) == 0:
        return 0.0
    w2c = np.linalg.inv(c2w)
    p = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = p[:, 2]
    ok = z > 1e-3
    zs = np.where(ok, z, 1.0)
    u = intr.fx * p[:, 0] / zs + intr.cx
    v = intr.fy * p[:, 1] / zs + intr.cy
    ok &= (u >= -0.5) & (u < intr.width - 0.5) & (v >= -0.5) & (v < intr.height - 0.5)
    return float(ok.mean())

"""What the static map keeps: Gaussians the keyframes observed, and none a moving object left behind.

- View support (no floaters): keyframe k sees a Gaussian when its centre projects into k's image in
  front of the camera and no farther than `far_factor` x the depth k observed along that ray (the
  largest depth within `grow_px` pixels, so a depth edge does not cut a surface off). A Gaussian that
  fewer than `min_views` keyframes see was never confirmed by a second view, or lies beyond every
  observed surface: a floater.
- Hidden (no floaters under a floor): a Gaussian that lies behind the map's own rendered surface at every
  keyframe it projects into, and is no pixel's most-contributing Gaussian, was seeded from depth that ran too
  far (monocular BA depth at a grazing floor): no keyframe shows it, a 3D viewer would.
- Free space (no ghosts in a mover's wake): a Gaussian whose centre lies well in front of what static keyframes
  observed along its ray (they see through it to a farther surface) in at least two keyframes, and in more of
  them than agree with it, sits where no static surface is: a mover's wake. Views carve such Gaussians nearly
  transparent but never quite away; this test needs no opacity.
  With the vote `static_views` (ours, issue 22): a view that calls the pixel moving (P_k above max_prob) does not
  agree either (a walker seen in his own frames agrees with himself). With `vacated`, that and a Gaussian seen
  through in >= 2 keyframes after the last keyframe that agrees with it goes however many agreed before: a surface that stood there for a while and
  left (a walker the tracker missed, a box carried away). A static surface agrees with the views of every time
  that look at it. (Not before the first agreement: the earliest keyframes' monocular depth can lie beyond a
  surface that every later keyframe agrees on; docs/BENCH_MAP.md, 2026-12-18 `ghost`.)
- Dynamic split (no ghosts): Gaussians whose dynamic probability p_i stays above a threshold (objects
  the map never confirmed as dynamic, or fragments of them) leave the static map for their own file.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from dlrecon.geometry.camera import Intrinsics

from .keyframes import Keyframe


def project_centres(pts: Tensor, c2w: np.ndarray, intr: Intrinsics, shape: tuple[int, int]):
    """Centres pts [N, 3] (world, float64) in a camera c2w [4, 4]: (indices [M] of those in front of it whose
    pixel (u, v), rounded, lies in an image of `shape` (h, w); their u [M], v [M] long; their depth z [M])."""
    w2c = torch.from_numpy(np.linalg.inv(c2w))
    p = pts @ w2c[:3, :3].T + w2c[:3, 3]
    z = p[:, 2]
    ok = z > 1e-6
    zs = torch.where(ok, z, torch.ones_like(z))
    u = torch.floor(intr.fx * p[:, 0] / zs + intr.cx + 0.5)
    v = torch.floor(intr.fy * p[:, 1] / zs + intr.cy + 0.5)
    h, w = shape
    ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
    idx = torch.nonzero(ok).squeeze(1)
    return idx, u[idx].long(), v[idx].long(), z[idx]


def view_support(means: Tensor, keyframes: list[Keyframe], intr: Intrinsics, far_factor: float,
                 grow_px: int = 2) -> Tensor:
    """[N] int32: how many keyframes see each centre of means [N, 3] (world). intr: the keyframes'
    (mapping) intrinsics; keyframe depth 0 = no observation (such a ray counts up to the keyframe's far
    plane, far_factor x its largest observed depth)."""
    assert means.dim() == 2 and means.shape[1] == 3, f"means must be [N, 3], got {list(means.shape)}"
    count = torch.zeros(means.shape[0], dtype=torch.int32)
    pts = means.detach().double()
    for kf in keyframes:
        depth = kf.depth.double()
        if not bool((depth > 0).any()):
            continue
        k = 2 * grow_px + 1
        near_max = torch.nn.functional.max_pool2d(depth[None, None], k, 1, grow_px)[0, 0]
        far = float(depth.max())
        near_max = torch.where(near_max > 0, near_max, torch.full_like(near_max, far))
        idx, u, v, z = project_centres(pts, kf.c2w, intr, depth.shape)
        d = near_max[v, u]
        seen = z <= far_factor * d
        count[idx[seen]] += 1
    return count


def floaters(means: Tensor, keyframes: list[Keyframe], intr: Intrinsics, min_views: int, far_factor: float) -> Tensor:
    """[N] bool: the Gaussians fewer than min_views keyframes see (`view_support`)."""
    return view_support(means, keyframes, intr, far_factor) < min_views


def observed_bounds(keyframes: list[Keyframe], intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """(lo [3], hi [3]): the axis-aligned box of every keyframe's back-projected depth (world)."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for kf in keyframes:
        d = kf.depth.numpy()
        v, u = np.nonzero(d > 0)
        if not len(v):
            continue
        z = d[v, u].astype(np.float64)
        cam = np.stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z], 1)
        world = cam @ kf.c2w[:3, :3].T + kf.c2w[:3, 3]
        lo, hi = np.minimum(lo, world.min(0)), np.maximum(hi, world.max(0))
    return lo, hi


def hidden(means: Tensor, views, intr: Intrinsics, margin: float, min_alpha: float = 0.5) -> Tensor:
    """[N] bool: the Gaussians the map itself hides in every keyframe.

    `views`: per keyframe (c2w [4, 4], depth [h, w] = sum d_i a_i T_i, alpha [h, w], top_index [h, w]) of the map
    rendered there, at the intrinsics `intr`. A centre is in front at a keyframe when it projects into the image, in
    front of the camera, onto a pixel the map covers (alpha >= min_alpha) and no farther than (1 + margin) x the
    rendered depth there (depth / alpha); a pixel the map leaves uncovered cannot hide it. A Gaussian that projects
    into some keyframe, is in front in none and is no pixel's most-contributing Gaussian lies behind the map's
    surface wherever it is looked at: a floater under a floor or behind a wall, from depth that ran too far."""
    n = means.shape[0]
    pts = means.detach().double()
    projected = torch.zeros(n, dtype=torch.bool)
    front = torch.zeros(n, dtype=torch.bool)
    top = torch.zeros(n, dtype=torch.bool)
    for c2w, depth, alpha, top_index in views:
        if top_index is not None:  # (the CUDA rasterizer gives none)
            t = top_index.reshape(-1)
            top[t[t >= 0]] = True
        idx, u, v, z = project_centres(pts, c2w, intr, depth.shape)
        projected[idx] = True
        a = alpha.double()[v, u]
        d = depth.double()[v, u] / a.clamp_min(1e-9)
        front[idx[(a < min_alpha) | (z <= (1.0 + margin) * d)]] = True
    return projected & ~front & ~top


def free_space(means: Tensor, keyframes: list[Keyframe], intr: Intrinsics, margin: float, max_prob: float = 0.5,
               grow_px: int = 2, vote: str = "count") -> Tensor:
    """[N] bool: Gaussians that static observations see through. At keyframe k a centre (depth z, pixel (u, v)) is
    seen through when even the nearest observed depth within `grow_px` pixels lies beyond (1 + margin) z and
    P_k there is at most max_prob; it agrees with k when z lies within [d_min / (1 + margin), d_max (1 + margin)]
    of the depths observed there. Seen through in >= 2 keyframes and in more than agree: free space.
    vote: count = any agreeing depth counts; static_views = agreement needs P_k <= max_prob too; vacated = that, and
    >= 2 see-through keyframes after the last agreeing one are free space as well (keyframes in time order; see the
    module's docstring).
    intr: the keyframes' (mapping) intrinsics; depth 0 = no observation (says nothing)."""
    assert means.dim() == 2 and means.shape[1] == 3, f"means must be [N, 3], got {list(means.shape)}"
    assert vote in ("count", "static_views", "vacated"), f"unknown free-space vote {vote!r}"
    n = means.shape[0]
    through = torch.zeros(n, dtype=torch.int32)
    agree = torch.zeros(n, dtype=torch.int32)
    since = torch.zeros(n, dtype=torch.int32)  # see-throughs since the last agreeing keyframe
    pts = means.detach().double()
    k = 2 * grow_px + 1
    for kf in keyframes:
        depth = kf.depth.double()
        if not bool((depth > 0).any()):
            continue
        big = torch.where(depth > 0, depth, torch.full_like(depth, float("inf")))
        d_min = -torch.nn.functional.max_pool2d(-big[None, None], k, 1, grow_px)[0, 0]
        d_max = torch.nn.functional.max_pool2d(depth[None, None], k, 1, grow_px)[0, 0]
        idx, u, v, z = project_centres(pts, kf.c2w, intr, depth.shape)
        observed = depth[v, u] > 0
        lo, hi = d_min[v, u], d_max[v, u]
        static = kf.weight_prob[v, u].double() <= max_prob
        seen_through = observed & (lo > (1.0 + margin) * z) & static
        agrees = observed & (z >= lo / (1.0 + margin)) & (z <= hi * (1.0 + margin))
        if vote != "count":
            agrees &= static
        if vote == "vacated":
            since[idx[seen_through]] += 1
            since[idx[agrees]] = 0
        through[idx[seen_through]] += 1
        agree[idx[agrees]] += 1
    out = (through >= 2) & (through > agree)
    if vote == "vacated":
        out |= since >= 2
    return out

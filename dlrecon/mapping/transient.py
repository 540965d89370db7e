"""Pixels a keyframe sees through the map: the loss ignores them (issue 22, "the background behind movers").

Monocular BA depth on a moving object is wrong, and wrong in one direction on the scenes we measured: a walker
that moves with the camera has less parallax than the room, so the BA puts him 1.3-2.2x as deep as the wall
behind him (generator moved_box seed 5: 19 of its 23 keyframes). Where the tracker's P_k misses him, the map's loss
asks for his colour at that depth, so it carves the wall and paints him on what lies behind it: a ghost that
shows in every nearby view.

A static world never shows a surface far behind an opaque one that other keyframes built. A pixel whose observed
depth lies more than `margin` behind the map's rendered surface (depth / alpha, where alpha >= `min_alpha`), and
whose colour disagrees with the render there (`color_tol`, mean absolute difference over a 5x5 box; 0: depth
alone), is taken as transient for that view: its loss weight is 0, as if P were 1. A floater in front of the
true surface is kept out of this test by the colour term only when it took the colour of that surface.
"""

from __future__ import annotations

import torch
from torch import Tensor

BOX_PX = 5  # the colour test compares box means: a pose error of a pixel at an edge is no disagreement
GROW_PX = 1  # the mask is grown by this (the boundary pixels mix the object's colour in)


def see_through(color: Tensor, depth: Tensor, alpha: Tensor, target_color: Tensor, target_depth: Tensor,
                margin: float, color_tol: float, min_alpha: float = 0.9) -> Tensor:
    """[h, w] bool: the pixels of a view that see through the map. color [h, w, 3], depth (sum d_i a_i T_i) and
    alpha [h, w]: the map rendered at the view; target_color [h, w, 3], target_depth [h, w] (0 = none): the view."""
    if color.shape != target_color.shape or depth.shape != target_depth.shape or alpha.shape != depth.shape:
        raise ValueError(f"see_through: shapes differ: render {list(color.shape)}/{list(depth.shape)}, "
                         f"view {list(target_color.shape)}/{list(target_depth.shape)}")
    surface = depth / alpha.clamp(min=1e-6)
    mask = (alpha >= min_alpha) & (target_depth > (1.0 + margin) * surface)
    if color_tol > 0:
        diff = (color - target_color).abs().mean(dim=2)[None, None]
        diff = torch.nn.functional.avg_pool2d(diff, BOX_PX, 1, BOX_PX // 2, count_include_pad=False)[0, 0]
        mask &= diff > color_tol
    if GROW_PX:
        k = 2 * GROW_PX + 1
        mask = torch.nn.functional.max_pool2d(mask.float()[None, None], k, 1, GROW_PX)[0, 0] > 0
    return mask

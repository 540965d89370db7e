"""The readable PyTorch twin of the C++ rasterizer (`csrc/rasterize.cpp`).

Same maths, said densely: for each 16x16 tile, every pixel meets every Gaussian whose
alpha >= 1/255 box touches the tile, in depth order; autograd does the backward.
It is slow and memory hungry, and it is the definition the kernel is tested against.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .projection import ALPHA_MIN, alpha_bboxes

TILE = 16
ALPHA_MAX = 0.99  # alpha clamp (3DGS)
T_MIN = 1e-4  # a pixel stops when its transmittance would fall below this (3DGS)


def rasterize_2d_reference(
    means2d: Tensor,  # [N, 2] pixels
    conics: Tensor,  # [N, 3] (a, b, c)
    opacities: Tensor,  # [N]
    features: Tensor,  # [N, K] anything blended per pixel (colour, depth, ...)
    depths: Tensor,  # [N] sort key, front first
    width: int,
    height: int,
    labels: Tensor | None = None,  # [N] int64, for voting
) -> dict[str, Tensor]:
    """Front-to-back alpha blending of 2D Gaussians.

    Returns features [H, W, K] = sum_i f_i a_i T_i, transmittance [H, W] = prod_i (1 - a_i),
    and without gradient: top_index [H, W] (most-contributing Gaussian, -1 if none),
    contributors [H, W] (count), visible [N] bool, label [H, W] (only with labels).
    """
    n, k = features.shape
    dtype = features.dtype
    order = torch.argsort(depths.detach(), stable=True)
    box = alpha_bboxes(means2d, conics, opacities)[order]  # [N, 4]
    out_feat = features.new_zeros(height, width, k)
    out_t = features.new_ones(height, width)
    top_index = torch.full((height, width), -1, dtype=torch.int64)
    contributors = torch.zeros((height, width), dtype=torch.int32)
    visible = torch.zeros(n, dtype=torch.bool)
    label_map = torch.zeros((height, width), dtype=torch.int64) if labels is not None else None
    if labels is not None:
        label_values, label_ids = torch.unique(labels, return_inverse=True)

    for y0 in range(0, height, TILE):
        for x0 in range(0, width, TILE):
            x1, y1 = min(x0 + TILE, width), min(y0 + TILE, height)
            hit = (box[:, 0] <= x1) & (box[:, 1] >= x0) & (box[:, 2] <= y1) & (box[:, 3] >= y0)
            idx = order[hit]  # [L] depth sorted
            if idx.numel() == 0:
                continue
            ys, xs = torch.meshgrid(
                torch.arange(y0, y1, dtype=dtype) + 0.5, torch.arange(x0, x1, dtype=dtype) + 0.5, indexing="ij"
            )
            dx = means2d[idx, 0][None, :] - xs.reshape(-1, 1)  # [P, L]
            dy = means2d[idx, 1][None, :] - ys.reshape(-1, 1)
            a, b, c = conics[idx].unbind(-1)
            power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
            alpha = torch.clamp(opacities[idx] * torch.exp(power), max=ALPHA_MAX)
            alpha = torch.where((power > 0) | (alpha < ALPHA_MIN), torch.zeros_like(alpha), alpha)
            # A Gaussian that would take T below T_MIN ends the pixel: it and all behind it are dropped.
            keep = torch.cumprod(1.0 - alpha.detach(), dim=1) >= T_MIN
            alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
            trans = torch.cumprod(1.0 - alpha, dim=1)  # [P, L] T after each Gaussian
            t_before = torch.cat([torch.ones_like(trans[:, :1]), trans[:, :-1]], dim=1)
            weight = alpha * t_before  # [P, L]
            out_feat[y0:y1, x0:x1] = (weight @ features[idx]).reshape(y1 - y0, x1 - x0, k)
            out_t[y0:y1, x0:x1] = trans[:, -1].reshape(y1 - y0, x1 - x0)
            with torch.no_grad():
                contrib = weight > 0
                wmax, arg = weight.max(dim=1)
                top_index[y0:y1, x0:x1] = torch.where(wmax > 0, idx[arg], -1).reshape(y1 - y0, x1 - x0)
                contributors[y0:y1, x0:x1] = contrib.sum(1).reshape(y1 - y0, x1 - x0).int()
                visible[idx[contrib.any(0)]] = True
                if label_map is not None:
                    votes = weight.new_zeros(weight.shape[0], len(label_values))
                    votes.index_add_(1, label_ids[idx], weight)
                    vmax, win = votes.max(dim=1)
                    label_map[y0:y1, x0:x1] = torch.where(vmax > 0, label_values[win], 0).reshape(y1 - y0, x1 - x0)
    if features.requires_grad and not out_feat.requires_grad:
        out_feat = out_feat + 0.0 * features.sum()  # nothing drawn: keep the graph connected
    out = {
        "features": out_feat,
        "transmittance": out_t,
        "top_index": top_index,
        "contributors": contributors,
        "visible": visible,
    }
    if label_map is not None:
        out["label"] = label_map
    return out

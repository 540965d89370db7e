"""Adaptive density control (3DGS): clone small and split large Gaussians with a large screen-space
gradient, prune transparent and oversized ones. The edits go through `GaussianMap`, which keeps the
Adam state in step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .model import GaussianMap


@dataclass
class DensifyRule:
    grad_threshold: float  # mean |dL/dmean2d| in 3DGS normalised units (pixels x width / 2)
    dense_extent: float  # metres: Gaussians with a max scale below this are cloned, above it split
    min_opacity: float  # prune below this opacity
    max_scale: float  # metres: prune Gaussians larger than this
    max_gaussians: int  # never grow beyond this many


class GradientStats:
    """Accumulates the screen-space mean gradient per Gaussian over renders, and which Gaussians a render
    blocked from densification (`blocked`: their centre lay on a pixel that render excludes)."""

    def __init__(self, n: int):
        self.reset(n)

    def reset(self, n: int) -> None:
        self.grad = torch.zeros(n)
        self.count = torch.zeros(n)
        self.blocked = torch.zeros(n, dtype=torch.bool)

    def add(self, means2d_grad: Tensor, visible: Tensor, width: int, height: int, blocked: Tensor | None = None) -> None:
        """means2d_grad [N, 2] pixels; visible [N] bool; blocked [N] bool or None: Gaussians this render keeps
        from the next densification round. Scaled like gsplat to 3DGS's NDC units."""
        if means2d_grad is None or self.grad.shape[0] != visible.shape[0]:
            return
        if blocked is not None:
            self.blocked |= blocked & visible
        g = means2d_grad.detach().clone()
        g[:, 0] *= width / 2.0
        g[:, 1] *= height / 2.0
        norm = g.norm(dim=1)
        self.grad += torch.where(visible, norm, torch.zeros_like(norm))
        self.count += visible.float()

    def mean(self) -> Tensor:
        return self.grad / self.count.clamp(min=1)


def densify_and_prune(gmap: GaussianMap, stats: GradientStats, rule: DensifyRule,
                      generator: torch.Generator | None = None) -> dict[str, int]:
    """One round of clone / split / prune (no Gaussian `stats.blocked` grows); returns the counts."""
    out = {"cloned": 0, "split": 0, "pruned": 0}
    n = len(gmap)
    if n and stats.grad.shape[0] == n:
        high = (stats.mean() > rule.grad_threshold) & (stats.count > 0) & ~stats.blocked
        room = max(0, rule.max_gaussians - n)
        if int(high.sum()) > room:  # keep the largest gradients when near the cap
            idx = torch.nonzero(high).squeeze(1)
            top = stats.mean()[idx].argsort(descending=True)[:room]
            high = torch.zeros_like(high)
            high[idx[top]] = True
        big = gmap.scales.max(dim=1).values > rule.dense_extent
        out["cloned"] = gmap.clone(high & ~big)
        split_mask = torch.cat([high & big, torch.zeros(len(gmap) - n, dtype=torch.bool)])
        out["split"] = gmap.split(split_mask, generator=generator)
    if len(gmap):
        bad = (gmap.opacities < rule.min_opacity) | (gmap.scales.max(dim=1).values > rule.max_scale)
        out["pruned"] = gmap.remove(bad)
    stats.reset(len(gmap))
    return out

"""Object-level dynamic probability and the map-to-pixel feedback (DL-SLAM, stage map).

- recency weights  w_i = exp(-delta (k - k_i))
- object probability  p_o = sum_i w_i p_i / sum_i w_i  over the Gaussians labelled o
- confirmation: p_o > tau_prune for `confirm` consecutive keyframes puts o in the global dynamic set
- feedback: P' = P^ ** gamma, P_post = P' P / (P' P + (1 - P')(1 - P))
- ours (issue 23): a confirmed id stays "the removed object" in a view only while its area there is at most
  `area_factor` x its area when it was confirmed; a segmenter that hands the id to a larger region later
  (the floor the box stood on) names a new object, which the map masks and skips no more (`consistent_ids`)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable

import numpy as np
import torch
from torch import Tensor

# Probabilities are clamped to [EPS, 1 - EPS] before the Bayesian fusion so that 0/0 cannot happen.
EPS = 1e-4


def recency_weights(created_kf: Tensor, k: int, delta: float) -> Tensor:  # [N] int -> [N] float
    """w_i = exp(-delta (k - k_i)); k and k_i are keyframe ordinals."""
    return torch.exp(-delta * (k - created_kf.to(torch.float64))).to(torch.float32)


def object_probabilities(prob: Tensor, label: Tensor, created_kf: Tensor, k: int, delta: float) -> dict[int, float]:
    """p_o for every label o != 0 present in the map. prob, label, created_kf: [N]."""
    w = recency_weights(created_kf, k, delta).double()
    lab = label.long()
    keep = lab != 0
    if not bool(keep.any()):
        return {}
    ids, inv = torch.unique(lab[keep], return_inverse=True)
    num = torch.zeros(len(ids), dtype=torch.float64).index_add_(0, inv, w[keep] * prob[keep].double())
    den = torch.zeros(len(ids), dtype=torch.float64).index_add_(0, inv, w[keep])
    return {int(i): float(n / d) for i, n, d in zip(ids, num, den) if d > 0}


def label_areas(label: Tensor) -> dict[int, float]:
    """Share of the view (pixels / all pixels) of every label id != 0 in a [h, w] integer label image: a share,
    so that areas compare across resolutions (the map's coarse keyframes, the fine pass's, refine's)."""
    counts = torch.bincount(label.reshape(-1).long().clamp(min=0))
    n = max(label.numel(), 1)
    return {int(i): float(counts[i]) / n for i in torch.nonzero(counts).squeeze(1).tolist() if i != 0}


def consistent_ids(confirmed: Iterable[int], ref_areas: dict[int, float], areas: dict[int, float],
                   factor: float) -> list[int]:
    """The confirmed ids that still name the removed object in a view whose label areas are `areas`: those
    whose area there is at most `factor` x their area at confirmation (`ref_areas`). An id without a recorded
    area, or factor 0, always does (the rule off)."""
    out = []
    for o in sorted(confirmed):
        ref = ref_areas.get(o)
        if factor <= 0 or ref is None or areas.get(o, 0) <= factor * ref:
            out.append(o)
    return out


def power_scale(rendered: np.ndarray | Tensor, gamma: float):
    """P' = P^ ** gamma (rendered probability clipped to [0, 1] first)."""
    if isinstance(rendered, Tensor):
        return rendered.clamp(0.0, 1.0) ** gamma
    return np.clip(rendered, 0.0, 1.0) ** gamma


def bayes_fuse(p_map, p_pixel):
    """P_post = P' P / (P' P + (1 - P')(1 - P)), both clamped to [EPS, 1 - EPS]; numpy or torch."""
    lib = torch if isinstance(p_map, Tensor) else np
    a = lib.clip(p_map, EPS, 1 - EPS) if lib is np else p_map.clamp(EPS, 1 - EPS)
    b = lib.clip(p_pixel, EPS, 1 - EPS) if lib is np else p_pixel.clamp(EPS, 1 - EPS)
    return a * b / (a * b + (1 - a) * (1 - b))


@dataclass
class DynamicObjectSet:
    """The global dynamic set with the temporal confirmation protocol.

    update(k, p_o) counts, per object, the consecutive keyframes with p_o > tau_prune and
    returns the objects confirmed at this keyframe; objects absent from p_o keep no streak.
    """

    tau_prune: float
    confirm: int
    streak: dict[int, int] = field(default_factory=dict)
    confirmed: dict[int, int] = field(default_factory=dict)  # id -> keyframe ordinal of confirmation
    areas: dict[int, float] = field(default_factory=dict)  # ours: id -> its largest share of a view over the confirming streak

    def update(self, k: int, p_o: dict[int, float], counts: bool = True, seen: set[int] | None = None) -> list[int]:
        """counts=False (ours): this keyframe's evidence is not trusted, every streak stays as it was;
        seen (ours): the ids this keyframe sees; the others' streaks stay as they were (no fresh evidence)."""
        new = []
        for o in list(self.streak):
            if o not in p_o:
                self.streak.pop(o)
        if not counts:
            return new
        for o, p in p_o.items():
            if o in self.confirmed or (seen is not None and o not in seen):
                continue
            self.streak[o] = self.streak.get(o, 0) + 1 if p > self.tau_prune else 0
            if self.streak[o] >= self.confirm:
                self.confirmed[o] = k
                new.append(o)
        return new

    def __contains__(self, o: int) -> bool:
        return o in self.confirmed

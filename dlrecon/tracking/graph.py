"""The keyframe graph: directed edges (i, j) with flow targets and confidences for i's grid pixels."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class Edge:
    i: int                    # source keyframe ordinal
    j: int                    # target keyframe ordinal
    target: np.ndarray        # [P, 2] pixels: where i's grid pixels land in j
    confidence: np.ndarray    # [P] flow confidence in [0, 1]
    kind: str = "sequential"  # sequential | proximity


class KeyframeGraph:
    def __init__(self):
        self.edges: dict[tuple[int, int], Edge] = {}

    def add(self, edge: Edge) -> None:
        self.edges[(edge.i, edge.j)] = edge

    def pairs(self) -> list[list[int]]:
        return [[i, j] for (i, j) in sorted(self.edges)]

    def tensors(self, members: list[int], weight_of: dict[int, np.ndarray]) -> tuple[torch.Tensor, ...]:
        """Edges with both ends in `members` (keyframe ordinals), in local indices 0..len(members)-1.

        Returns ii [E], jj [E] (long), targets [E, P, 2] and weights [E, P] (float64), where each edge's
        weight is its flow confidence times weight_of[i] [P] (e.g. 1 - P_i).
        """
        local = {k: n for n, k in enumerate(members)}
        chosen = [e for (i, j), e in sorted(self.edges.items()) if i in local and j in local]
        ii = torch.tensor([local[e.i] for e in chosen], dtype=torch.long)
        jj = torch.tensor([local[e.j] for e in chosen], dtype=torch.long)
        targets = torch.from_numpy(np.stack([e.target for e in chosen])).double()
        weights = torch.from_numpy(np.stack([e.confidence * weight_of[e.i] for e in chosen])).double()
        return ii, jj, targets, weights


def proximity_pairs(cam_to_world: np.ndarray, existing: set[tuple[int, int]], min_gap: int, radius: float,
                    max_angle_deg: float, per_keyframe: int) -> list[tuple[int, int]]:
    """Keyframe pairs (a, b), b < a - min_gap, whose cameras are close: centre distance below `radius`
    times the median distance between consecutive keyframes and viewing directions within
    `max_angle_deg`; at most `per_keyframe` nearest per keyframe, skipping pairs already linked."""
    centres = cam_to_world[:, :3, 3]
    axes = cam_to_world[:, :3, 2]
    K = len(centres)
    if K < min_gap + 2:
        return []
    step = np.median(np.linalg.norm(np.diff(centres, axis=0), axis=1))
    cos_max = np.cos(np.radians(max_angle_deg))
    out = []
    for a in range(K):
        cand = np.arange(0, max(0, a - min_gap))
        if not len(cand):
            continue
        dist = np.linalg.norm(centres[cand] - centres[a], axis=1)
        ok = (dist < radius * step) & (axes[cand] @ axes[a] > cos_max)
        for b in cand[ok][np.argsort(dist[ok])][:per_keyframe]:
            if (a, int(b)) not in existing:
                out.append((a, int(b)))
    return out

"""Semantic label refinement (DL-SLAM, stage refine).

- Mask matching: S_m(i, j) = max(|Mi n Mj| / |Mi u Mj|, |Mi n Mj| / |Mj|, |Mi n Mj| / |Mi|) between each
  rendered mask M_i (label map rendered by voting) and each input mask M_j; above tau_match, j is a
  candidate alias of i; the same pair in `merge_keyframes` consecutive keyframes merges j into i for good.
- Semantic gradient: S_g(u) = number of 4-neighbours with another rendered label; densification where
  S_g > tau_grad inside the union of the dynamic objects' masks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def match_scores(rendered: np.ndarray, observed: np.ndarray) -> dict[tuple[int, int], float]:
    """S_m for every pair (i rendered, j observed) of non-zero labels that overlap; [H, W] int maps."""
    if rendered.shape != observed.shape:
        raise ValueError(f"label maps differ in shape: {rendered.shape} vs {observed.shape}")
    r, o = rendered.ravel().astype(np.int64), observed.ravel().astype(np.int64)
    keep = (r != 0) & (o != 0)
    pairs, inter = np.unique(np.stack([r[keep], o[keep]], 1), axis=0, return_counts=True)
    ri, rc = np.unique(r[r != 0], return_counts=True)
    oi, oc = np.unique(o[o != 0], return_counts=True)
    size_r, size_o = dict(zip(ri.tolist(), rc.tolist())), dict(zip(oi.tolist(), oc.tolist()))
    out = {}
    for (i, j), n in zip(pairs.tolist(), inter.tolist()):
        union = size_r[i] + size_o[j] - n
        out[(i, j)] = max(n / union, n / size_o[j], n / size_r[i])
    return out


def semantic_gradient(labels: np.ndarray) -> np.ndarray:  # [H, W] int -> [H, W] int in 0..4
    """S_g(u): how many of the 4 neighbours inside the image carry another label."""
    lab = np.asarray(labels)
    g = np.zeros(lab.shape, np.int32)
    diff_v = lab[1:] != lab[:-1]
    diff_h = lab[:, 1:] != lab[:, :-1]
    g[1:] += diff_v
    g[:-1] += diff_v
    g[:, 1:] += diff_h
    g[:, :-1] += diff_h
    return g


@dataclass
class AliasTracker:
    """Candidate aliases with their consecutive-keyframe streaks, and the merges made so far."""

    tau_match: float
    merge_keyframes: int
    streak: dict[tuple[int, int], int] = field(default_factory=dict)
    merged: dict[int, int] = field(default_factory=dict)  # from -> to

    def resolve(self, label: int) -> int:
        while label in self.merged:
            label = self.merged[label]
        return label

    def update(self, k: int, rendered: np.ndarray, observed: np.ndarray) -> list[tuple[int, int]]:
        """Feed one keyframe's rendered and input label maps; returns the merges (from j, to i) made now."""
        observed = np.vectorize(self.resolve, otypes=[np.int64])(observed) if self.merged else observed
        scores = match_scores(rendered, observed)
        current = {p for p, s in scores.items() if s > self.tau_match and p[0] != p[1]}
        self.streak = {p: self.streak.get(p, 0) + 1 for p in current}
        merges = []
        for (i, j), n in sorted(self.streak.items()):
            if n >= self.merge_keyframes:
                to, frm = self.resolve(i), self.resolve(j)
                if to != frm and frm not in self.merged:
                    self.merged[frm] = to
                    merges.append((frm, to))
        for frm, _ in merges:
            self.streak = {p: n for p, n in self.streak.items() if frm not in p}
        return merges


@dataclass
class RefineResult:
    merges: list[dict]  # {"from", "to", "keyframe"}
    densified: int  # Gaussians split in fragmented dynamic regions
    iterations: int


def refine_map(mapper, dynamic_ids: set[int], tau_match: float, merge_keyframes: int, tau_grad: int,
               iterations: int) -> RefineResult:
    """Run the refinement over the keyframes of `mapper` (a `dlrecon.mapping.mapper.Mapper` holding the map).

    Per keyframe: render labels by voting, match against the input labels, merge confirmed aliases
    (relabel the Gaussians), then split the most-contributing Gaussians of pixels with S_g > tau_grad
    inside the union of the dynamic objects' input masks; finally `iterations` optimiser steps.
    """
    import torch

    gmap = mapper.gmap
    tracker = AliasTracker(tau_match, merge_keyframes)
    merges, densify = [], torch.zeros(len(gmap), dtype=torch.bool)
    for kf in mapper.inputs.keyframes:
        if not len(gmap):
            break
        out = mapper.render(kf, labels=True)
        rendered = out.label.numpy()
        for frm, to in tracker.update(kf.ordinal, rendered, kf.label.numpy()):
            lab = gmap.attrs["label"]
            gmap.attrs["label"] = torch.where(lab == frm, torch.full_like(lab, to), lab)
            merges.append({"from": frm, "to": to, "keyframe": kf.ordinal})
        if dynamic_ids:
            region = np.isin(kf.label.numpy(), sorted(dynamic_ids)) & (semantic_gradient(rendered) > tau_grad)
            top = out.top_index.numpy()[region]
            top = top[top >= 0]
            if top.size:
                densify[torch.from_numpy(np.unique(top))] = True
    count = gmap.split(densify, generator=mapper.generator) if bool(densify.any()) else 0
    done = 0
    if iterations and len(gmap):
        done = mapper.optimise(mapper.inputs.keyframes, iterations, iterations, "refine", densify_until=0,
                               resample=True)
    return RefineResult(merges, int(count), done)

"""Semantic label refinement (DL-SLAM, stage refine).

- Mask matching: S_m(i, j) = max(|Mi n Mj| / |Mi u Mj|, |Mi n Mj| / |Mj|, |Mi n Mj| / |Mi|) between each
  rendered mask M_i (label map rendered by voting) and each input mask M_j; above tau_match, j is a
  candidate alias of i; the same pair in `merge_keyframes` consecutive keyframes merges j into i for good.
- Semantic gradient: S_g(u) = number of 4-neighbours with another rendered label; densification where
  S_g > tau_grad inside the union of the dynamic objects' masks.

Two places run it: `refine_map`, the offline pass over a finished map (stage refine), and `LoopRefiner`,
one keyframe at a time inside the mapping loop (`map.refine_in_loop`, the paper's place: a merge made at
keyframe k relabels the Gaussians before k's object probabilities and pruning).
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

    def update(self, k: int, rendered: np.ndarray, observed: np.ndarray, frozen=()) -> list[tuple[int, int]]:
        """Feed one keyframe's rendered and input label maps; returns the merges (from j, to i) made now.
        Pairs with an id in `frozen` never match (in the mapping loop: the global dynamic set, whose removed
        objects' masks lie inside whatever the map renders behind them)."""
        observed = np.vectorize(self.resolve, otypes=[np.int64])(observed) if self.merged else observed
        scores = match_scores(rendered, observed)
        current = {p for p, s in scores.items() if s > self.tau_match and p[0] != p[1]
                   and p[0] not in frozen and p[1] not in frozen}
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


def _merge(gmap, frm: int, to: int) -> None:
    import torch

    lab = gmap.attrs["label"]
    gmap.attrs["label"] = torch.where(lab == frm, torch.full_like(lab, to), lab)


def _fragmented(out, observed: np.ndarray, dynamic_ids, tau_grad: int) -> np.ndarray:
    """Unique indices of the Gaussians on top at the pixels with S_g > tau_grad inside the dynamic objects' masks."""
    if not dynamic_ids:
        return np.zeros(0, np.int64)
    region = np.isin(observed, sorted(dynamic_ids)) & (semantic_gradient(out.label.numpy()) > tau_grad)
    top = out.top_index.numpy()[region]
    return np.unique(top[top >= 0])


@dataclass
class LoopRefiner:
    """The refinement inside the mapping loop: `step(mapper, kf)` after keyframe k's window optimisation
    matches k's rendered and input labels (merging confirmed aliases into the map's labels at once) and splits
    the top Gaussians of k's fragmented pixels inside the masks of the objects in the global dynamic set."""

    tau_match: float
    merge_keyframes: int
    tau_grad: int
    merges: list[dict] = field(default_factory=list)  # {"from", "to", "keyframe"}
    densified: int = 0
    tracker: AliasTracker | None = None

    def __post_init__(self):
        self.tracker = AliasTracker(self.tau_match, self.merge_keyframes)

    def step(self, mapper, kf) -> None:
        import torch

        gmap = mapper.gmap
        if not len(gmap):
            return
        out = mapper.render(kf, labels=True)
        observed = kf.label.numpy()
        confirmed = set(mapper.dynamic.confirmed)
        for frm, to in self.tracker.update(kf.ordinal, out.label.numpy(), observed, confirmed):
            _merge(gmap, frm, to)
            mapper.relabel(frm, to)
            self.merges.append({"from": frm, "to": to, "keyframe": kf.ordinal})
        top = _fragmented(out, kf.label.numpy(), confirmed, self.tau_grad)
        if top.size:
            mask = torch.zeros(len(gmap), dtype=torch.bool)
            mask[torch.from_numpy(top)] = True
            self.densified += gmap.split(mask, generator=mapper.generator)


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
            _merge(gmap, frm, to)
            merges.append({"from": frm, "to": to, "keyframe": kf.ordinal})
        top = _fragmented(out, kf.label.numpy(), dynamic_ids, tau_grad)
        if top.size:
            densify[torch.from_numpy(top)] = True
    count = gmap.split(densify, generator=mapper.generator) if bool(densify.any()) else 0
    done = 0
    if iterations and len(gmap):
        done = mapper.optimise(mapper.inputs.keyframes, iterations, iterations, "refine", densify_until=0,
                               resample=True)
    return RefineResult(merges, int(count), done)

"""Object-level dynamic probability and the map-to-pixel feedback (DL-SLAM, stage map).

- recency weights  w_i = exp(-delta (k - k_i))
- object probability  p_o = sum_i w_i p_i / sum_i w_i  over the Gaussians labelled o
- confirmation: p_o > tau_prune for `confirm` consecutive keyframes puts o in the global dynamic set
- feedback: P' = P^ ** gamma, P_post = P' P / (P' P + (1 - P')(1 - P))
- ours (issue 23): a confirmed id stays "the removed object" in a view only while its area there is at most
  `area_factor` x its area when it was confirmed; a segmenter that hands the id to a larger region later
  (the floor the box stood on) names a new object, which the map masks and skips no more (`consistent_ids`)
- ours (issue 23): in such a view the part of that region whose colour matches the object's colour at
  confirmation (Lab mean and covariance over its confirming streak, `colour_model`) stays the object, if that
  part is itself no larger than `area_factor` x its area at confirmation (the box at rest inside the floor's
  region; a region that matches everywhere, a static surface confirmed by mistake whose id grows onto the rest
  of that surface, owns nothing) (`owned_mask`)
- ours (issue 23): with a spatial tie, of that colour-matched part only the connected pieces that overlap the
  object's last owned pixels (an earlier view's, grown by its motion) stay the object: a broad colour model
  (a walker's dark clothes) also matches far-off surfaces (the dark floor) that are not the object (`tied_parts`)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable

import cv2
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


COLOUR_FLOOR = 2.0  # ours: the smallest standard deviation (Lab units) of a colour model's channels


def to_lab(rgb: Tensor | np.ndarray) -> np.ndarray:
    """[..., 3] RGB in [0, 1] -> [..., 3] float32 CIE Lab (L 0..100)."""
    a = rgb.numpy() if isinstance(rgb, Tensor) else np.asarray(rgb)
    shape = a.shape
    if not a.size:
        return np.zeros(shape, np.float32)
    lab = cv2.cvtColor(np.clip(a, 0, 1).astype(np.float32).reshape(-1, 1, 3), cv2.COLOR_RGB2Lab)
    return lab.reshape(shape)


def colour_model(rgb: Tensor | np.ndarray) -> tuple[list[float], list[float]] | None:
    """An object's colour: ([3] mean, [9] covariance, row-major) in Lab of its pixels ([N, 3] RGB in [0, 1]),
    each channel's variance at least COLOUR_FLOOR ** 2; None for fewer than 3 pixels."""
    lab = to_lab(rgb).reshape(-1, 3).astype(np.float64)
    if len(lab) < 3:
        return None
    cov = np.cov(lab.T) + COLOUR_FLOOR ** 2 * np.eye(3)
    return lab.mean(0).tolist(), cov.reshape(-1).tolist()


def colour_distance(rgb: Tensor | np.ndarray, model: tuple) -> np.ndarray:
    """[...] Mahalanobis distance of each pixel's Lab colour ([..., 3] RGB in [0, 1]) to a `colour_model`."""
    lab = to_lab(rgb).astype(np.float64)
    d = lab - np.asarray(model[0])
    icov = np.linalg.inv(np.asarray(model[1]).reshape(3, 3))
    return np.sqrt(np.maximum(np.einsum("...i,ij,...j->...", d, icov, d), 0.0))


def whole_ids(confirmed: Iterable[int], ref_areas: dict[int, float], areas: dict[int, float], factor: float,
              models: dict[int, tuple], max_dist: float, everywhere: bool = False) -> list[int]:
    """The confirmed ids that own all their pixels in a view (`owned_mask`): the consistent ones, less those with
    a colour model when `everywhere` (and max_dist > 0)."""
    keep = consistent_ids(confirmed, ref_areas, areas, factor)
    if everywhere and max_dist > 0:
        keep = [o for o in keep if models.get(o) is None]
    return keep


def tied_parts(match: np.ndarray, anchor: np.ndarray | None) -> np.ndarray:
    """[h, w] bool: the 8-connected pieces of `match` ([h, w] bool) that overlap `anchor` ([h, w] bool; None:
    nothing is tied, the result is empty)."""
    if anchor is None or not match.any():
        return np.zeros_like(match)
    _, comp = cv2.connectedComponents(match.astype(np.uint8), connectivity=8)
    hit = np.unique(comp[anchor & match])
    return np.isin(comp, hit[hit > 0])


def owned_mask(label: Tensor, rgb: Tensor, confirmed: Iterable[int], ref_areas: dict[int, float],
               areas: dict[int, float], factor: float, models: dict[int, tuple], max_dist: float,
               everywhere: bool = False, anchors: dict[int, np.ndarray] | None = None) -> Tensor:
    """[h, w] bool: the pixels of a view (label [h, w], rgb [h, w, 3]) that the removed objects still own. An id
    `consistent_ids` keeps owns all its pixels; an id whose area grew past `factor` x its area at confirmation
    owns those of its pixels whose colour lies within `max_dist` (Mahalanobis) of its colour at confirmation,
    if they are at most `factor` x that area; else none (nor any without a model, or with max_dist 0).
    everywhere: an id with a model owns only its matching pixels in every view (the grown ones as above).
    anchors (the spatial tie; None: off): {id: [h, w] bool}; an id's matching pixels count only in the pieces
    that overlap its anchor (`tied_parts`), and an id without one owns none of them."""
    confirmed = sorted(confirmed)
    keep = whole_ids(confirmed, ref_areas, areas, factor, models, max_dist, everywhere)
    mask = torch.isin(label, torch.tensor(keep, dtype=torch.int64))
    test = [o for o in confirmed if o not in keep and models.get(o) is not None and areas.get(o, 0) > 0]
    if max_dist <= 0 or not test:
        return mask
    lab, colours = label.numpy(), rgb.numpy()
    match = np.zeros(lab.shape, bool)
    for o in test:
        own = lab == o
        close = np.zeros(lab.shape, bool)
        close[own] = colour_distance(colours[own], models[o]) <= max_dist
        if anchors is not None:
            close = tied_parts(close, anchors.get(o))
        limit = factor * ref_areas[o] if factor > 0 and ref_areas.get(o) is not None else np.inf
        if close.sum() / max(label.numel(), 1) <= limit:
            match |= close
    return mask | torch.from_numpy(match)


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
    colours: dict[int, tuple] = field(default_factory=dict)  # ours: id -> `colour_model` of its pixels over that streak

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

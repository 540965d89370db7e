"""Pixel-level dynamic probability: chi-square CDF of Sampson errors, then per-object aggregation.

P~(u) = CDF_chi2(e(u)^2 / sigma^2; 2) = 1 - exp(-e(u)^2 / (2 sigma^2)) (the 2-d.o.f. CDF in closed form);
per object o of the label map: p_o = (first-quartile value + median) / 2 of its pixels' values sorted in
descending order, written over its whole mask -> P_k. Unlabelled pixels (label 0) keep P~.

Optionally only pixels whose flow is confident vote for p_o: a static object next to a walker loses and
gains pixels at the walker's occlusion boundary, where the flow (and so the Sampson error) is garbage;
with enough of them (a floor crossed by three walkers) the first quartile, then the median, become
occluded pixels and the whole object is called dynamic. The forward-backward check flags exactly those.
"""

from __future__ import annotations

import numpy as np


def chi2_probability(error: np.ndarray, sigma: float) -> np.ndarray:
    """P~ = CDF_chi2(e^2 / sigma^2; 2) for errors e (pixels, any shape) and sigma (pixels); float32 in [0, 1]."""
    x = np.square(np.asarray(error, np.float64)) / (sigma * sigma)
    return (-np.expm1(-x / 2)).astype(np.float32)


def object_probability(values: np.ndarray) -> float:
    """p_o from one object's pixel values: the mean of the first quartile and the median of the descending list.

    The first quartile of the descending list (the value a quarter of the way down) is the 75th
    percentile of the values; both are read with linear interpolation between ranks.
    """
    values = np.asarray(values, np.float64).ravel()
    if values.size == 0:
        raise ValueError("object_probability needs at least one value")
    desc = np.sort(values)[::-1]

    def at(q: float) -> float:  # the value q of the way down the descending list
        p = q * (len(desc) - 1)
        lo, hi = int(np.floor(p)), int(np.ceil(p))
        return float(desc[lo] + (desc[hi] - desc[lo]) * (p - lo))

    return 0.5 * (at(0.25) + at(0.5))


class LabelGroups:
    """The pixels of each object of a label map [H, W], found once (a stable sort of the flat labels) and
    reused by every `aggregate_objects` call on the same map."""

    def __init__(self, labels: np.ndarray):
        self.shape = labels.shape
        flat = labels.ravel()
        self.order = np.argsort(flat, kind="stable")
        self.ids, starts = np.unique(flat[self.order], return_index=True)
        self.bounds = list(zip(starts, np.append(starts[1:], len(self.order))))


def aggregate_objects(prob: np.ndarray, labels: np.ndarray | LabelGroups | None, confidence: np.ndarray | None = None,
                      min_confidence: float = 0.5, min_share: float = 0.1) -> tuple[np.ndarray, dict[int, float]]:
    """P_k [H, W] from P~ [H, W] and instance labels [H, W] (0 = none) or their `LabelGroups`: each
    object's mask gets its p_o.

    With `confidence` [H, W] (flow confidence in [0, 1]), p_o is read from the object's pixels whose
    confidence exceeds `min_confidence`, unless fewer than `min_share` of its pixels qualify (then from
    all of them). Returns (P_k float32, {object id: p_o}). Without labels, P_k = P~.
    """
    out = np.asarray(prob, np.float32).copy()
    if labels is None:
        return out, {}
    groups = labels if isinstance(labels, LabelGroups) else LabelGroups(labels)
    assert groups.shape == prob.shape, f"labels: expected {prob.shape}, got {groups.shape}"
    flat_p = out.ravel()
    voter = None
    if confidence is not None:
        assert confidence.shape == prob.shape, f"confidence: expected {prob.shape}, got {confidence.shape}"
        voter = np.asarray(confidence).ravel() > min_confidence
    per_object = {}
    for oid, (s, e) in zip(groups.ids, groups.bounds):
        if oid == 0:
            continue
        members = groups.order[s:e]
        votes = members
        if voter is not None:
            confident = members[voter[members]]
            if len(confident) >= max(1, min_share * len(members)):
                votes = confident
        p_o = object_probability(flat_p[votes])
        per_object[int(oid)] = p_o
        flat_p[members] = p_o
    return flat_p.reshape(prob.shape), per_object

"""Pixel-level dynamic probability: chi-square CDF of Sampson errors, then per-object aggregation.

P~(u) = CDF_chi2(e(u)^2 / sigma^2; 2) = 1 - exp(-e(u)^2 / (2 sigma^2)) (the 2-d.o.f. CDF in closed form);
per object o of the label map: p_o = (first-quartile value + median) / 2 of its pixels' values sorted in
descending order, written over its whole mask -> P_k. Unlabelled pixels (label 0) keep P~.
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


def aggregate_objects(prob: np.ndarray, labels: np.ndarray | None) -> tuple[np.ndarray, dict[int, float]]:
    """P_k [H, W] from P~ [H, W] and instance labels [H, W] (0 = none): each object's mask gets its p_o.

    Returns (P_k float32, {object id: p_o}). Without labels, P_k = P~.
    """
    out = np.asarray(prob, np.float32).copy()
    if labels is None:
        return out, {}
    assert labels.shape == prob.shape, f"labels: expected {prob.shape}, got {labels.shape}"
    flat_l = labels.ravel()
    flat_p = out.ravel()
    order = np.argsort(flat_l, kind="stable")
    ids, starts = np.unique(flat_l[order], return_index=True)
    ends = np.append(starts[1:], len(order))
    per_object = {}
    for oid, s, e in zip(ids, starts, ends):
        if oid == 0:
            continue
        members = order[s:e]
        p_o = object_probability(flat_p[members])
        per_object[int(oid)] = p_o
        flat_p[members] = p_o
    return flat_p.reshape(prob.shape), per_object

"""Pixel-level dynamic probability: chi-square CDF of Sampson errors, then per-object aggregation.

P~(u) = CDF_chi2(e(u)^2 / sigma^2; 2) = 1 - exp(-e(u)^2 / (2 sigma^2)) (the 2-d.o.f. CDF in closed form);
per object o of the label map: p_o = (first-quartile value + median) / 2 of its pixels' values sorted in
descending order, written over its whole mask -> P_k. Unlabelled pixels (label 0) keep P~.

Optionally only pixels whose flow is confident vote for p_o: a static object next to a walker loses and
gains pixels at the walker's occlusion boundary, where the flow (and so the Sampson error) is garbage;
with enough of them (a floor crossed by three walkers) the first quartile, then the median, become
occluded pixels and the whole object is called dynamic. The forward-backward check flags exactly those.

The tracker's P_k maths, as functions of their arguments (the tracker only decides when each runs):
`flow_sampson_error` (flow -> per-pixel error), `noise_sigma` (the chi-square scale of a keyframe's errors),
`keyframe_probability` (error -> P~ -> P_k at the ingest resolution), `rigid_error` and `larger_error`
(the reprojection cue folded into the error), `dilate_probability` and `guarded_weight` (P -> BA weight),
`texture_directions`, `aperture_factor` and `aperture_metric` (the aperture problem: what of a flow's
residual its source's texture pins down; on the hall's striped wall DIS slid 6.7 px along the stripes, median,
against 0.1 px across them, and passed its forward-backward check on 43 % of the wall).
"""

from __future__ import annotations

import cv2
import numpy as np

from dlrecon.geometry.epipolar import dense_sampson, fundamental_from_flow

MAD_TO_STD = 1.4826   # standard deviation / median absolute deviation of a normal distribution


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


def block_labels(labels: np.ndarray | None, shape: tuple[int, int], blocks: int) -> np.ndarray | None:
    """Labels [H, W] whose unlabelled pixels (id 0; every pixel when `labels` is None) are given the id of
    their square block, `blocks` blocks along the short side, numbered after the largest id; None stays None
    and labels pass unchanged when `blocks` is 0. Per-pixel P~ of real flow is speckle: aggregated over a
    block it is a usable P for what no segment claims (kitti_seq2, docs/BENCH_TRACK.md)."""
    if blocks <= 0:
        return labels
    h, w = shape
    side = max(1, int(np.ceil(min(h, w) / blocks)))
    cols = -(-w // side)
    block = (np.arange(h)[:, None] // side) * cols + (np.arange(w)[None, :] // side)
    if labels is None:
        return (block + 1).astype(np.int64)
    labels = np.asarray(labels).astype(np.int64)
    return np.where(labels == 0, labels.max() + 1 + block, labels)


def aggregate_objects(prob: np.ndarray, labels: np.ndarray | LabelGroups | None, confidence: np.ndarray | None = None,
                      min_confidence: float = 0.5, min_share: float = 0.1,
                      mixed_share: float = 0.0) -> tuple[np.ndarray, dict[int, float]]:
    """P_k [H, W] from P~ [H, W] and instance labels [H, W] (0 = none) or their `LabelGroups`: each
    object's mask gets its p_o.

    With `confidence` [H, W] (flow confidence in [0, 1]), p_o is read from the object's pixels whose
    confidence exceeds `min_confidence`, unless fewer than `min_share` of its pixels qualify (then from
    all of them). With `mixed_share` > 0, an object whose voters are split (between `mixed_share` and
    1 - `mixed_share` of them with P~ over 0.5) is not one object to the motion: a segment that holds a
    walker and the floor he crosses. Its pixels keep their own P~ (its p_o is still reported): written over
    the whole mask, p_o would call the floor moving or the walker still, whichever holds more of it.
    Returns (P_k float32, {object id: p_o}). Without labels, P_k = P~.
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
        if mixed_share > 0 and mixed_share <= float(np.mean(flat_p[votes] > 0.5)) <= 1 - mixed_share:
            continue
        flat_p[members] = p_o
    return flat_p.reshape(prob.shape), per_object


def texture_directions(gray: np.ndarray, window: float, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Where the flow of grey image [h, w] is pinned down (the aperture problem): from the structure tensor
    J = G_window * (grad I grad I^T), its dominant gradient direction g [h, w, 2] (unit) and how well the
    direction across it (along the texture) is constrained, q [h, w] = min(1, (lambda_min / lambda_max) / ratio).
    q ~ 0 on a 1-D or periodic texture (stripes, an edge): DIS's flow there is right across the stripes and
    arbitrary along them, and passes the forward-backward check all the same. Untextured pixels (lambda_max
    ~ 0) get q = 1: nothing is known there either way, and they are left as they were."""
    g = np.asarray(gray, np.float32)
    ix = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8
    iy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8
    jxx = cv2.GaussianBlur(ix * ix, (0, 0), window)
    jyy = cv2.GaussianBlur(iy * iy, (0, 0), window)
    jxy = cv2.GaussianBlur(ix * iy, (0, 0), window)
    half = 0.5 * (jxx + jyy)
    disc = np.sqrt(np.maximum(half * half - (jxx * jyy - jxy * jxy), 0.0))
    lmax, lmin = half + disc, half - disc
    theta = 0.5 * np.arctan2(2 * jxy, jxx - jyy)
    direction = np.stack([np.cos(theta), np.sin(theta)], -1)
    q = np.where(lmax > 1e-3, np.minimum(1.0, lmin / np.maximum(lmax, 1e-12) / ratio), 1.0)
    return direction.astype(np.float32), q.astype(np.float32)


def aperture_factor(F: np.ndarray, shape: tuple[int, int], direction: np.ndarray, q: np.ndarray,
                    floor: float = 1e-4) -> np.ndarray:
    """How much of a pixel's distance to its epipolar line the flow can be trusted with, [h, w] in [0, 1].

    The flow's end x2 is known to precision M = g g^T + q t t^T (g, q from `texture_directions`, t across g);
    the smallest M-distance from x2 to the epipolar line n^T y = c is d^2 / (n^T M^-1 n), so the line's
    distance d (the Sampson error) is scaled by sqrt(1 / ((n.g)^2 + (n.t)^2 / q)): 1 on a 2-D texture or
    where the stripes cross the epipolar line's normal, ~0 where the flow may slide along the stripes onto
    the line. `floor` bounds q from below."""
    h, w = shape
    ys, xs = np.mgrid[0:h, 0:w]
    a = F[0, 0] * xs + F[0, 1] * ys + F[0, 2]      # F x1: the epipolar line in image 2, normal (a, b)
    b = F[1, 0] * xs + F[1, 1] * ys + F[1, 2]
    norm = np.sqrt(np.maximum(a * a + b * b, 1e-30))
    ng = (a * direction[..., 0] + b * direction[..., 1]) / norm
    nt2 = np.maximum(0.0, 1.0 - ng * ng)
    return np.sqrt(1.0 / (ng * ng + nt2 / np.maximum(q, floor)))


def aperture_metric(direction: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The precision M = g g^T + q t t^T of a flow end (`texture_directions`) as [h, w, 3] (Mxx, Mxy, Myy);
    its mean over a BA grid cell is the cell's."""
    gx, gy = direction[..., 0], direction[..., 1]
    rest = 1.0 - q
    return np.stack([q + rest * gx * gx, rest * gx * gy, q + rest * gy * gy], -1).astype(np.float32)


def flow_sampson_error(flow: np.ndarray, confidence: np.ndarray, samples: int, threshold: float, seed: int,
                  scale: float = 1.0, texture: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Per-pixel Sampson error [h, w] of flow [h, w, 2] under its robust fundamental matrix (fit to the
    pixels of confidence [h, w] with `samples` correspondences and inlier distance `threshold`, flow pixels),
    times `scale` (flow -> ingest pixels, where sigma is defined); zeros where no F is found. With `texture`
    (the flow source's `texture_directions`), times its `aperture_factor`: only the part of the error the
    texture pins down is kept."""
    if texture is not None:
        return aperture_sampson_error(flow, confidence, samples, threshold, seed, scale, texture)[0]
    F = fundamental_from_flow(flow, confidence, samples, threshold, seed=seed)
    return np.zeros(flow.shape[:2]) if F is None else dense_sampson(F, flow) * scale


def aperture_sampson_error(flow: np.ndarray, confidence: np.ndarray, samples: int, threshold: float, seed: int,
                           scale: float, texture: tuple[np.ndarray, np.ndarray],
                           min_factor: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """(`flow_sampson_error` with `texture`, the confidence [h, w] with 0 where the `aperture_factor` is under
    `min_factor`). A pixel whose texture hides most of its epipolar distance says little either way: it
    neither votes for its object's p_o nor enters the noise sigma's median (its shrunk error would lower that
    sigma and so raise every other pixel's P~); an object with too few informed pixels is read from all of
    them (`aggregate_objects`' `min_share`), which on a striped wall are the shrunk errors."""
    F = fundamental_from_flow(flow, confidence, samples, threshold, seed=seed)
    if F is None:
        return np.zeros(flow.shape[:2]), confidence
    factor = aperture_factor(F, flow.shape[:2], *texture)
    return dense_sampson(F, flow) * scale * factor, np.where(factor >= min_factor, confidence, 0.0).astype(np.float32)


def noise_sigma(error: np.ndarray, confidence: np.ndarray, sigma: float, sigma_mad: float,
                min_pixels: int = 100) -> float:
    """The chi-square scale of one keyframe's errors [h, w] (pixels): `sigma`, or `sigma_mad` x the robust
    standard deviation of the errors over confidently matched pixels (confidence [h, w] > 0.5), read as
    `MAD_TO_STD` x their median, where that is larger. F is fit to the dominant motion, so the median pixel
    is static: its error is the flow's noise, which on real frames is several times a render's, and a fixed
    sigma tuned on renders called noise motion (a segment over most of a real frame got p_o near 1 and all
    of its BA weight went, starving the BA). `sigma` alone with `sigma_mad` <= 0 or under `min_pixels`
    confident pixels."""
    if sigma_mad <= 0:
        return sigma
    ok = confidence > 0.5
    if ok.sum() < min_pixels:
        return sigma
    return max(sigma, sigma_mad * MAD_TO_STD * float(np.median(error[ok])))


def keyframe_probability(error: np.ndarray, confidence: np.ndarray, sigma: float, size: tuple[int, int],
                         labels: LabelGroups | np.ndarray | None = None, vote_confidence: float = 0.5,
                         mixed_share: float = 0.0) -> tuple[np.ndarray, dict[int, float]]:
    """P_k at the ingest resolution size = (W, H) from a per-pixel error [h, w] (ingest pixels) and the flow
    confidence [h, w]: P~ = `chi2_probability`(error, sigma), resized bilinearly to W x H, then aggregated
    per object of `labels` [H, W] (`aggregate_objects`; with `vote_confidence` > 0 only pixels whose resized
    confidence exceeds it vote; `mixed_share` as there). Returns (P_k float32 [H, W], {object id: p_o})."""
    p_tilde = chi2_probability(error, sigma)
    p_full = cv2.resize(p_tilde, size, interpolation=cv2.INTER_LINEAR)
    conf_full = None
    if labels is not None and vote_confidence > 0:
        conf_full = cv2.resize(confidence.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)
    return aggregate_objects(np.clip(p_full, 0.0, 1.0), labels, conf_full, vote_confidence, mixed_share=mixed_share)


def rigid_error(residuals: np.ndarray, use: np.ndarray, scale: float, reprojection_sigma: float,
                sigma_mad: float = 0.0, min_pixels: int = 20, static: np.ndarray | None = None,
                static_mad: float = 0.0) -> np.ndarray:
    """How rigidly inconsistent each grid pixel is, in units of `reprojection_sigma`, from its flow's residuals
    against the rigid prediction over E edges (residuals [E, P] in flow pixels, use [E, P] bool, as from
    `dlrecon.tracking.ba.rigid_residual`; `scale`: flow -> ingest pixels, where the sigma is defined) -> [P].

    A pixel is inconsistent when at least two of its edges say so: the second-largest residual, the largest
    where only one edge is usable. One occluded or long-baseline edge with bad flow alone called static
    floors dynamic, and with (1 - P) that fed back into scale drift.

    With `static_mad` > 0 and `static` [P] bool (the cells another cue calls static), each edge's sigma is at
    least `static_mad` x the robust spread (`MAD_TO_STD` x median) of that edge's residual over its usable
    static cells (`min_pixels` of them, else the fixed sigma): the noise is read where no mover inflates it, per
    edge, since the long-baseline edges carry more blur. With `sigma_mad` > 0 the sigma is then at least
    `sigma_mad` x the robust spread of the (second-largest) residual over all usable pixels, as `noise_sigma`
    does for the Sampson error: the BA's rigid prediction of real flow misses static pixels by more than a
    render's, and a fixed sigma calls that motion."""
    sigmas = np.full(len(residuals), reprojection_sigma)
    if static_mad > 0 and static is not None:
        for e in range(len(residuals)):
            ok = use[e] & static
            if ok.sum() >= min_pixels:
                sigmas[e] = max(reprojection_sigma, static_mad * MAD_TO_STD * float(np.median(residuals[e][ok])) * scale)
    srt = np.sort(residuals * (scale / sigmas)[:, None], 0)
    worst = np.where(use.sum(0) >= 2, srt[-2], srt[-1]) if len(srt) >= 2 else srt[-1]
    usable = use.any(0)
    if sigma_mad > 0 and usable.sum() >= min_pixels:
        worst = worst / max(1.0, sigma_mad * MAD_TO_STD * float(np.median(worst[usable])))
    return worst


def larger_error(error: np.ndarray, rigid: np.ndarray, sigma: float) -> np.ndarray:
    """The larger of a Sampson error [h, w] (pixels) and a rigid error [h, w] in units of its own sigma
    (`rigid_error` spread over the pixels), back in pixels of scale `sigma` for the chi-square CDF."""
    return np.maximum(error, rigid * sigma)


def dilate_probability(prob: np.ndarray, dilation: int, opening: int = 0) -> np.ndarray:
    """P [H, W] grown by a max filter of radius `dilation` pixels (an ellipse), float32, for the BA weight:
    flow is smooth across a moving object's outline, so the still pixels next to a walker carry part of its
    motion. First, with `opening` > 0, a grey opening of that radius: P speckle narrower than the kernel
    (per-pixel Sampson noise of real flow, with no labels to aggregate it) is not an object's outline and
    must not be grown into a blanket (kitti_seq2 without labels: 40.2 cm weighted, 17.7 unweighted)."""
    prob = prob.astype(np.float32)
    if opening > 0:
        prob = cv2.morphologyEx(prob, cv2.MORPH_OPEN,
                                cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * opening + 1, 2 * opening + 1)))
    if dilation <= 0:
        return prob
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilation + 1, 2 * dilation + 1))
    return cv2.dilate(prob, kernel)


def guarded_weight(prob: np.ndarray, power: float, min_share: float) -> np.ndarray:
    """BA weight (1 - P)^power of a keyframe's grid cells, prob [G] in [0, 1]. When that leaves less than
    `min_share` of the cells' total weight (P calls nearly all of the view dynamic: a bad start or a crowd
    filling the view), the `min_share` of cells with the lowest P keep full weight: the still part of the
    world is never assumed to be smaller than that, and a keyframe with no weight lets the scale collapse."""
    w = (1.0 - prob) ** power
    if min_share <= 0 or w.mean() >= min_share:
        return w
    keep = prob <= np.quantile(prob, min_share)
    return np.where(keep, 1.0, w)

"""Sparse features as a seed for dense flow where DIS alone fails (large displacement, blur).

DIS searches a coarse-to-fine pyramid from a zero start; a displacement that is large against the coarsest
level (a fast turn, a metre per frame close to a car) leaves it in a wrong basin over much of the image,
and its forward-backward check says so. ORB features (OpenCV, weights-free) matched across the two images
do not care how far a corner moved. Their robust homography is a global motion model, wrong for parallax
but close enough as a start: image 2 is warped back onto image 1 by it, DIS measures only what is left,
and the two compose into the flow 1 -> 2. Where the homography is poor the residual flow is large again and
the forward-backward check of the composed flows flags it, as it would flag plain DIS.
"""

from __future__ import annotations

from typing import Callable, Optional

import cv2
import numpy as np

from dlrecon.flow.dis import _pixel_grid, forward_backward_confidence

MIN_MATCHES = 30


def sparse_matches(gray1: np.ndarray, gray2: np.ndarray, features: int = 2000,
                   ratio: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """ORB matches between two grey images uint8 [H, W]: (x1 [N, 2], x2 [N, 2]) float64 pixels, mutual best
    matches that also pass Lowe's ratio test. N may be 0."""
    orb = cv2.ORB_create(nfeatures=features, fastThreshold=7)
    k1, d1 = orb.detectAndCompute(gray1, None)
    k2, d2 = orb.detectAndCompute(gray2, None)
    empty = np.zeros((0, 2))
    if d1 is None or d2 is None or len(k1) < 2 or len(k2) < 2:
        return empty, empty
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    fwd = matcher.knnMatch(d1, d2, k=2)
    back = {m.queryIdx: m.trainIdx for m in matcher.match(d2, d1)}
    pairs = [(m.queryIdx, m.trainIdx) for m, *rest in (p for p in fwd if p)
             if (not rest or m.distance < ratio * rest[0].distance) and back.get(m.trainIdx) == m.queryIdx]
    if not pairs:
        return empty, empty
    a, b = np.array(pairs).T
    x1 = np.array([k1[i].pt for i in a], np.float64)
    x2 = np.array([k2[j].pt for j in b], np.float64)
    return x1, x2


def match_homography(x1: np.ndarray, x2: np.ndarray, threshold: float = 3.0) -> Optional[np.ndarray]:
    """The robust homography [3, 3] with x2 ~ H x1 (MAGSAC, `threshold` pixels), or None with too few matches
    or too few inliers."""
    if len(x1) < MIN_MATCHES:
        return None
    try:
        H, mask = cv2.findHomography(x1, x2, cv2.USAC_MAGSAC, threshold, maxIters=2000, confidence=0.999)
    except cv2.error:
        return None
    if H is None or mask is None or int(mask.sum()) < MIN_MATCHES // 2 or not np.isfinite(H).all():
        return None
    return H


def seeded_flow(flow: Callable[[np.ndarray, np.ndarray], np.ndarray], gray1: np.ndarray, gray2: np.ndarray,
                H: np.ndarray) -> np.ndarray:
    """Flow 1 -> 2 [H, W, 2] float32 from a homography seed H (x2 ~ H x1): `flow` (e.g. a DisFlow) runs
    between image 1 and image 2 warped back by H (what is left after the global motion), and the result
    is composed with H: f(x) = H(x + r(x)) - x."""
    h, w = gray1.shape[:2]
    back = cv2.warpPerspective(gray2, H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_REPLICATE)
    r = flow(gray1, back)
    xs, ys = _pixel_grid(h, w)
    px, py = xs + r[..., 0], ys + r[..., 1]
    den = H[2, 0] * px + H[2, 1] * py + H[2, 2]
    den = np.where(np.abs(den) < 1e-9, 1e-9, den)
    qx = (H[0, 0] * px + H[0, 1] * py + H[0, 2]) / den
    qy = (H[1, 0] * px + H[1, 1] * py + H[1, 2]) / den
    return np.stack([qx - xs, qy - ys], -1).astype(np.float32)


def seeded_pair(flow: Callable[[np.ndarray, np.ndarray], np.ndarray], gray1: np.ndarray, gray2: np.ndarray,
                features: int = 2000) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """(forward 1 -> 2, backward 2 -> 1) flows seeded by the ORB matches' homography, or None when the
    features do not give one (too little texture, too few matches)."""
    x1, x2 = sparse_matches(gray1, gray2, features)
    H = match_homography(x1, x2)
    if H is None:
        return None
    return seeded_flow(flow, gray1, gray2, H), seeded_flow(flow, gray2, gray1, np.linalg.inv(H))


def pair_with_fallback(flow: Callable[[np.ndarray, np.ndarray], np.ndarray], gray1: np.ndarray, gray2: np.ndarray,
                       tau: float, below: float, plain: Optional[tuple[np.ndarray, np.ndarray]] = None) -> dict:
    """Forward and backward flows between two grey images with their forward-backward confidences; when the
    plain flows (given, or computed with `flow`) pass the check (confidence > 0.5) on less than `below` of
    the image, the ORB-seeded pair is made and kept if more of the image passes with it.
    Returns {"forward", "forward_conf", "backward", "backward_conf", "plain_share", "seed_share" (None when
    not tried or no seed), "seeded" (bool: the seeded pair is the one returned)}."""
    f, b = plain if plain is not None else (flow(gray1, gray2), flow(gray2, gray1))
    cf, cb = forward_backward_confidence(f, b, tau), forward_backward_confidence(b, f, tau)
    share = float((cf > 0.5).mean())
    out = {"forward": f, "forward_conf": cf, "backward": b, "backward_conf": cb, "plain_share": share,
           "seed_share": None, "seeded": False}
    if share >= below:
        return out
    pair = seeded_pair(flow, gray1, gray2)
    if pair is None:
        return out
    sf, sb = pair
    scf, scb = forward_backward_confidence(sf, sb, tau), forward_backward_confidence(sb, sf, tau)
    out["seed_share"] = float((scf > 0.5).mean())
    if out["seed_share"] > share:
        out.update(forward=sf, forward_conf=scf, backward=sb, backward_conf=scb, seeded=True)
    return out

"""Epipolar geometry from dense correspondences: a robust fundamental matrix and per-pixel Sampson errors."""

from __future__ import annotations

from typing import Optional

import cv2
import numpy as np


def sampson_error(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Sampson distance (pixels) of correspondences x1 [N, 2] -> x2 [N, 2] under F (x2^T F x1 = 0).

    e = (x2^T F x1) / sqrt((F x1)_1^2 + (F x1)_2^2 + (F^T x2)_1^2 + (F^T x2)_2^2): the first-order
    distance of the 4-D point (x1, x2) to the variety of exact correspondences.
    """
    x1 = np.asarray(x1, np.float64)
    x2 = np.asarray(x2, np.float64)
    assert x1.shape == x2.shape and x1.shape[-1] == 2, f"x1, x2: expected [N, 2], got {x1.shape}, {x2.shape}"
    u1, v1, u2, v2 = x1[:, 0], x1[:, 1], x2[:, 0], x2[:, 1]
    a = F[0, 0] * u1 + F[0, 1] * v1 + F[0, 2]        # F x1
    b = F[1, 0] * u1 + F[1, 1] * v1 + F[1, 2]
    c = F[2, 0] * u1 + F[2, 1] * v1 + F[2, 2]
    at = F[0, 0] * u2 + F[1, 0] * v2 + F[2, 0]       # F^T x2
    bt = F[0, 1] * u2 + F[1, 1] * v2 + F[2, 1]
    num = u2 * a + v2 * b + c
    den = a * a + b * b + at * at + bt * bt
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-30))


def fundamental_from_flow(flow: np.ndarray, weight: Optional[np.ndarray] = None, samples: int = 8000,
                          threshold: float = 1.0, seed: int = 0) -> Optional[np.ndarray]:
    """A robust F (3x3, x2^T F x1 = 0) from a dense flow field [H, W, 2] (pixels) mapping image 1 -> image 2.

    Fits OpenCV's USAC_MAGSAC on up to `samples` random pixels whose weight [H, W] exceeds 0.5;
    `threshold` is the inlier distance in pixels. None when too few points or no model.
    """
    H, W = flow.shape[:2]
    ys, xs = np.mgrid[0:H, 0:W]
    ok = np.isfinite(flow).all(-1)
    if weight is not None:
        ok &= weight > 0.5
    idx = np.flatnonzero(ok.ravel())
    if len(idx) < 16:
        return None
    rng = np.random.default_rng(seed)
    if len(idx) > samples:
        idx = rng.choice(idx, samples, replace=False)
    x1 = np.stack([xs.ravel()[idx], ys.ravel()[idx]], 1).astype(np.float64)
    x2 = x1 + flow.reshape(-1, 2)[idx]
    try:
        F, _ = cv2.findFundamentalMat(x1, x2, cv2.USAC_MAGSAC, threshold, 0.999, 2000)
    except cv2.error:  # USAC asserts instead of returning nothing on degenerate input (no motion, a plane)
        return None
    if F is None or F.shape != (3, 3) or not np.isfinite(F).all():
        return None
    return F


def dense_sampson(F: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Sampson error (pixels) of every pixel's flow correspondence, [H, W]."""
    H, W = flow.shape[:2]
    ys, xs = np.mgrid[0:H, 0:W]
    x1 = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    x2 = x1 + flow.reshape(-1, 2)
    return sampson_error(F, x1, x2).reshape(H, W)


def relative_pose_from_flow(x1: np.ndarray, x2: np.ndarray, K: np.ndarray, weight: Optional[np.ndarray] = None,
                            threshold: float = 1.0, seed: int = 0) -> Optional[tuple[np.ndarray, np.ndarray, int]]:
    """Camera 2 from camera 1 (x_2 = R x_1 + t, |t| = 1) from pixel correspondences x1, x2 [N, 2].

    Essential matrix by RANSAC, then the cheirality test of cv2.recoverPose with a large distance
    threshold (its default of 50 rejects every point on a short baseline). Returns (R [3, 3], t [3],
    inliers) or None.
    """
    x1 = np.asarray(x1, np.float64)
    x2 = np.asarray(x2, np.float64)
    if weight is not None:
        keep = weight > 0.5
        x1, x2 = x1[keep], x2[keep]
    if len(x1) < 16:
        return None
    cv2.setRNGSeed(seed)
    try:
        E, mask = cv2.findEssentialMat(x1, x2, K, cv2.RANSAC, 0.999, threshold)
    except cv2.error:  # degenerate input
        return None
    if E is None or E.shape != (3, 3):
        return None
    inliers, R, t, _mask, _pts = cv2.recoverPose(E, x1, x2, K, distanceThresh=1e6, mask=mask.copy())
    if inliers < 8 or not np.isfinite(t).all():
        return None
    return R, t[:, 0] / max(np.linalg.norm(t), 1e-12), int(inliers)


def triangulate_inverse_depth(rays: np.ndarray, targets: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                              min_parallax: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Inverse depths d [N] of camera-1 rays r [N, 3] (z = 1) seen at pixels targets [N, 2] in camera 2.

    Camera 2 sees p = R r + t d; d solves m x (R r + t d) = 0 (m = K^-1 [u, 1]) in least squares.
    Returns (d, ok) with ok where d > 0 and the point's parallax against infinity exceeds
    `min_parallax` pixels.
    """
    m = np.concatenate([targets, np.ones_like(targets[:, :1])], 1) @ np.linalg.inv(K).T
    a = np.cross(m, rays @ R.T)
    b = np.cross(m, np.broadcast_to(t, m.shape))
    d = -np.sum(a * b, 1) / np.maximum(np.sum(b * b, 1), 1e-18)
    p_inf = rays @ R.T
    p = p_inf + t[None] * d[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        u_inf = p_inf[:, :2] / p_inf[:, 2:3]
        u = p[:, :2] / p[:, 2:3]
        parallax = np.linalg.norm((u - u_inf) * np.array([K[0, 0], K[1, 1]]), axis=1)
    ok = (d > 0) & (p[:, 2] > 0) & (p_inf[:, 2] > 0) & np.isfinite(parallax) & (parallax > min_parallax)
    return d, ok

"""Trajectory accuracy: timestamp association, Umeyama alignment (SE(3) / Sim(3)), ATE and RPE.

Poses are camera-to-world 4x4 [N, 4, 4]; errors in metres (translation) and degrees (rotation).
"""

from __future__ import annotations

import numpy as np

from dlrecon.errors import DlreconError
from dlrecon.io.tum import associate  # noqa: F401  (TUM's rule; part of this module's API)


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares (R [3,3], t [3], s) with dst ~ s R src + t (Umeyama 1991). src, dst: [N, 3]."""
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    assert src.shape == dst.shape and src.ndim == 2 and src.shape[1] == 3, "src/dst must both be [N, 3]"
    if len(src) < 3:
        raise DlreconError(f"alignment needs at least 3 associated poses, got {len(src)}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0  # keep a proper rotation
    R = U @ S @ Vt
    var_s = (xs ** 2).sum() / len(src)
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def align(est: np.ndarray, gt: np.ndarray, mode: str = "se3") -> tuple[np.ndarray, dict]:
    """Align estimated poses [N,4,4] to ground truth [N,4,4] by their positions.
    mode "se3" (rigid) or "sim3" (rigid + scale, for up-to-scale monocular runs).
    Returns the aligned poses [N,4,4] and {"R", "t", "scale"}."""
    if mode not in ("se3", "sim3"):
        raise DlreconError(f"alignment must be 'se3' or 'sim3', got {mode!r}")
    R, t, s = umeyama(est[:, :3, 3], gt[:, :3, 3], with_scale=(mode == "sim3"))
    out = np.array(est, float, copy=True)
    out[:, :3, :3] = R[None] @ est[:, :3, :3]
    out[:, :3, 3] = s * est[:, :3, 3] @ R.T + t
    return out, {"R": R, "t": t, "scale": s}


def error_stats(err: np.ndarray) -> dict:
    """rmse, mean, median, std (population), min, max of a 1-D error array."""
    err = np.asarray(err, float)
    return {"rmse": float(np.sqrt(np.mean(err ** 2))), "mean": float(err.mean()), "median": float(np.median(err)),
            "std": float(err.std()), "min": float(err.min()), "max": float(err.max())}


def ate(gt: np.ndarray, est: np.ndarray, mode: str = "se3") -> dict:
    """Absolute trajectory error of already associated poses gt, est [N,4,4] after `align`.
    Returns error_stats in metres plus "scale", "count" and "errors" [N]."""
    assert gt.shape == est.shape and gt.shape[1:] == (4, 4), "gt and est must both be [N, 4, 4]"
    aligned, tf = align(est, gt, mode)
    err = np.linalg.norm(aligned[:, :3, 3] - gt[:, :3, 3], axis=1)
    out = error_stats(err)
    out.update(scale=tf["scale"], count=len(err), errors=err, alignment=mode)
    return out


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Angle of rotation matrices [N, 3, 3] in degrees."""
    cos = (np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def rpe(gt: np.ndarray, est: np.ndarray, delta: int = 1, scale: float = 1.0) -> dict:
    """Relative pose error over all pairs (i, i + delta) of associated poses [N,4,4].
    E = (gt_i^-1 gt_j)^-1 (est_i^-1 est_j), est translations multiplied by `scale` first
    (the Sim(3) scale for up-to-scale runs). Returns {"trans": stats in metres, "rot": stats in degrees}."""
    if delta < 1 or delta >= len(gt):
        raise DlreconError(f"RPE delta must be in [1, {len(gt) - 1}], got {delta}")
    est = np.array(est, float, copy=True)
    est[:, :3, 3] *= scale
    inv = np.linalg.inv
    rel_gt = inv(gt[:-delta]) @ gt[delta:]
    rel_est = inv(est[:-delta]) @ est[delta:]
    E = inv(rel_gt) @ rel_est
    return {"trans": error_stats(np.linalg.norm(E[:, :3, 3], axis=1)), "rot": error_stats(rotation_angle_deg(E[:, :3, :3])),
            "delta": delta}

"""The focal length of an uncalibrated camera (square pixels, principal point at the image centre, as the
ingest guess assumes), two ways.

Two views: with the right calibration K, E = K^T F K is an essential matrix, its two non-zero singular values
equal (Mendonca and Cipolla's criterion); the defect (s1 - s2) / s1 of K(f)^T F K(f), summed over pairs, is
searched over f (`focal_from_fundamentals`). Exact on exact F, but on the motions video has it is weak: see
below. Kept as the known-answer reference of the criterion.

Many views (what the Tracker uses, `track_views` + `focal_from_tracks`): corner tracks over the first frames
and a robust bundle adjustment with f as a parameter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Sequence

import cv2
import numpy as np


def calibration(f: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def essential_defect(F: np.ndarray, f: float, cx: float, cy: float) -> float:
    """(s1 - s2) / s1 of the singular values of K(f)^T F K(f): 0 for a true essential matrix."""
    K = calibration(f, cx, cy)
    s = np.linalg.svd(K.T @ F @ K, compute_uv=False)
    return float((s[0] - s[1]) / max(s[0], 1e-300))


def focal_cost(Fs: Sequence[np.ndarray], weights: Sequence[float], f: float, cx: float, cy: float) -> float:
    return float(sum(w * essential_defect(F, f, cx, cy) for F, w in zip(Fs, weights)) / max(sum(weights), 1e-300))


def focal_from_fundamentals(Fs: Sequence[np.ndarray], cx: float, cy: float, guess: float,
                            weights: Optional[Sequence[float]] = None, span: float = 4.0,
                            steps: int = 121) -> tuple[float, float]:
    """(focal length in pixels, its cost) minimising the summed essential-matrix defect of fundamental
    matrices Fs (pixel coordinates of one camera, principal point cx, cy) over [guess / span, guess * span]."""
    if not Fs:
        raise ValueError("focal_from_fundamentals needs at least one fundamental matrix")
    w = [1.0] * len(Fs) if weights is None else list(weights)
    logs = np.linspace(math.log(guess / span), math.log(guess * span), steps)
    costs = [focal_cost(Fs, w, math.exp(x), cx, cy) for x in logs]
    i = int(np.argmin(costs))
    a, b = logs[max(i - 1, 0)], logs[min(i + 1, steps - 1)]
    g = (math.sqrt(5) - 1) / 2
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = focal_cost(Fs, w, math.exp(c), cx, cy), focal_cost(Fs, w, math.exp(d), cx, cy)
    for _ in range(40):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = focal_cost(Fs, w, math.exp(c), cx, cy)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = focal_cost(Fs, w, math.exp(d), cx, cy)
    x = 0.5 * (a + b)
    return math.exp(x), focal_cost(Fs, w, math.exp(x), cx, cy)


# ----- multi-view: a bundle adjustment with the focal length as a parameter
#
# Two views say little about f on the motions video has: when both optical axes lie in one plane (a camera
# turning about the vertical while it moves level, an orbit about a point) the principal points lie on
# corresponding epipolar lines and the fundamental matrix is the same for a range of focal lengths (Bougnoux's
# degeneracy): that is where the defect search above was 17-25% off. Three or more views of a turning camera
# fix f (the rotation a wrong f would need differs from view to view), so the estimate below tracks corners
# through the first frames (pyramidal Lucas-Kanade, forward-backward checked), keeps a view each time they
# have moved `step_px`, builds poses and inverse depths for a candidate f (essential matrix of the first two
# views, then PnP and triangulation view by view), adjusts them with f held for a grid of f (the profile of
# the cost over f), then frees f from the grid's best. Pure translation leaves the profile flat (the scene
# scales with f), and so do views filled by movers: the profile's contrast says whether to trust it.

@dataclass
class FocalFit:
    """A multi-view focal-length estimate (pixels of the images the tracks were taken in)."""

    focal: float
    cost: float                 # robust reprojection cost per observation at the optimum (px^2)
    rel_sigma: float            # Gauss-Newton standard deviation of f relative to f (information of the views)
    inliers: float              # share of the observations reprojected within 2 Cauchy widths
    contrast: float             # highest / lowest cost of the profile over f: near 1, the views say little about f
    views: int
    tracks: int
    observations: int
    profile: list = field(default_factory=list)  # (f, cost per observation with f held) over the grid
    # with `distortion`: the same views under a lens with radial distortion k1 (OpenCV's model), f refitted
    lens_focal: Optional[float] = None
    k1: Optional[float] = None
    k1_sigma: Optional[float] = None            # Gauss-Newton standard deviation of k1
    lens_rel_sigma: Optional[float] = None      # ... and of f relative to f, k1 free beside it
    lens_cost: Optional[float] = None


def track_views(grays: Sequence[np.ndarray], step_px: float, max_views: int, max_corners: int = 300,
                min_distance: int = 8, fb_max: float = 1.0, quality: float = 0.001) -> tuple[list[int], np.ndarray]:
    """(frame indices of the kept views, observations float64 [V, T, 2] in pixels, NaN where a track is not
    seen): corners followed frame to frame by pyramidal Lucas-Kanade (a point whose backward track misses its
    start by more than `fb_max` px ends), a view kept each time the tracks' median motion since the last one
    reaches `step_px`, new corners added at each kept view."""
    lk = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))

    def corners(gray: np.ndarray, taken: np.ndarray, want: int) -> np.ndarray:
        mask = np.full(gray.shape, 255, np.uint8)
        for x, y in taken:
            cv2.circle(mask, (int(round(x)), int(round(y))), min_distance, 0, -1)
        p = cv2.goodFeaturesToTrack(gray, want, quality, min_distance, mask=mask, blockSize=7)
        return np.zeros((0, 2), np.float32) if p is None else p.reshape(-1, 2)

    views, rows = [0], [{}]
    pts = corners(grays[0], np.zeros((0, 2)), max_corners)
    ids = np.arange(len(pts))
    nxt = len(pts)
    rows[0] = dict(zip(ids.tolist(), pts.astype(np.float64)))
    last = pts.copy()            # positions at the last kept view of the live tracks
    for t in range(1, len(grays)):
        if len(pts) == 0:
            break
        p1, st, _ = cv2.calcOpticalFlowPyrLK(grays[t - 1], grays[t], pts.reshape(-1, 1, 2), None, **lk)
        p0, st0, _ = cv2.calcOpticalFlowPyrLK(grays[t], grays[t - 1], p1, None, **lk)
        p1, p0 = p1.reshape(-1, 2), p0.reshape(-1, 2)
        h, w = grays[t].shape[:2]
        ok = ((st.ravel() == 1) & (st0.ravel() == 1) & (np.linalg.norm(p0 - pts, axis=1) < fb_max)
              & (p1[:, 0] >= 0) & (p1[:, 1] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] <= h - 1))
        pts, ids, last = p1[ok], ids[ok], last[ok]
        if len(pts) and np.median(np.linalg.norm(pts - last, axis=1)) >= step_px:
            views.append(t)
            rows.append(dict(zip(ids.tolist(), pts.astype(np.float64))))
            if len(views) >= max_views:
                break
            new = corners(grays[t], pts, max_corners - len(pts)) if len(pts) < max_corners else np.zeros((0, 2), np.float32)
            pts = np.concatenate([pts, new]).astype(np.float32)
            ids = np.concatenate([ids, np.arange(nxt, nxt + len(new))])
            nxt += len(new)
            rows[-1].update(zip(ids[-len(new):].tolist(), new.astype(np.float64)) if len(new) else [])
            last = pts.copy()
    obs = np.full((len(views), nxt, 2), np.nan)
    for v, row in enumerate(rows):
        if row:
            k = np.fromiter(row.keys(), int)
            obs[v, k] = np.array(list(row.values()))
    seen = (~np.isnan(obs[..., 0])).sum(0) >= 2
    return views, obs[:, seen]


def undistort_radial(xd: np.ndarray, k1: float, iterations: int = 12) -> np.ndarray:
    """Ideal normalised coordinates [N, 2] of distorted ones xd [N, 2] under x_d = x (1 + k1 |x|^2), by
    fixed-point iteration (converges for lens-like |k1| |x|^2 well under 1)."""
    x = np.array(xd, np.float64)
    for _ in range(iterations):
        x = xd / (1 + k1 * (x ** 2).sum(1, keepdims=True))
    return x


def _rotations(rvecs: np.ndarray) -> np.ndarray:
    """Rotation matrices [N, 3, 3] of axis-angle vectors [N, 3] (Rodrigues)."""
    theta = np.linalg.norm(rvecs, axis=1)[:, None, None]
    k = rvecs / np.maximum(theta[:, :, 0], 1e-12)
    Kx = _skew(k)
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * Kx @ Kx


def _skew(v: np.ndarray) -> np.ndarray:
    """[N, 3, 3] cross-product matrices of vectors [N, 3]."""
    S = np.zeros((len(v), 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 0] = -v[:, 2], v[:, 1], v[:, 2]
    S[:, 1, 2], S[:, 2, 0], S[:, 2, 1] = -v[:, 0], -v[:, 1], v[:, 0]
    return S


def _apply(R: np.ndarray, x: np.ndarray) -> np.ndarray:
    """R [N, 3, 3] x [N, 3] -> [N, 3], written out (einsum was the bottleneck here)."""
    return R[:, :, 0] * x[:, 0:1] + R[:, :, 1] * x[:, 1:2] + R[:, :, 2] * x[:, 2:3]


class _Problem:
    """Observations [V, T, 2] of T tracks in V views; each track's point lies on the ray through its first
    observation (its anchor view) at inverse depth rho. Unknowns: f (as log f) and the world-to-camera poses
    (R [V, 3, 3], t [V, 3]) of views 1..V-1 (view 0 is the world), updated as R <- exp([dw]x) R, t <- t + dt --
    the "camera" block, C = 1 + 6 (V - 1) -- and rho per track. With `distortion`, the radial coefficient k1
    of OpenCV's lens model (x_d = x (1 + k1 |x|^2), normalised coordinates) is a second intrinsic, C = 2 + 6
    (V - 1): predictions are distorted, anchor observations undistorted (`undistort_radial`)."""

    def __init__(self, obs: np.ndarray, cx: float, cy: float, distortion: bool = False):
        self.V, self.T = obs.shape[:2]
        self.distortion = distortion
        self.ni = 2 if distortion else 1                        # intrinsics in the camera block: log f (, k1)
        self.C = self.ni + 6 * (self.V - 1)
        self.cx, self.cy = cx, cy
        seen = ~np.isnan(obs[..., 0])
        self.anchor = seen.argmax(0)                            # [T]
        v, j = np.nonzero(seen & (np.arange(self.V)[:, None] != self.anchor[None, :]))
        self.ov, self.oj, self.uv = v, j, obs[v, j]             # observations other than the anchors
        self.oa = self.anchor[j]
        self.auv = obs[self.oa, j]                              # the anchor observation of each

    def _chain(self, logf: float, R: np.ndarray, t: np.ndarray, rho: np.ndarray, k1: float = 0.0):
        f = math.exp(logf)
        if self.distortion:
            a = undistort_radial(np.column_stack([self.auv[:, 0] - self.cx, self.auv[:, 1] - self.cy]) / f, k1)
            m = np.column_stack([a, np.ones(len(self.oj))])
        else:
            m = np.column_stack([(self.auv[:, 0] - self.cx) / f, (self.auv[:, 1] - self.cy) / f, np.ones(len(self.oj))])
        Ra, Rv = R[self.oa], R[self.ov]
        d = m / rho[self.oj, None] - t[self.oa]
        Xw = _apply(np.transpose(Ra, (0, 2, 1)), d)                # R_a^T (X_a - t_a)
        Xv = _apply(Rv, Xw) + t[self.ov]
        z = np.where(np.abs(Xv[:, 2]) < 1e-9, 1e-9, Xv[:, 2])
        if self.distortion:
            x = Xv[:, :2] / z[:, None]
            uv = f * x * (1 + k1 * (x ** 2).sum(1, keepdims=True)) + [self.cx, self.cy]
        else:
            uv = np.column_stack([f * Xv[:, 0] / z + self.cx, f * Xv[:, 1] / z + self.cy])
        return f, m, Ra, Rv, d, Xw, Xv, z, uv

    def residuals(self, logf: float, R: np.ndarray, t: np.ndarray, rho: np.ndarray, k1: float = 0.0) -> np.ndarray:
        """[N, 2] reprojection errors (pixels) of the observations."""
        return self._chain(logf, R, t, rho, k1)[-1] - self.uv

    def jacobians(self, logf: float, R: np.ndarray, t: np.ndarray, rho: np.ndarray, k1: float = 0.0):
        """(residuals [N, 2], local camera-block Jacobian [N, 2, 12 + ni] -- log f (and k1), the observing view's
        (dw, dt), the anchor's (dw, dt) -- with its columns in the camera block [N, 12 + ni] (C, a dummy, for
        view 0), inverse-depth derivative [N, 2])."""
        f, m, Ra, Rv, d, Xw, Xv, z, uv = self._chain(logf, R, t, rho, k1)
        n, ni = len(z), self.ni
        P = np.zeros((n, 2, 3))                                    # d pixel / d Xv
        P[:, 0, 0] = P[:, 1, 1] = f / z
        P[:, 0, 2], P[:, 1, 2] = -f * Xv[:, 0] / z ** 2, -f * Xv[:, 1] / z ** 2
        if self.distortion:                                        # d distorted / d ideal (normalised), [n, 2, 2]
            x = Xv[:, :2] / z[:, None]
            D = 2 * k1 * x[:, :, None] * x[:, None, :]
            D[:, 0, 0] += 1 + k1 * (x ** 2).sum(1)
            D[:, 1, 1] += 1 + k1 * (x ** 2).sum(1)
            P = D @ P
        RvRaT = Rv @ np.transpose(Ra, (0, 2, 1))
        r_ = rho[self.oj, None]
        J = np.empty((n, 2, 12 + ni))
        if self.distortion:   # the intrinsics reach the anchors' rays through the undistortion: central differences
            for c, (dl, dk) in enumerate(((1e-6, 0.0), (0.0, 1e-6))):
                J[:, :, c] = (self._chain(logf + dl, R, t, rho, k1 + dk)[-1]
                              - self._chain(logf - dl, R, t, rho, k1 - dk)[-1]) / 2e-6
        else:
            dX_dlogf = _apply(RvRaT, -np.column_stack([m[:, 0], m[:, 1], np.zeros(n)]) / r_)
            J[:, :, 0] = uv - [self.cx, self.cy] + np.einsum("nij,nj->ni", P, dX_dlogf)
        J[:, :, ni:ni + 3] = P @ -_skew(_apply(Rv, Xw))            # exp([dw]x) R_v X_w + t_v
        J[:, :, ni + 3:ni + 6] = P
        J[:, :, ni + 6:ni + 9] = P @ (RvRaT @ _skew(d))            # R_a^T exp(-[dw]x) (X_a - t_a)
        J[:, :, ni + 9:ni + 12] = -(P @ RvRaT)
        cols = np.empty((n, 12 + ni), int)
        cols[:, :ni] = np.arange(ni)
        for k, views in ((ni, self.ov), (ni + 6, self.oa)):
            base = np.where(views > 0, ni + 6 * (views - 1), -1)
            for c in range(6):
                cols[:, k + c] = np.where(base >= 0, base + c, self.C)
        Jr = np.einsum("nij,nj->ni", P, _apply(RvRaT, -m / r_ ** 2))
        return uv - self.uv, J, cols, Jr


def _robust(r: np.ndarray, scale: float) -> tuple[float, np.ndarray]:
    """Cauchy cost sum c^2 log(1 + |r|^2 / c^2) of residuals [N, 2] and the IRLS weight [N] of each."""
    q = (r ** 2).sum(1) / scale ** 2
    return float(scale ** 2 * np.log1p(q).sum()), 1.0 / (1.0 + q)


def _bundle(prob: _Problem, logf: float, R: np.ndarray, t: np.ndarray, rho: np.ndarray, free_focal: bool,
            scale_px: float, iters: int, k1: float = 0.0):
    """Levenberg-Marquardt on the robust (IRLS) reprojection cost with the inverse depths eliminated (Schur
    complement: each rho is one scalar, so its block is diagonal); k1 is free when `prob.distortion`. Returns
    (log f, R, t, rho, cost, reduced normal matrix at the end [C, C], k1)."""
    cost, _ = _robust(prob.residuals(logf, R, t, rho, k1), scale_px)
    lam, T = 1e-3, prob.T
    C1 = prob.C + 1                                                   # the camera block and a dummy column
    for _ in range(iters):
        r, J, cols, Jr = prob.jacobians(logf, R, t, rho, k1)
        cost, w = _robust(r, scale_px)
        # normal equations from each observation's 13 local columns, summed into place by bincount
        Jw = J * w[:, None, None]
        outer = np.einsum("nki,nkj->nij", Jw, J)                       # [N, 13, 13]
        Hcc = np.bincount((cols[:, :, None] * C1 + cols[:, None, :]).ravel(), outer.ravel(), C1 * C1).reshape(C1, C1)
        gc = np.bincount(cols.ravel(), np.einsum("nki,nk->ni", Jw, r).ravel(), C1)
        hcr = np.einsum("nki,nk->ni", Jw, Jr)                          # [N, 13]
        Hcr = np.bincount((prob.oj[:, None] * C1 + cols).ravel(), hcr.ravel(), T * C1).reshape(T, C1)
        Hrr = np.bincount(prob.oj, w * (Jr ** 2).sum(1), T) + 1e-12
        gr = np.bincount(prob.oj, w * (Jr * r).sum(1), T)
        Hcc, gc, Hcr = Hcc[:-1, :-1], gc[:-1], Hcr[:, :-1]
        if not free_focal:
            Hcc[0, :], Hcc[:, 0], gc[0], Hcr[:, 0] = 0.0, 0.0, 0.0, 0.0
            Hcc[0, 0] = 1.0
        improved, rel = False, 0.0
        for _try in range(8):
            Hl = Hrr * (1 + lam)                                       # damped: diag(H) (1 + lambda)
            A = Hcc + lam * np.diag(np.diag(Hcc) + 1e-9) - np.einsum("ti,tj->ij", Hcr, Hcr / Hl[:, None])
            b = gc - np.einsum("ti,t->i", Hcr, gr / Hl)
            try:
                dc = -np.linalg.solve(A, b)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            dr = -(gr + np.einsum("ti,i->t", Hcr, dc)) / Hl
            step = dc[prob.ni:].reshape(-1, 6)
            nR, nt = R.copy(), t.copy()
            nR[1:] = _rotations(step[:, :3]) @ R[1:]
            nt[1:] = t[1:] + step[:, 3:]
            nlogf, nrho = logf + dc[0], np.maximum(rho + dr, 1e-4)
            nk1 = k1 + dc[1] if prob.distortion else k1
            ncost, _ = _robust(prob.residuals(nlogf, nR, nt, nrho, nk1), scale_px)
            if ncost < cost:
                rel = (cost - ncost) / max(cost, 1e-12)
                logf, R, t, rho, cost, k1 = nlogf, nR, nt, nrho, ncost, nk1
                lam = max(lam / 3, 1e-7)
                improved = True
                break
            lam *= 4
        if not improved or rel < 1e-7:
            break
    S = Hcc - np.einsum("ti,tj->ij", Hcr, Hcr / Hrr[:, None])        # reduced normal matrix, undamped
    return logf, R, t, rho, cost, S, k1


def _initial(obs: np.ndarray, f: float, cx: float, cy: float, prob: _Problem):
    """(R [V, 3, 3], t [V, 3], rho [T]) for focal length f: the first two views' essential matrix, then view by
    view PnP on the points triangulated so far and triangulation of the tracks it newly sees; None when the
    first pair fails."""
    K = calibration(f, cx, cy)
    V, T = obs.shape[:2]
    seen = ~np.isnan(obs[..., 0])
    both = seen[0] & seen[1]
    if both.sum() < 12:
        return None
    E, mask = cv2.findEssentialMat(obs[0, both], obs[1, both], K, cv2.RANSAC, 0.999, 1.0)
    if E is None or E.shape != (3, 3):
        return None
    _, R, t, _ = cv2.recoverPose(E, obs[0, both], obs[1, both], K, mask=mask)
    Rt = [np.eye(3, 4), np.hstack([R, t])]
    X = np.full((T, 3), np.nan)                                   # world points

    def triangulate(a: int, b: int, sel: np.ndarray) -> None:
        if not sel.any():
            return
        P = cv2.triangulatePoints(K @ Rt[a], K @ Rt[b], obs[a, sel].T, obs[b, sel].T)
        Xs = (P[:3] / P[3]).T
        za = (Xs @ Rt[a][:, :3].T + Rt[a][:, 3])[:, 2]
        zb = (Xs @ Rt[b][:, :3].T + Rt[b][:, 3])[:, 2]
        good = (za > 0) & (zb > 0) & np.isfinite(Xs).all(1)
        idx = np.nonzero(sel)[0][good]
        X[idx] = Xs[good]

    triangulate(0, 1, both)
    for v in range(2, V):
        known = seen[v] & ~np.isnan(X[:, 0])
        pose = None
        if known.sum() >= 8:
            ok, rvec, tvec, inl = cv2.solvePnPRansac(X[known], obs[v, known], K, None, reprojectionError=2.0,
                                                     iterationsCount=100, flags=cv2.SOLVEPNP_EPNP)
            if ok and inl is not None and len(inl) >= 6:
                pose = np.hstack([cv2.Rodrigues(rvec)[0], tvec])
        Rt.append(pose if pose is not None else Rt[-1].copy())
        for a in range(v):
            triangulate(a, v, seen[v] & seen[a] & np.isnan(X[:, 0]) & (prob.anchor == a))
    R = np.stack([p[:, :3] for p in Rt])
    t = np.stack([p[:, 3] for p in Rt])
    rho = np.full(T, np.nan)
    good = ~np.isnan(X[:, 0])
    a = prob.anchor[good]
    za = _apply(R[a], X[good])[:, 2] + t[a, 2]
    rho[good] = 1.0 / np.maximum(za, 1e-3)
    # tracks never triangulated (too little parallax: far points) start at the median's depth, far ones
    rho[~good] = np.median(rho[good]) * 0.5 if good.any() else 0.1
    return R, t, rho


def focal_from_tracks(obs: np.ndarray, cx: float, cy: float, guess: float, span: float = 2.5, grid: int = 7,
                      scale_px: float = 0.5, grid_iters: int = 6, iters: int = 40,
                      reject_px: float = 1.5, distortion: bool = False) -> Optional[FocalFit]:
    """The focal length (pixels) of views with tracks obs [V, T, 2] (NaN: not seen; `track_views`), principal
    point (cx, cy), square pixels. A robust bundle adjustment (Cauchy, width `scale_px`) has local minima in f
    when started far from it, so: for each of `grid` focal lengths log-spaced over [guess / span, guess * span]
    the reconstruction is built and adjusted with f held (`grid_iters` steps), and from the lowest-cost one f
    is freed (`iters` steps). None with fewer than 3 views, 20 tracks or no start that could be built.
    With `distortion`, the pinhole solution then starts a second adjustment with k1 free beside f (the
    `lens_*` and `k1*` fields; the pinhole ones are unchanged): a lens's barrel distortion left in the frames
    biases the pinhole f (+13% at k1 = -0.12 on a 40 degree lens), and f and k1 are told apart by views that
    see the same points near the centre and near the edge."""
    if obs.shape[0] < 3 or obs.shape[1] < 20:
        return None
    prob = _Problem(obs, cx, cy)
    obs_used = obs
    tried = []
    for f0 in np.exp(np.linspace(math.log(guess / span), math.log(guess * span), grid)):
        init = _initial(obs, float(f0), cx, cy, prob)
        if init is None:
            continue
        logf, R, t, rho, cost, _, _ = _bundle(prob, math.log(f0), *init, False, scale_px, grid_iters)
        tried.append((float(f0), cost / len(prob.ov), (R, t, rho)))
    if not tried:
        return None
    f0, _, start = min(tried, key=lambda x: x[1])
    logf, R, t, rho, cost, S, _ = _bundle(prob, math.log(f0), *start, True, scale_px, iters)
    out = np.linalg.norm(prob.residuals(logf, R, t, rho), axis=1) > reject_px
    if reject_px > 0 and out.any() and (~out).sum() >= 40:
        # observations the fit leaves far off (movers, track slips) would still pull f: drop them, refit
        kept = obs.copy()
        kept[prob.ov[out], prob.oj[out]] = np.nan
        obs_used = kept
        prob = _Problem(kept, cx, cy)
        logf, R, t, rho, cost, S, _ = _bundle(prob, logf, R, t, rho, True, scale_px, iters)
    r = prob.residuals(logf, R, t, rho)
    s2 = float(np.mean(np.minimum((r ** 2).sum(1), 9 * scale_px ** 2)) / 2)
    try:
        rel = math.sqrt(max(np.linalg.pinv(S, rcond=1e-12)[0, 0] * s2, 0.0))   # log f's sigma: f's relative one
    except np.linalg.LinAlgError:
        rel = float("inf")
    inl = float(np.mean(np.linalg.norm(r, axis=1) < 2 * scale_px))
    costs = [c for _, c, _ in tried]
    fit = FocalFit(math.exp(logf), cost / len(prob.ov), rel, inl, max(costs) / max(min(costs), 1e-12),
                   obs.shape[0], obs.shape[1], len(prob.ov),
                   [(f, c) for f, c, _ in tried])
    if distortion:
        lens = _Problem(obs_used, cx, cy, distortion=True)
        lf, _, _, _, lcost, S, k1 = _bundle(lens, logf, R, t, rho, True, scale_px, iters, 0.0)
        try:
            cov = np.linalg.pinv(S, rcond=1e-12)[:2, :2] * s2
        except np.linalg.LinAlgError:
            cov = np.full((2, 2), np.inf)
        fit.lens_focal, fit.k1, fit.lens_cost = math.exp(lf), float(k1), lcost / len(lens.ov)
        fit.lens_rel_sigma, fit.k1_sigma = (math.sqrt(max(float(cov[i, i]), 0.0)) for i in range(2))
    return fit

"""Dense bundle adjustment over a keyframe graph (DROID-SLAM style), in PyTorch with C++ per-pixel passes.

Unknowns: world-to-camera poses T_k [K, 4, 4] and inverse depths d_k [K, P] on a grid of P pixels per
keyframe. Each edge (i, j) says where i's grid pixels land in j (flow targets u~_ij [P, 2]) and how much
to trust each (w_ij [P] = flow confidence x (1 - P_i)). Residual and cost:

    p_ij   = R_ji r + t_ji d_i          (homogeneous point of i's pixel ray r = K^-1 [u, 1] seen from j)
    r_ij   = u~_ij - pi(p_ij)           (pixels)
    cost   = sum_ij sum_u w_ij(u) rho(|r_ij(u)|) + lambda_D sum_k sum_u m_k(u) (d_k(u) - 1/D~_k(u))^2

with rho the Cauchy loss of width c, minimised by Levenberg-Marquardt with IRLS weights
w rho'(|r|) / |r| = w / (1 + |r|^2 / c^2). Updates are left: T <- exp(xi) T, d <- d + delta.

The normal equations split into a small dense pose block B, a diagonal inverse-depth block C and the
coupling E; the Schur complement (B - E C^-1 E^T) xi = v - E C^-1 w gives the poses, back-substitution
the depths. E is kept per keyframe ("slots": the keyframe's own pose and the poses its edges point to),
so memory grows with edges x pixels, never keyframes^2 x pixels.

`bundle_adjust` reads in numbered steps, each a function here: 1. linearise (`_linearize`), 2. normal
equations (`pose_system`, `add_depth_prior`, `add_gauge`), 3. the damped Schur complement solve
(`schur_solve`), 4. update and cost (`_total_cost`), 5. Levenberg-Marquardt accept / reject (`lm_attempts`,
which `MotionProblem.fit` shares, with `_damped_solve` for its single 6 x 6 pose system).

The per-pixel passes (projection and robust cost, the linearisation, the motion-only fits' sums, the
rigid residual) run as C++ loops (csrc/ba.cpp, built on first use by `dlrecon.native`); the torch and
numpy code beside each is its twin, used without a compiler and held equal to it by the tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from dlrecon.geometry import se3
from dlrecon.native import Extension


@dataclass
class Camera:
    """Pinhole intrinsics at the tracking resolution (pixels)."""

    fx: float
    fy: float
    cx: float
    cy: float

    def rays(self, uv: torch.Tensor) -> torch.Tensor:
        """Pixel coordinates [..., 2] -> rays K^-1 [u, v, 1] [..., 3] (z = 1)."""
        x = (uv[..., 0] - self.cx) / self.fx
        y = (uv[..., 1] - self.cy) / self.fy
        return torch.stack([x, y, torch.ones_like(x)], -1)


@dataclass
class Reprojection:
    uv: torch.Tensor                  # [E, P, 2] projections of i's grid pixels into j (pixels)
    valid: torch.Tensor               # [E, P] bool: in front of camera j, finite
    Ji: Optional[torch.Tensor] = None  # [E, P, 2, 6] d uv / d xi_i
    Jj: Optional[torch.Tensor] = None  # [E, P, 2, 6] d uv / d xi_j
    Jd: Optional[torch.Tensor] = None  # [E, P, 2]    d uv / d d_i
    parts: tuple = ()                  # (T_ji, t, d, X, Y, iz): what the Jacobians are built from (`add_jacobians`)


def _depth_jacobian(cam: Camera, iz: torch.Tensor, X: torch.Tensor, Y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """d uv / d d [E, P, 2] from d p / d d = t_ji (inverse depths iz, normalised coordinates X, Y [E, P])."""
    return torch.stack([cam.fx * iz * (t[:, None, 0] - X * t[:, None, 2]),
                        cam.fy * iz * (t[:, None, 1] - Y * t[:, None, 2])], -1)


def reproject(poses: torch.Tensor, disps: torch.Tensor, rays: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor,
              cam: Camera, jacobians: bool | str = True) -> Reprojection:
    """Project keyframe ii's grid pixels (rays [P, 3], inverse depths disps[ii] [E, P]) into keyframes jj.

    poses: [K, 4, 4] world-to-camera. Jacobians are for left updates exp(xi) T and d + delta: all three
    with True, none with False, only Jj with "target" (motion-only fits), only Jd with "depth", Jj and Jd
    with "pair" (the BA, which moves Jj by Ad(T_ji) per edge instead of building Ji per pixel).
    """
    T_ji = poses[jj] @ se3.inverse(poses[ii])                       # [E, 4, 4] (in the poses' dtype)
    d = disps[ii]                                                    # [E, P]
    R, t = T_ji[:, :3, :3].to(d.dtype), T_ji[:, :3, 3].to(d.dtype)   # [E, 3, 3], [E, 3] in the depths' dtype
    p = rays[None] @ R.transpose(1, 2) + t[:, None] * d[..., None]   # [E, P, 3] homogeneous point in j
    x, y, z = p.unbind(-1)
    valid = (z > 1e-6 * d.abs().clamp(min=1e-9)) & (z > 0) & (d > 0)
    iz = 1.0 / torch.where(valid, z, torch.ones_like(z))
    X, Y = x * iz, y * iz                                            # normalised image coordinates
    uv = torch.stack([cam.fx * X + cam.cx, cam.fy * Y + cam.cy], -1)
    out = Reprojection(uv, valid & torch.isfinite(uv).all(-1), parts=(T_ji, t, d, X, Y, iz))
    return add_jacobians(out, cam, jacobians)


def add_jacobians(out: Reprojection, cam: Camera, jacobians: bool | str = True) -> Reprojection:
    """The Jacobians `reproject` names by `jacobians`, added to a projection it made (in place)."""
    if not jacobians:
        return out
    T_ji, t, d, X, Y, iz = out.parts
    if jacobians == "depth":
        out.Jd = _depth_jacobian(cam, iz, X, Y, t)
        return out
    fx, fy, zero = cam.fx, cam.fy, torch.zeros_like(X)
    # J_j = d pi / d p . [d I, -[p]x]   (exp(xi_j) p = p + d rho + phi x p), written out
    diz, XY = d * iz, X * Y
    out.Jj = torch.stack([fx * diz, zero, -fx * diz * X, -fx * XY, fx * (1 + X * X), -fx * Y,
                          zero, fy * diz, -fy * diz * Y, -fy * (1 + Y * Y), fy * XY, fy * X], -1).view(*d.shape, 2, 6)
    if jacobians == "target":
        return out
    out.Jd = _depth_jacobian(cam, iz, X, Y, t)
    if jacobians == "pair":
        return out
    # p = T_ji exp(-xi_i) [r; d] = exp(-Ad(T_ji) xi_i) p  ->  J_i = -J_j Ad(T_ji)
    out.Ji = (out.Jj.reshape(len(T_ji), -1, 6) @ -se3.adjoint(T_ji).to(d.dtype)).reshape(out.Jj.shape)
    return out


def rigid_residual(poses: torch.Tensor, disps: torch.Tensor, rays: torch.Tensor, cam: Camera, source: int,
                   others: list[int], targets: torch.Tensor, confidence: torch.Tensor,
                   min_confidence: float = 0.5, depth_iters: int = 3,
                   min_disp: float = 1e-6, backend: str = "auto",
                   metric: torch.Tensor | None = None, consensus: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """How far the flow of keyframe `source`'s grid pixels strays from the best rigid-motion prediction.

    poses [K, 4, 4] (world-to-camera), disps [K, P]; for each keyframe j in `others`, targets[n] [P, 2] is
    where the flow puts source's pixels in j and confidence[n] [P] its confidence. The prediction is
    pi(T_j T_source^-1 [r, d]) with the poses held and each pixel's inverse depth d first re-fitted to its
    confident edges (`depth_iters` Gauss-Newton steps from disps[source]; least squares, no (1 - P)
    weight: a pixel the BA has given up on still gets the depth that explains its flow best).
    Returns (err [E, P] = |flow target - prediction| in pixels, use [E, P] bool: valid and confidence above
    `min_confidence`; err is 0 where not use). With one edge the error is about the distance to the
    epipolar line; with several, one depth has to explain them all, so motion along the lines shows too.
    backend: as in `bundle_adjust` (the C++ kernel takes float64 depths; other dtypes use the torch code).
    With `metric` [P, 3] (each pixel's flow precision (Mxx, Mxy, Myy), `dlrecon.probability.pixel.aperture_metric`;
    torch code) the depth re-fit and err measure the residual r as sqrt(r^T M r): a 1-D texture's flow, arbitrary
    along its stripes, neither moves the depth nor counts as motion there.
    With `consensus`, each pixel's depth is then the one, among that least-squares fit, disps[source] and the depth
    that explains each edge alone (`single_edge_depths`), whose second-largest residual (the largest with one usable
    edge) is smallest: one bad edge (an occlusion, a smeared flow) pulls a least-squares depth off the good edges
    and makes a static pixel look moving on all of them, while a mover's flow fits no single depth on two edges.
    """
    P = disps.shape[1]
    if not others:
        return torch.zeros(0, P, dtype=disps.dtype), torch.zeros(0, P, dtype=torch.bool)
    err, use = _least_squares_residual(poses, disps, rays, cam, source, others, targets, confidence, min_confidence,
                                       depth_iters, min_disp, backend, metric)
    if not consensus or len(others) < 2:
        return err, use
    # the candidates' residuals in one projection: keyframe `source` once per candidate depth map, to every edge
    cand = torch.cat([disps[source][None], single_edge_depths(poses, rays, cam, source, others, targets, disps[source],
                                                              min_disp)])                               # [C, P]
    C, E, K = len(cand), len(others), len(poses)
    ii = (K + torch.arange(C)).repeat_interleave(E)
    jj = torch.tensor(others, dtype=torch.long).repeat(C)
    rep = reproject(torch.cat([poses, poses[source].expand(C, 4, 4)]), torch.cat([disps, cand.to(disps.dtype)]),
                    rays, ii, jj, cam, jacobians=False)
    res = targets.repeat(C, 1, 1) - rep.uv
    e_c = _residual_norm(res, metric)
    u_c = rep.valid & (confidence.repeat(C, 1) > min_confidence) & torch.isfinite(e_c)
    e_c = torch.where(u_c, e_c, torch.zeros_like(e_c)).view(C, E, P)
    u_c = u_c.view(C, E, P)
    score = torch.stack([_second_largest(err, use)] + [_second_largest(e_c[c], u_c[c]) for c in range(C)])  # [C + 1, P]
    best = score.argmin(0)
    pick = best - 1
    keep = best == 0
    cols = torch.arange(P)
    chosen_e = e_c[pick.clamp(min=0), :, cols].T                                                          # [E, P]
    chosen_u = u_c[pick.clamp(min=0), :, cols].T
    return torch.where(keep, err, chosen_e), torch.where(keep, use, chosen_u)


def single_edge_depths(poses: torch.Tensor, rays: torch.Tensor, cam: Camera, source: int, others: list[int],
                       targets: torch.Tensor, fallback: torch.Tensor, min_disp: float = 1e-6) -> torch.Tensor:
    """For each edge source -> j of `others`, the inverse depth [E, P] of source's grid pixels (rays [P, 3]) that
    puts them where that edge's flow does (targets [E, P, 2], pixels), in closed form: the flow end x~ (normalised)
    = (R r + t d)_xy / (R r + t d)_z is linear in d, d (x~ t_z - t_xy) = (R r)_xy - x~ (R r)_z, solved by least
    squares over its two rows. Where the edge has no translation to speak of, `fallback` [P]; at least `min_disp`."""
    jj = torch.tensor(others, dtype=torch.long)
    T_ji = poses[jj] @ se3.inverse(poses[source]).expand(len(others), 4, 4)
    R, t = T_ji[:, :3, :3].to(rays.dtype), T_ji[:, :3, 3].to(rays.dtype)
    Rr = rays[None] @ R.transpose(1, 2)                                                  # [E, P, 3]
    x = torch.stack([(targets[..., 0] - cam.cx) / cam.fx, (targets[..., 1] - cam.cy) / cam.fy], -1).to(rays.dtype)
    a = x * t[:, None, 2:3] - t[:, None, :2]                                             # [E, P, 2]
    b = Rr[..., :2] - x * Rr[..., 2:3]
    aa = (a * a).sum(-1)
    d = torch.where(aa > 1e-12, (a * b).sum(-1) / aa.clamp(min=1e-12), fallback.to(rays.dtype).expand_as(aa))
    return d.clamp(min=min_disp)


def _second_largest(err: torch.Tensor, use: torch.Tensor) -> torch.Tensor:
    """Per pixel, the second-largest of its usable residuals err [E, P] (use [E, P]; the largest with one usable,
    inf with none) -> [P]: the statistic `dlrecon.probability.pixel.rigid_error` reads."""
    srt = torch.sort(torch.where(use, err, torch.full_like(err, -1.0)), 0).values
    count = use.sum(0)
    value = torch.where(count >= 2, srt[-2], srt[-1]) if len(srt) >= 2 else srt[-1]
    return torch.where(count > 0, value, torch.full_like(value, float("inf")))


def _metric_apply(v: torch.Tensor, metric: torch.Tensor | None) -> torch.Tensor:
    """M v per pixel for vectors v [E, P, 2] and a flow precision metric [P, 3] (Mxx, Mxy, Myy); v without one."""
    if metric is None:
        return v
    m = metric.to(v.dtype)
    return torch.stack([m[:, 0] * v[..., 0] + m[:, 1] * v[..., 1], m[:, 1] * v[..., 0] + m[:, 2] * v[..., 1]], -1)


def _residual_norm(res: torch.Tensor, metric: torch.Tensor | None) -> torch.Tensor:
    """|r| of residuals [E, P, 2], or sqrt(r^T M r) with a flow precision metric [P, 3]."""
    return res.norm(dim=-1) if metric is None else (res * _metric_apply(res, metric)).sum(-1).clamp(min=0).sqrt()


def _least_squares_residual(poses: torch.Tensor, disps: torch.Tensor, rays: torch.Tensor, cam: Camera, source: int,
                            others: list[int], targets: torch.Tensor, confidence: torch.Tensor, min_confidence: float,
                            depth_iters: int, min_disp: float, backend: str,
                            metric: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """`rigid_residual` with the depth fitted by least squares over every usable edge (its arguments)."""
    ii = torch.full((len(others),), source, dtype=torch.long)
    jj = torch.tensor(others, dtype=torch.long)
    f64 = torch.float64
    if metric is None and (backend == "cpp" or (backend == "auto" and EXTENSION.available())) and disps.dtype == f64:
        T_ji = poses[jj] @ se3.inverse(poses[ii])
        return EXTENSION.load().rigid_residual(_rt(T_ji), disps[source].contiguous(), rays.to(f64).contiguous(),
                                               targets.to(f64).contiguous(), confidence.to(f64).contiguous(),
                                               min_confidence, depth_iters, min_disp, cam.fx, cam.fy, cam.cx, cam.cy)
    d = disps.clone()
    for _ in range(depth_iters):
        rep = reproject(poses, d, rays, ii, jj, cam, jacobians="depth")
        use = (rep.valid & (confidence > min_confidence)).to(d.dtype)              # [E, P]
        r = torch.where(rep.valid[..., None], targets - rep.uv, torch.zeros_like(rep.uv))
        mj = _metric_apply(rep.Jd, metric)
        h = (use * (rep.Jd * mj).sum(-1)).sum(0)                                    # [P]
        g = (use * (mj * r).sum(-1)).sum(0)
        step = torch.where(h > 1e-12, g / h.clamp(min=1e-12), torch.zeros_like(g))
        d[source] = (d[source] + step).clamp(min=min_disp)
    rep = reproject(poses, d, rays, ii, jj, cam, jacobians=False)
    res = targets - rep.uv
    err = _residual_norm(res, metric)                                             # [E, P]
    use = rep.valid & (confidence > min_confidence) & torch.isfinite(err)
    return torch.where(use, err, torch.zeros_like(err)), use


def cauchy_cost(r: torch.Tensor, w: torch.Tensor, width: float) -> torch.Tensor:
    """sum w c^2 / 2 log(1 + |r|^2 / c^2) over residuals r [..., 2] (pixels) with weights w [...]."""
    s2 = (r * r).sum(-1)
    return (w * (0.5 * width * width) * torch.log1p(s2 / (width * width))).sum(dtype=torch.float64)


def robust_cost(poses: torch.Tensor, disps: torch.Tensor, rays: torch.Tensor, cam: Camera, ii: torch.Tensor,
                jj: torch.Tensor, targets: torch.Tensor, weights: torch.Tensor, width: float) -> float:
    """The BA's data term at a state: sum w rho(|u~ - pi(p_ij)|) over the edges (float64, behind-camera pixels 0):
    `_total_cost` without prior or gauge, by the torch twin."""
    return _total_cost(poses, disps, rays, ii, jj, cam, targets, weights, width, None, None)[0]


def cauchy_weights(r: torch.Tensor, width: float) -> torch.Tensor:
    """IRLS weights rho'(s) / s = 1 / (1 + s^2 / c^2) for residuals r [..., 2]."""
    return 1.0 / (1.0 + (r * r).sum(-1) / (width * width))


@dataclass
class Schur:
    """The per-keyframe slot layout of the pose-depth coupling E (see the module docstring)."""

    slot_pose: torch.Tensor     # [K, S] pose index of each slot (K = none)
    edge_slot: torch.Tensor     # [E] the slot of edge e in its source keyframe ii[e]

    @staticmethod
    def layout(ii: torch.Tensor, jj: torch.Tensor, K: int) -> "Schur":
        E = len(ii)
        order = torch.argsort(ii * (K + 1) + jj)
        counts = torch.bincount(ii, minlength=K)
        start = torch.cumsum(counts, 0) - counts
        rank = torch.empty(E, dtype=torch.long)
        rank[order] = torch.arange(E) - start[ii[order]]
        S = 1 + int(counts.max()) if E else 1
        slot_pose = torch.full((K, S), K, dtype=torch.long)
        slot_pose[:, 0] = torch.arange(K)
        edge_slot = rank + 1
        slot_pose[ii, edge_slot] = jj
        return Schur(slot_pose, edge_slot)


@dataclass
class DepthPrior:
    inv_depth: torch.Tensor     # [K, P] 1 / D~ (1/metres)
    mask: torch.Tensor          # [K, P] float 1 where D~ is valid
    weight: float               # lambda_D (pixels^2 per (1/m)^2)


@dataclass
class ScaleGauge:
    """Fixes the monocular scale: a stiff prior holding |t_k| of one keyframe at `norm`."""

    index: int
    norm: float
    weight: float = 1e8


@dataclass
class BAResult:
    poses: torch.Tensor
    disps: torch.Tensor
    log: list = field(default_factory=list)   # per-iteration {"iter", "cost", "rmse", "lambda", "accepted"}


def _dot2(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """sum over a last axis of length 2: [..., 2] x [..., 2] -> [...] (two products, no reduction kernel)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def _rows_dot(J: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """J^T r per pixel: [E, P, 2, 6] and [E, P, 2] -> [E, P, 6]."""
    return J[..., 0, :] * r[..., 0, None] + J[..., 1, :] * r[..., 1, None]


def flat(J: torch.Tensor) -> torch.Tensor:
    """[E, P, 2, 6] -> [E, 2P, 6]: the two coordinates of every pixel as rows of one edge's Jacobian."""
    return J.reshape(J.shape[0], -1, 6)


def _solve_spd(A: torch.Tensor, b: torch.Tensor) -> Optional[torch.Tensor]:
    """Cholesky solve of A x = b; None when A is not positive definite."""
    L, info = torch.linalg.cholesky_ex(A)
    if int(info) != 0:
        return None
    return torch.cholesky_solve(b[:, None], L)[:, 0]


def _rt(T_ji: torch.Tensor) -> torch.Tensor:
    """Edge poses [E, 4, 4] -> [E, 12] float64 rows (R row-major, t): what the C++ kernels take."""
    return torch.cat([T_ji[:, :3, :3].reshape(-1, 9), T_ji[:, :3, 3]], 1).to(torch.float64).contiguous()


def _total_cost(poses, disps, rays, ii, jj, cam, targets, weights, width, prior, gauge, native=None):
    """(robust cost, weighted RMS residual in pixels, kept) of a state. `kept` is what the next
    iteration's linearisation starts from: the projection and residuals (rep, r [E, P, 2]) with the torch
    twin, the edge poses T_ji [E, 4, 4] with the C++ kernels (`native`), which project again."""
    if native is not None:
        T_ji = poses[jj] @ se3.inverse(poses[ii])
        sums = native.cost(_rt(T_ji), disps, ii, rays, targets, weights, cam.fx, cam.fy, cam.cx, cam.cy, width,
                           torch.get_num_threads())
        cost, wr, ws = (float(x) for x in sums)
        kept = T_ji
    else:
        rep = reproject(poses, disps, rays, ii, jj, cam, jacobians=False)
        r = torch.where(rep.valid[..., None], targets - rep.uv, torch.zeros_like(rep.uv))
        w = weights * rep.valid
        cost = float(cauchy_cost(r, w, width))
        wr, ws = float((w * (r * r).sum(-1)).sum(dtype=torch.float64)), float(w.sum(dtype=torch.float64))
        kept = (rep, r)
    if prior is not None:
        cost += float(prior.weight * (prior.mask * (disps - prior.inv_depth) ** 2).sum(dtype=torch.float64))
    if gauge is not None:
        cost += float(gauge.weight * (poses[gauge.index, :3, 3].norm() - gauge.norm) ** 2)
    return cost, math.sqrt(wr / max(ws, 1e-12)), kept


def _linearize(kept, disps, rays, ii, cam, targets, weights, width, layout: "Schur", native=None):
    """The per-pixel terms of the normal equations at a state (`kept` from `_total_cost`), with W the
    IRLS (Cauchy) weights: (T_ji [E, 4, 4], H_jj = J_j^T W J_j [E, 6, 6] and v_j = J_j^T W r [E, 6] per
    edge (float64), the depth diagonal C [K, P] = sum J_d^T W J_d, its gradient g [K, P] = sum J_d^T W r,
    and the coupling E in the slots of each source keyframe, Yp [K, P, 6S]). Only J_j and J_d are built
    per pixel: J_i = -J_j Ad(T_ji) with one adjoint per edge, so J_i^T W J_d = -Ad^T J_j^T W J_d.
    From the C++ kernels (`native`) or their torch twin: the same equations."""
    K, P = disps.shape
    S = layout.slot_pose.shape[1]
    if native is not None:
        T_ji = kept
        H, v, C, g, Yp = native.linearize(_rt(T_ji), disps, ii, layout.edge_slot, S, rays, targets, weights,
                                          cam.fx, cam.fy, cam.cx, cam.cy, width, torch.get_num_threads())
        return T_ji, H, v, C, g, Yp
    rep, r = kept
    E = len(ii)
    rep = add_jacobians(rep, cam, "pair")
    w = weights * rep.valid * cauchy_weights(r, width)                                    # [E, P]
    Jj, Jd = rep.Jj, rep.Jd
    if not bool(rep.valid.all()):  # behind-camera pixels weigh 0 already; zero their Jacobians too
        Jj = torch.where(rep.valid[..., None, None], Jj, 0)
        Jd = torch.where(rep.valid[..., None], Jd, 0)
    wJj, wJd = Jj * w[..., None, None], Jd * w[..., None]
    T_ji = rep.parts[0]
    H = (flat(wJj).transpose(1, 2) @ flat(Jj)).to(torch.float64)
    v = (flat(wJj).transpose(1, 2) @ r.reshape(E, P * 2, 1))[..., 0].to(torch.float64)
    C = torch.zeros(K, P, dtype=disps.dtype).index_add_(0, ii, _dot2(wJd, Jd))
    g = torch.zeros(K, P, dtype=disps.dtype).index_add_(0, ii, _dot2(wJd, r))
    q = _rows_dot(wJj, Jd)                                                                 # [E, P, 6]
    Y = torch.zeros(K, S, P, 6, dtype=disps.dtype)
    Y[:, 0].index_add_(0, ii, q @ -se3.adjoint(T_ji).to(disps.dtype))
    Y[ii, layout.edge_slot] = q
    return T_ji, H, v, C, g, Y.permute(0, 2, 1, 3).reshape(K, P, S * 6)


def pose_system(T_ji: torch.Tensor, Hjj: torch.Tensor, vj: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor,
                K: int, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """The pose block B [K, K, 6, 6] and gradient v [K, 6] of the normal equations from the per-edge target
    blocks H_jj [E, 6, 6] and v_j [E, 6] (`_linearize`): with J_i = -J_j Ad(T_ji),
    H_ii = Ad^T H_jj Ad, H_ij = -Ad^T H_jj, v_i = -Ad^T v_j, summed into the blocks of each edge's keyframes."""
    Ad = se3.adjoint(T_ji).to(dtype)                                                       # [E, 6, 6]
    AdT = Ad.transpose(1, 2)
    Hij = -AdT @ Hjj
    B = torch.zeros(K * K, 6, 6, dtype=dtype)
    B.index_add_(0, ii * K + ii, -Hij @ Ad)
    B.index_add_(0, ii * K + jj, Hij)
    B.index_add_(0, jj * K + ii, Hij.transpose(1, 2))
    B.index_add_(0, jj * K + jj, Hjj)
    v = torch.zeros(K, 6, dtype=dtype)
    v.index_add_(0, ii, (-AdT @ vj[..., None])[..., 0])
    v.index_add_(0, jj, vj)
    return B.view(K, K, 6, 6), v


def add_depth_prior(C: torch.Tensor, g: torch.Tensor, disps: torch.Tensor,
                    prior: DepthPrior) -> tuple[torch.Tensor, torch.Tensor]:
    """The depth block C [K, P] and gradient g [K, P] with the prior lambda_D m (d - 1/D~)^2 added."""
    return C + prior.weight * prior.mask, g + prior.weight * prior.mask * (prior.inv_depth - disps)


def add_gauge(B: torch.Tensor, v: torch.Tensor, poses: torch.Tensor, gauge: ScaleGauge) -> None:
    """The scale gauge's stiff prior on |t| of one keyframe added to B [K, K, 6, 6] and v [K, 6] (in place):
    d|t| / d xi = [t^T / |t|, 0]."""
    t = poses[gauge.index, :3, 3]
    Jg = torch.cat([t / t.norm(), torch.zeros(3, dtype=t.dtype)])
    B[gauge.index, gauge.index] += gauge.weight * torch.outer(Jg, Jg)
    v[gauge.index] += gauge.weight * Jg * (gauge.norm - t.norm())


def schur_solve(B: torch.Tensor, v: torch.Tensor, C: torch.Tensor, g: torch.Tensor, Yp: torch.Tensor,
                layout: Schur, free: torch.Tensor, lam: float,
                work_dtype: torch.dtype) -> Optional[tuple[torch.Tensor, torch.Tensor]]:
    """The damped normal equations [[B, E], [E^T, C]] [xi; delta] = [v; g] solved by the Schur complement.

    B [K, K, 6, 6] and v [K, 6] (pose dtype), the diagonal depth block C [K, P] and g [K, P] and the coupling
    E in slots, Yp [K, P, 6S] (work dtype; `_linearize`); only the poses `free` [F] move. Levenberg damping:
    each diagonal times (1 + lam), plus 1e-9. Reduced system (B - E C^-1 E^T) xi = v - E C^-1 g, solved by
    Cholesky, then back-substitution delta = C^-1 (g - E^T xi). Returns (xi [K + 1, 6], the last row the
    empty slots' zero, delta [K, P]) or None when the reduced system is not positive definite or its solution
    not finite."""
    K, S = layout.slot_pose.shape
    nfree = len(free)
    dtype = B.dtype
    Bd = B.clone()
    diag = torch.diagonal(torch.diagonal(Bd, dim1=0, dim2=1), dim1=0, dim2=1)   # [K, 6] view
    diag += lam * diag + 1e-9
    Cd = C * (1 + lam) + 1e-9
    Cinv = 1.0 / Cd
    M = (Yp * Cinv[..., None]).transpose(1, 2) @ Yp                       # [K, 6S, 6S]  E C^-1 E^T
    M = M.view(K, S, 6, S, 6).permute(0, 1, 3, 2, 4)                       # [K, S, S, 6, 6]
    pair = layout.slot_pose[:, :, None] * (K + 1) + layout.slot_pose[:, None, :]
    reduced = torch.zeros((K + 1) * (K + 1), 6, 6, dtype=dtype)
    reduced.index_add_(0, pair.reshape(-1), M.reshape(-1, 6, 6).to(dtype))
    reduced = reduced.view(K + 1, K + 1, 6, 6)[:K, :K]
    rhs_c = torch.zeros(K + 1, 6, dtype=dtype)
    rhs_c.index_add_(0, layout.slot_pose.reshape(-1), ((Cinv * g)[:, None, :] @ Yp).reshape(-1, 6).to(dtype))
    Sm = (Bd - reduced)[free][:, free].permute(0, 2, 1, 3).reshape(nfree * 6, nfree * 6)
    rhs = (v - rhs_c[:K])[free].reshape(-1)
    xi = torch.zeros(K + 1, 6, dtype=dtype)
    if nfree:
        sol = _solve_spd(Sm, rhs)
        if sol is None or not torch.isfinite(sol).all():
            return None
        xi[free] = sol.view(nfree, 6)
    delta = Cinv * (g - (Yp @ xi[layout.slot_pose].reshape(K, S * 6, 1).to(work_dtype))[..., 0])   # [K, P]
    return xi, delta


@dataclass
class LMStep:
    """One Levenberg-Marquardt iteration's outcome (`lm_attempts`)."""

    accepted: bool
    gain: float                 # cost - new cost of the accepted step (0 when none was)
    lam: float                  # the damping for the next iteration
    candidate: object = None    # what `evaluate` returned beside the accepted cost

    def stalled(self, cost: float, rel_tol: float) -> bool:
        """Stop: no step was accepted, or it lowered the cost (now `cost`) by at most `rel_tol` of it."""
        return not self.accepted or self.gain <= rel_tol * max(cost, 1e-300)


def lm_attempts(cost: float, lam: float, propose, evaluate, max_attempts: int,
                finite_only: bool = False) -> LMStep:
    """The accept / reject loop of one Levenberg-Marquardt iteration at robust cost `cost` and damping `lam`.

    propose(lam) -> a step, or None when the damped system could not be solved (damping x 10, try again);
    evaluate(step) -> (new cost, candidate). A step is accepted when it does not raise the cost (and, with
    `finite_only`, the new cost is finite): damping / 3 (at least 1e-7); else damping x 4 and try again, up to
    `max_attempts` tries in all."""
    for _attempt in range(max_attempts):
        step = propose(lam)
        if step is None:
            lam *= 10
            continue
        new_cost, candidate = evaluate(step)
        if new_cost <= cost and (not finite_only or math.isfinite(new_cost)):
            return LMStep(True, cost - new_cost, max(lam / 3, 1e-7), candidate)
        lam *= 4
    return LMStep(False, 0.0, lam)


EXTENSION = Extension("dlrecon_ba", [Path(__file__).parent / "csrc" / "ba.cpp"], "bundle adjustment kernels")


def bundle_adjust(poses: torch.Tensor, disps: torch.Tensor, rays: torch.Tensor, cam: Camera,
                  ii: torch.Tensor, jj: torch.Tensor, targets: torch.Tensor, weights: torch.Tensor,
                  fixed: torch.Tensor, iters: int = 8, width: float = 0.5, prior: Optional[DepthPrior] = None,
                  gauge: Optional[ScaleGauge] = None, lam: float = 1e-4, min_disp: float = 1e-6,
                  rel_tol: float = 1e-6, max_attempts: int = 6, work_dtype: torch.dtype = torch.float32,
                  backend: str = "auto") -> BAResult:
    """Levenberg-Marquardt on poses [K, 4, 4] (world-to-camera) and inverse depths disps [K, P].

    Edges ii, jj [E] (long), flow targets [E, P, 2] (pixels) for ii's grid pixels (rays [P, 3]) in jj,
    weights [E, P] >= 0; fixed [K] bool marks poses held constant (their depths still move).
    A failed Cholesky or a step that raises the cost raises the damping and tries again (up to
    `max_attempts` times); iterations stop early when the cost falls by less than `rel_tol` (relative).
    Poses, the pose system and its solve, and every cost stay in the poses' dtype (float64); the per-pixel
    work (projections, Jacobians, the depth block, the Schur products) runs in `work_dtype`: float32 halves
    its memory traffic, float64 gives the full-precision twin (the tests compare the two).
    backend: "cpp" runs the per-pixel projection, cost and linearisation in one C++ pass per edge
    (csrc/ba.cpp), "torch" in the PyTorch twin, "auto" the C++ kernels when they build (else the twin,
    with one warning).
    """
    K, P = disps.shape
    E = len(ii)
    assert poses.shape == (K, 4, 4), f"poses: expected [{K}, 4, 4], got {tuple(poses.shape)}"
    assert rays.shape == (P, 3), f"rays: expected [{P}, 3], got {tuple(rays.shape)}"
    assert targets.shape == (E, P, 2) and weights.shape == (E, P), "targets [E, P, 2] and weights [E, P]"
    if backend not in ("auto", "cpp", "torch"):
        raise ValueError(f"backend must be auto, cpp or torch, got {backend!r}")
    native = None
    if backend == "cpp" or (backend == "auto" and EXTENSION.available()):
        native = EXTENSION.load()
    f64 = poses.dtype
    poses, disps = poses.clone(), disps.to(work_dtype, copy=True).contiguous()
    rays, targets = rays.to(work_dtype).contiguous(), targets.to(work_dtype).contiguous()
    weights, ii, jj = weights.to(work_dtype).contiguous(), ii.contiguous(), jj.contiguous()
    if prior is not None:
        prior = DepthPrior(prior.inv_depth.to(work_dtype), prior.mask.to(work_dtype), prior.weight)
    free = torch.nonzero(~fixed)[:, 0]
    layout = Schur.layout(ii, jj, K)
    log = []
    cost, rmse, kept = _total_cost(poses, disps, rays, ii, jj, cam, targets, weights, width, prior, gauge, native)
    for it in range(iters):
        # 1. linearise at the accepted state: per-pixel Jacobians and IRLS weights -> per-edge blocks
        T_ji, Hjj, vj, C, g, Yp = _linearize(kept, disps, rays, ii, cam, targets, weights, width, layout, native)
        # 2. normal equations: pose block B and gradient v from the edges, the depth prior on C and g, the gauge
        B, v = pose_system(T_ji, Hjj, vj, ii, jj, K, f64)
        if prior is not None:
            C, g = add_depth_prior(C, g, disps, prior)
        if gauge is not None:
            add_gauge(B, v, poses, gauge)

        # 3. damped Schur complement solve, 4. update and cost, 5. Levenberg-Marquardt accept / reject
        def propose(lam: float):
            return schur_solve(B, v, C, g, Yp, layout, free, lam, work_dtype)

        def evaluate(step):
            xi, delta = step
            new_poses = poses.clone()
            new_poses[free] = se3.exp(xi[free]) @ poses[free]
            new_disps = (disps + delta).clamp(min=min_disp)
            new_cost, new_rmse, new_kept = _total_cost(new_poses, new_disps, rays, ii, jj, cam, targets, weights,
                                                       width, prior, gauge, native)
            return new_cost, (new_poses, new_disps, new_cost, new_rmse, new_kept)

        step = lm_attempts(cost, lam, propose, evaluate, max_attempts, finite_only=True)
        lam = step.lam
        if step.accepted:
            poses, disps, cost, rmse, kept = step.candidate
        log.append({"iter": it, "cost": cost, "rmse": rmse, "lambda": lam, "accepted": step.accepted})
        # 6. stop when no step was accepted or the cost no longer falls
        if step.stalled(cost, rel_tol):
            break
    return BAResult(poses, disps.to(f64), log)


def _exp_single(xi: np.ndarray) -> np.ndarray:
    """se3.exp for one tangent vector [6] in numpy (the same formulas and series; a motion-only fit takes
    one per LM attempt, where torch's per-call overhead would cost more than the arithmetic)."""
    rho, phi = xi[:3], xi[3:]
    t = math.sqrt(float(phi @ phi))
    if t < se3._SMALL:
        t2 = t * t
        a, b, c = 1 - t2 / 6, 0.5 - t2 / 24, 1 / 6 - t2 / 120
    else:
        a, b, c = math.sin(t) / t, (1 - math.cos(t)) / (t * t), (t - math.sin(t)) / (t * t * t)
    W = np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])
    W2 = W @ W
    T = np.eye(4)
    T[:3, :3] += a * W + b * W2
    T[:3, 3] = (np.eye(3) + b * W + c * W2) @ rho
    return T


def _damped_solve(H: np.ndarray, b: np.ndarray, lam: float) -> Optional[np.ndarray]:
    """xi [6] from the damped system (H + diag(lam diag(H) + 1e-9)) xi = b (H [6, 6]) by Cholesky; None when
    it is not positive definite or the solution not finite."""
    A = H + np.diag(lam * np.diagonal(H) + 1e-9)
    try:
        L = np.linalg.cholesky(A)
        sol = np.linalg.solve(L.T, np.linalg.solve(L, b))
    except np.linalg.LinAlgError:
        return None
    return sol if np.isfinite(sol).all() else None


def _pose64(T: torch.Tensor | np.ndarray) -> torch.Tensor:
    """A pose as a contiguous float64 [4, 4] tensor (what the motion kernels take)."""
    if isinstance(T, torch.Tensor):
        return T.to(torch.float64).contiguous()
    return torch.from_numpy(np.ascontiguousarray(T, np.float64))


class MotionProblem:
    """Fitting one pose (world-to-camera [4, 4]) to M source keyframes' grid points seen in it.

    src_poses [M, 4, 4], src_disps [M, P], targets [M, P, 2] (where each source pixel lands in the frame),
    weights [M, P] (torch, float64). The source points are moved to world coordinates once, homogeneous
    (X, d) = T_src^-1 [r, d]; each evaluation then only transforms them by the pose. Points of weight 0
    are dropped. The arithmetic is float64, in one C++ loop per evaluation (csrc/ba.cpp; `backend` as in
    `bundle_adjust`) or in its numpy twin: a few thousand points, where torch's per-call overhead outweighed
    the work (the same equations as the dense BA's target Jacobians; tested against them).
    """

    def __init__(self, src_poses: torch.Tensor, src_disps: torch.Tensor, rays: torch.Tensor, cam: Camera,
                 targets: torch.Tensor, weights: torch.Tensor, backend: str = "auto"):
        inv = se3.inverse(src_poses)                                                     # camera-to-world
        X = rays[None] @ inv[:, :3, :3].transpose(1, 2) + inv[:, None, :3, 3] * src_disps[..., None]   # [M, P, 3]
        keep = ((weights > 0) & (src_disps > 0)).reshape(-1)
        self.X = np.ascontiguousarray(X.reshape(-1, 3)[keep].numpy(), np.float64)
        self.d = src_disps.reshape(-1)[keep].numpy().astype(np.float64)
        target = targets.reshape(-1, 2)[keep].numpy()
        self.tu, self.tv = target[:, 0].astype(np.float64), target[:, 1].astype(np.float64)
        self.w = weights.reshape(-1)[keep].numpy().astype(np.float64)
        self.cam = cam
        self.native = None
        if backend == "cpp" or (backend == "auto" and EXTENSION.available()):
            self.native = EXTENSION.load()
            self.pts = torch.from_numpy(np.ascontiguousarray(np.column_stack([self.X, self.d, self.tu, self.tv])))
            self.wt = torch.from_numpy(self.w)

    def _project(self, T: np.ndarray):
        cam = self.cam
        p = self.X @ T[:3, :3].T + np.outer(self.d, T[:3, 3])
        z = p[:, 2]
        valid = (z > 1e-6 * self.d) & (z > 0)
        iz = 1.0 / np.where(valid, z, 1.0)
        X, Y = p[:, 0] * iz, p[:, 1] * iz
        ru, rv = self.tu - (cam.fx * X + cam.cx), self.tv - (cam.fy * Y + cam.cy)
        valid &= np.isfinite(ru) & np.isfinite(rv)
        if not valid.all():
            ru, rv = np.where(valid, ru, 0.0), np.where(valid, rv, 0.0)
        return ru, rv, valid, X, Y, iz

    def cost(self, T: torch.Tensor | np.ndarray, width: float) -> tuple[float, float]:
        """(robust Cauchy cost, weighted RMS residual in pixels) of pose T."""
        if self.native is not None:
            cam = self.cam
            cost, wr, ws = self.native.motion_cost(self.pts, self.wt, _pose64(T), cam.fx, cam.fy, cam.cx, cam.cy,
                                                   width).tolist()
            return cost, math.sqrt(wr / max(ws, 1e-12))
        ru, rv, valid, _, _, _ = self._project(np.asarray(T, np.float64))
        w = self.w * valid
        s2 = ru * ru + rv * rv
        cost = (0.5 * width * width) * float(w @ np.log1p(s2 / (width * width)))
        rmse = math.sqrt(float(w @ s2) / max(float(w.sum()), 1e-12))
        return cost, rmse

    def normal_equations(self, T: torch.Tensor | np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
        """Gauss-Newton H [6, 6] and b [6] for a left update exp(xi) T, with IRLS (Cauchy) weights."""
        fx, fy = self.cam.fx, self.cam.fy
        if self.native is not None:
            H, b = self.native.motion_normal(self.pts, self.wt, _pose64(T), fx, fy, self.cam.cx, self.cam.cy, width)
            return H.numpy(), b.numpy()
        ru, rv, valid, X, Y, iz = self._project(np.asarray(T, np.float64))
        w = self.w * valid / (1.0 + (ru * ru + rv * rv) / (width * width))
        diz, XY = self.d * iz, X * Y
        N = len(w)
        Ju, Jv = np.empty((N, 6)), np.empty((N, 6))
        Ju[:, 0], Ju[:, 1], Ju[:, 2] = fx * diz, 0.0, -fx * diz * X
        Ju[:, 3], Ju[:, 4], Ju[:, 5] = -fx * XY, fx * (1 + X * X), -fx * Y
        Jv[:, 0], Jv[:, 1], Jv[:, 2] = 0.0, fy * diz, -fy * diz * Y
        Jv[:, 3], Jv[:, 4], Jv[:, 5] = -fy * (1 + Y * Y), fy * XY, fy * X
        wJu, wJv = Ju * w[:, None], Jv * w[:, None]
        return wJu.T @ Ju + wJv.T @ Jv, wJu.T @ ru + wJv.T @ rv

    def fit(self, init: torch.Tensor, iters: int = 10, width: float = 0.5, lam: float = 1e-4,
            rel_tol: float = 1e-6, max_attempts: int = 6) -> tuple[torch.Tensor, float]:
        """Levenberg-Marquardt from `init`; returns (pose, weighted RMS residual in pixels). Only steps that
        lower the robust cost are taken, so the result is never worse than the start."""
        T = init.numpy().astype(np.float64)
        cost, rmse = self.cost(T, width)
        for _ in range(iters):
            # 1. linearise: the Gauss-Newton system of the pose at T
            H, b = self.normal_equations(T, width)

            # 2. damped solve, 3. update and cost, 4. Levenberg-Marquardt accept / reject (as `bundle_adjust`)
            def evaluate(xi: np.ndarray):
                cand = _exp_single(xi) @ T
                new_cost, new_rmse = self.cost(cand, width)
                return new_cost, (cand, new_cost, new_rmse)

            step = lm_attempts(cost, lam, lambda damping: _damped_solve(H, b, damping), evaluate, max_attempts)
            lam = step.lam
            if step.accepted:
                T, cost, rmse = step.candidate
            if step.stalled(cost, rel_tol):
                break
        return torch.from_numpy(T).to(init.dtype), rmse


def motion_only(src_poses: torch.Tensor, src_disps: torch.Tensor, rays: torch.Tensor, cam: Camera,
                targets: torch.Tensor, weights: torch.Tensor, init: torch.Tensor, iters: int = 10,
                width: float = 0.5, lam: float = 1e-4, rel_tol: float = 1e-6,
                max_attempts: int = 6) -> tuple[torch.Tensor, float]:
    """One pose (world-to-camera [4, 4]) from M source keyframes' grid points seen in it (`MotionProblem`).

    src_poses [M, 4, 4], src_disps [M, P], targets [M, P, 2] (where each source pixel lands in the
    frame), weights [M, P]. Returns (pose, weighted RMS residual in pixels).
    """
    problem = MotionProblem(src_poses, src_disps, rays, cam, targets, weights)
    return problem.fit(init, iters, width, lam, rel_tol, max_attempts)


def motion_cost(src_poses: torch.Tensor, src_disps: torch.Tensor, rays: torch.Tensor, cam: Camera,
                targets: torch.Tensor, weights: torch.Tensor, pose: torch.Tensor, width: float) -> float:
    """The robust (Cauchy, width c pixels) cost of M source keyframes' grid points (poses [M, 4, 4], inverse
    depths [M, P]) landing at targets [M, P, 2] with weights [M, P] in a frame of world-to-camera pose [4, 4]."""
    return MotionProblem(src_poses, src_disps, rays, cam, targets, weights).cost(pose, width)[0]

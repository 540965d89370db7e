"""Rolling shutter in the tracker, first order: the observations are corrected, the BA stays global-shutter.

A rolling-shutter sensor reads its rows one after the other, top row first, over `readout` of the frame
interval. Row v of a frame is then seen at s(v) = readout x (v / H - 0.5) frames after the middle row, which is
the frame's own instant (the pose the tracker solves for and the ground truth gives). With the camera moving
at a constant twist xi_k per frame around keyframe k (world-to-camera, left: T(s) = exp(s xi_k) T_k), a
source pixel u of keyframe i (row v_i, inverse depth d) seen at u~ in j (row v~) is predicted at

    pi_RS = pi(exp(s(v~) xi_j) T_j T_i^-1 exp(-s(v_i) xi_i) [r, d])       (first order in s xi)

instead of the global-shutter pi_GS = pi(T_j T_i^-1 [r, d]). The BA's kernels model pi_GS only, so each pass
gives them the targets u~ - (pi_RS - pi_GS) at the current state, then the state moves and the correction is
computed again (`rs_delta`). The twists come from the keyframes' own poses (`keyframe_twists`): the slope at
the keyframe's instant of the quadratic through it and its two neighbours (uneven gaps weighted as they should be;
a chord over the neighbours is not that slope when the speed changes and the gaps differ). Readout 0 is the plain
global shutter, and the callers skip everything here.
"""

from __future__ import annotations

import torch

from dlrecon.geometry import se3
from dlrecon.tracking.ba import Camera


def row_time(v: torch.Tensor, readout: float, height: int) -> torch.Tensor:
    """When row v (pixels, any shape) is read, in frames after the middle row: readout x (v / H - 0.5)."""
    return readout * (v / height - 0.5)


def keyframe_twists(poses: torch.Tensor, frames: list[int]) -> torch.Tensor:
    """Twist per frame [K, 6] of each keyframe (world-to-camera poses [K, 4, 4] at frame indices `frames`): the
    slope at f_k of the quadratic (in the log of the relative motions) through keyframes k - 1, k, k + 1,

        xi_k = h_a / (h_b (h_a + h_b)) log(T_b T_k^-1) + h_b / (h_a (h_a + h_b)) log(T_k T_a^-1),

    h_a = f_k - f_a, h_b = f_b - f_k; at either end the one-sided slope of the same quadratic through the three
    nearest keyframes, and the plain difference with only two keyframes; zeros for one. Equal gaps give the
    central difference. The chord log(T_b T_a^-1) / (f_b - f_a) is not the slope at f_k when the gaps differ
    and the speed changes (a slow stretch keyframed 7 frames apart beside a fast one keyframed 2 apart): its
    too-fast twist overstates the shutter and bent the readout estimate to half the truth (docs/BENCH_TRACK.md)."""
    K = len(frames)
    out = torch.zeros(K, 6, dtype=poses.dtype)
    if K < 2:
        return out
    f = torch.tensor(frames, dtype=poses.dtype)
    h = (f[1:] - f[:-1]).clamp(min=1.0)                                               # [K-1] gaps
    slope = se3.log(poses[1:] @ se3.inverse(poses[:-1])) / h[:, None]                  # [K-1] per gap
    if K == 2:
        return slope.expand(2, 6).clone()
    ha, hb = h[:-1, None], h[1:, None]                                                 # around keyframes 1..K-2
    out[1:-1] = (ha * slope[1:] + hb * slope[:-1]) / (ha + hb)
    curv0 = (slope[1] - slope[0]) / (h[0] + h[1])                                      # half the second derivative
    curv1 = (slope[-1] - slope[-2]) / (h[-2] + h[-1])
    out[0] = slope[0] - h[0] * curv0
    out[-1] = slope[-1] + h[-1] * curv1
    return out


def _twist_act(xi: torch.Tensor, s: torch.Tensor, p: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """First-order exp(s xi) on homogeneous points (p [.., P, 3], weight w [.., P]): p + s (rho w + phi x p).
    xi [.., 6] per edge, s [.., P] per point."""
    rho, phi = xi[..., None, :3], xi[..., None, 3:]
    return p + s[..., None] * (rho * w[..., None] + torch.cross(phi.expand_as(p), p, dim=-1))


def _project(p: torch.Tensor, cam: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    z = p[..., 2]
    valid = z > 1e-9
    iz = 1.0 / torch.where(valid, z, torch.ones_like(z))
    uv = torch.stack([cam.fx * p[..., 0] * iz + cam.cx, cam.fy * p[..., 1] * iz + cam.cy], -1)
    return uv, valid


def rs_delta(T_src: torch.Tensor, T_dst: torch.Tensor, xi_src: torch.Tensor, xi_dst: torch.Tensor,
             disps: torch.Tensor, rays: torch.Tensor, targets: torch.Tensor, cam: Camera, readout: float,
             height: int) -> torch.Tensor:
    """pi_RS - pi_GS [E, P, 2] (pixels) per edge: source poses T_src [E, 4, 4] (world-to-camera) and twists
    xi_src [E, 6], target poses T_dst and twists xi_dst, the source's inverse depths disps [E, P] on its grid
    rays [P, 3], and the flow targets [E, P, 2] (their rows give the target's read-out time). 0 where either
    projection is behind the camera or not finite. The BA then fits targets - delta with its global-shutter model."""
    dt = disps.dtype
    T_ji = (T_dst @ se3.inverse(T_src)).to(dt)
    R, t = T_ji[:, :3, :3], T_ji[:, :3, 3]
    r = rays.to(dt)[None].expand(len(T_ji), -1, -1)                                  # [E, P, 3]
    v_src = cam.fy * r[..., 1] + cam.cy                                               # rows of the grid pixels
    s_i = row_time(v_src, readout, height)                                           # [E, P]
    s_j = row_time(targets[..., 1].to(dt), readout, height)                          # [E, P]
    gs = r @ R.transpose(1, 2) + t[:, None] * disps[..., None]
    a = _twist_act(xi_src.to(dt), -s_i, r, disps)                                    # the ray at its row's instant
    b = a @ R.transpose(1, 2) + t[:, None] * disps[..., None]
    rs = _twist_act(xi_dst.to(dt), s_j, b, disps)
    uv_gs, ok_gs = _project(gs, cam)
    uv_rs, ok_rs = _project(rs, cam)
    delta = uv_rs - uv_gs
    ok = ok_gs & ok_rs & torch.isfinite(delta).all(-1) & (disps > 0)
    return torch.where(ok[..., None], delta, torch.zeros_like(delta))


def parabola_vertex(costs: dict[float, float], best: float) -> float:
    """The minimum of the parabola through the candidate `best` of `costs` (value -> cost) and its neighbours on
    either side, kept between them; `best` itself at either end of the candidates or where the three do not
    bend upwards."""
    xs = sorted(costs)
    i = xs.index(best)
    if i == 0 or i == len(xs) - 1:
        return float(best)
    a, b, c = xs[i - 1], xs[i], xs[i + 1]
    fa, fb, fc = costs[a], costs[b], costs[c]
    den = (b - a) * (fb - fc) - (b - c) * (fb - fa)
    if not den < 0 and not den > 0:
        return float(best)
    x = b - 0.5 * ((b - a) ** 2 * (fb - fc) - (b - c) ** 2 * (fb - fa)) / den
    return float(min(max(x, a), c))


def choose_readout(costs: dict[float, float], min_gain: float) -> tuple[float, float]:
    """(candidate, readout) from the summed robust costs per candidate readout: the lowest cost's candidate, or 0
    where that is less than `min_gain` (relative) below readout 0's (a gain this small is noise: kitti_seq2, a
    global shutter, "found" 0.15-0.25 for 0.1-0.16 % of cost); the readout is the candidate refined between its
    neighbours by `parabola_vertex` (0 stays 0)."""
    best = min(costs, key=lambda c: (costs[c], c))
    if 0.0 in costs and costs[best] > (1.0 - min_gain) * costs[0.0]:
        best = 0.0
    return float(best), (parabola_vertex(costs, best) if best > 0 else 0.0)

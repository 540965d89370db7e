"""Rolling shutter in the tracker, first order: the observations are corrected, the BA stays global-shutter.

A rolling-shutter sensor reads its rows one after the other, top row first, over `readout` of the frame
interval. Row v of a frame is then seen at s(v) = readout x (v / H - 0.5) frames after the middle row, which is
the frame's own instant (the pose the tracker solves for and the ground truth gives). With the camera moving
at a constant twist xi_k per frame around keyframe k (world-to-camera, left: T(s) = exp(s xi_k) T_k), a
source pixel u of keyframe i (row v_i, inverse depth d) seen at u~ in j (row v~) is predicted at

    pi_RS = pi(exp(s(v~) xi_j) T_j T_i^-1 exp(-s(v_i) xi_i) [r, d])       (first order in s xi)

instead of the global-shutter pi_GS = pi(T_j T_i^-1 [r, d]). The BA's kernels model pi_GS only, so each pass
gives them the targets u~ - (pi_RS - pi_GS) at the current state, then the state moves and the correction is
computed again (`rs_delta`). The twists come from the keyframes' own poses (`keyframe_twists`): the central
difference of the neighbouring keyframes, one-sided at the ends. Readout 0 is the plain global shutter, and the
callers skip everything here.
"""

from __future__ import annotations

import torch

from dlrecon.geometry import se3
from dlrecon.tracking.ba import Camera


def row_time(v: torch.Tensor, readout: float, height: int) -> torch.Tensor:
    """When row v (pixels, any shape) is read, in frames after the middle row: readout x (v / H - 0.5)."""
    return readout * (v / height - 0.5)


def keyframe_twists(poses: torch.Tensor, frames: list[int]) -> torch.Tensor:
    """Twist per frame [K, 6] of each keyframe (world-to-camera poses [K, 4, 4] at frame indices `frames`):
    log(T_b T_a^-1) / (f_b - f_a) over its neighbours a = k - 1, b = k + 1 (k itself at either end); zeros for a
    single keyframe."""
    K = len(frames)
    out = torch.zeros(K, 6, dtype=poses.dtype)
    if K < 2:
        return out
    idx = torch.arange(K)
    a, b = (idx - 1).clamp(min=0), (idx + 1).clamp(max=K - 1)
    f = torch.tensor(frames, dtype=poses.dtype)
    return se3.log(poses[b] @ se3.inverse(poses[a])) / (f[b] - f[a]).clamp(min=1.0)[:, None]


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

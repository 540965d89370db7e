"""SE(3) on torch tensors: exp, log, adjoint, composition, inverse, action on points.

A pose is a 4x4 matrix `[..., 4, 4]`; a tangent vector is `xi = (rho, phi)` `[..., 6]`,
translation part first (same units as the translation), rotation part in radians.
`exp(xi)` is the group element whose logarithm is xi, so a left update reads
`T <- exp(delta) @ T`. Works in any float dtype; the bundle adjustment uses float64.
"""

from __future__ import annotations

import torch

_SMALL = 1e-3  # rad: below this angle Taylor series replace the sin / cos quotients (which cancel badly)


def hat(w: torch.Tensor) -> torch.Tensor:
    """[..., 3] -> skew matrices [..., 3, 3] with hat(w) @ x = w x x."""
    assert w.shape[-1] == 3, f"w: expected [..., 3], got {tuple(w.shape)}"
    z = torch.zeros_like(w[..., 0])
    x, y, c = w[..., 0], w[..., 1], w[..., 2]
    return torch.stack([z, -c, y, c, z, -x, -y, x, z], -1).reshape(*w.shape[:-1], 3, 3)


def _coefficients(theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A = sin t / t, B = (1 - cos t) / t^2, C = (t - sin t) / t^3, with series near 0."""
    small = theta < _SMALL
    t = torch.where(small, torch.ones_like(theta), theta)
    t2 = theta * theta
    a = torch.where(small, 1 - t2 / 6, torch.sin(t) / t)
    b = torch.where(small, 0.5 - t2 / 24, (1 - torch.cos(t)) / (t * t))
    c = torch.where(small, 1 / 6 - t2 / 120, (t - torch.sin(t)) / (t * t * t))
    return a, b, c


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [..., 3, 3] -> rotation vectors [..., 3], angle in [0, pi]."""
    cos = ((R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1) / 2).clamp(-1.0, 1.0)
    vee = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    # atan2 keeps full precision at small angles, where acos(cos) loses half the digits
    theta = torch.atan2(vee.norm(dim=-1) / 2, cos)
    sin = torch.sin(theta)
    small = theta < _SMALL
    scale = torch.where(small, 0.5 + theta * theta / 12, theta / (2 * torch.where(small, torch.ones_like(sin), sin)))
    phi = scale[..., None] * vee
    # Near pi the antisymmetric part vanishes: read the axis from the symmetric part instead.
    near_pi = theta > torch.pi - 1e-3
    if bool(near_pi.any()):
        S = (R[near_pi] + R[near_pi].transpose(-1, -2)) / 2
        eye = torch.eye(3, dtype=R.dtype, device=R.device)
        B = (S - cos[near_pi][..., None, None] * eye) / (1 - cos[near_pi])[..., None, None]  # = axis axis^T
        col = torch.diagonal(B, dim1=-2, dim2=-1).argmax(-1)
        axis = B[torch.arange(len(col)), :, col]
        axis = axis / axis.norm(dim=-1, keepdim=True)
        sign = torch.sign((axis * vee[near_pi]).sum(-1))
        sign = torch.where(sign == 0, torch.ones_like(sign), sign)
        phi = phi.clone()
        phi[near_pi] = axis * (sign * theta[near_pi])[..., None]
    return phi


def exp(xi: torch.Tensor) -> torch.Tensor:
    """Tangent vectors [..., 6] = (rho, phi) -> poses [..., 4, 4]."""
    assert xi.shape[-1] == 6, f"xi: expected [..., 6], got {tuple(xi.shape)}"
    rho, phi = xi[..., :3], xi[..., 3:]
    theta = phi.norm(dim=-1)
    a, b, c = _coefficients(theta)
    W = hat(phi)
    W2 = W @ W
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand(W.shape)
    R = eye + a[..., None, None] * W + b[..., None, None] * W2
    V = eye + b[..., None, None] * W + c[..., None, None] * W2
    T = torch.zeros(*xi.shape[:-1], 4, 4, dtype=xi.dtype, device=xi.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = (V @ rho[..., None])[..., 0]
    T[..., 3, 3] = 1
    return T


def log(T: torch.Tensor) -> torch.Tensor:
    """Poses [..., 4, 4] -> tangent vectors [..., 6] = (rho, phi)."""
    assert T.shape[-2:] == (4, 4), f"T: expected [..., 4, 4], got {tuple(T.shape)}"
    phi = so3_log(T[..., :3, :3])
    theta = phi.norm(dim=-1)
    a, b, _ = _coefficients(theta)
    small = theta < _SMALL
    safe = torch.where(small, torch.ones_like(theta), theta)
    # V^-1 = I - W/2 + (1 - A / (2B)) / theta^2 W^2
    k = torch.where(small, 1 / 12 + theta * theta / 720, (1 - a / (2 * b)) / (safe * safe))
    W = hat(phi)
    eye = torch.eye(3, dtype=T.dtype, device=T.device).expand(W.shape)
    V_inv = eye - 0.5 * W + k[..., None, None] * (W @ W)
    rho = (V_inv @ T[..., :3, 3:4])[..., 0]
    return torch.cat([rho, phi], -1)


def inverse(T: torch.Tensor) -> torch.Tensor:
    """Inverse poses [..., 4, 4] (R^T, -R^T t)."""
    R, t = T[..., :3, :3], T[..., :3, 3:4]
    out = torch.zeros_like(T)
    out[..., :3, :3] = R.transpose(-1, -2)
    out[..., :3, 3:4] = -R.transpose(-1, -2) @ t
    out[..., 3, 3] = 1
    return out


def compose(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """The product A @ B [..., 4, 4]: apply B first, then A."""
    return A @ B


def act(T: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """Apply poses [..., 4, 4] to points [..., N, 3] -> [..., N, 3]."""
    return X @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def adjoint(T: torch.Tensor) -> torch.Tensor:
    """Adjoint matrices [..., 6, 6] with T exp(xi) T^-1 = exp(adjoint(T) xi), for xi = (rho, phi)."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = torch.zeros(*T.shape[:-2], 6, 6, dtype=T.dtype, device=T.device)
    out[..., :3, :3] = R
    out[..., :3, 3:] = hat(t) @ R
    out[..., 3:, 3:] = R
    return out

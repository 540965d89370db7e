"""EWA projection of 3D Gaussians to screen-space 2D Gaussians, in vectorised torch.

Autograd differentiates it (also with respect to the camera's viewmat). It is the
readable twin of the C++ projection (csrc/projection.cpp, used by the "cpp" backend,
with a hand-written backward); tests hold the two equal in float32 and float64.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .camera import Camera

# Screen-space low-pass filter added to the 2D covariance (pixels^2), as in 3DGS.
LOW_PASS = 0.3
# Smallest alpha that counts as a contribution (3DGS).
ALPHA_MIN = 1.0 / 255.0


@dataclass
class Projected:
    """Screen-space Gaussians, one row per input Gaussian."""

    means2d: Tensor  # [N, 2] pixels
    conics: Tensor  # [N, 3] inverse 2D covariance (a, b, c): power = -(a dx^2 + c dy^2)/2 - b dx dy
    depths: Tensor  # [N] camera z (metres)
    opacities: Tensor  # [N] in [0, 1]; 0 for Gaussians not in front of the near plane
    radii: Tensor  # [N] int64, 3-sigma radius in pixels, 0 where not drawn


def quat_to_rotmat(quats: Tensor) -> Tensor:  # [N, 4] (w, x, y, z) -> [N, 3, 3]
    """Rotation matrices of (not necessarily unit) quaternions, normalised here."""
    w, x, y, z = torch.nn.functional.normalize(quats, dim=-1).unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(-1, 3, 3)


def project_gaussians(
    means: Tensor,  # [N, 3] world
    log_scales: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4] (w, x, y, z)
    opacity_logits: Tensor,  # [N]
    cam: Camera,
) -> Projected:
    """Project 3D Gaussians with the local affine (EWA) approximation of the pinhole."""
    viewmat = cam.viewmat.to(means)
    p = means @ viewmat[:3, :3].T + viewmat[:3, 3]  # [N, 3] camera frame
    z = p[:, 2]
    valid = z > cam.near
    z_safe = torch.where(valid, z, torch.ones_like(z))  # keeps gradients finite behind the camera

    # Clamp the Jacobian's ray direction to 1.3x the field of view (3DGS): far-off-screen
    # Gaussians would otherwise get huge, badly approximated footprints.
    tan_x, tan_y = 0.5 * cam.width / cam.fx, 0.5 * cam.height / cam.fy
    ux = torch.clamp(p[:, 0] / z_safe, -(cam.cx / cam.fx + 0.3 * tan_x), (cam.width - cam.cx) / cam.fx + 0.3 * tan_x)
    uy = torch.clamp(p[:, 1] / z_safe, -(cam.cy / cam.fy + 0.3 * tan_y), (cam.height - cam.cy) / cam.fy + 0.3 * tan_y)
    zero = torch.zeros_like(z)
    jac = torch.stack(
        [cam.fx / z_safe, zero, -cam.fx * ux / z_safe, zero, cam.fy / z_safe, -cam.fy * uy / z_safe], dim=-1
    ).reshape(-1, 2, 3)  # [N, 2, 3]

    # cov2d = M M^T with M = J W R S [N, 2, 3]: one small batched product instead of four.
    m = (jac @ viewmat[:3, :3]) @ quat_to_rotmat(quats) * torch.exp(log_scales)[:, None, :]
    a = (m[:, 0] * m[:, 0]).sum(-1) + LOW_PASS
    b = (m[:, 0] * m[:, 1]).sum(-1)
    c = (m[:, 1] * m[:, 1]).sum(-1) + LOW_PASS
    det = a * c - b * b
    conics = torch.stack([c / det, -b / det, a / det], dim=-1)

    x = p[:, 0] / z_safe
    y = p[:, 1] / z_safe
    means2d = torch.stack([cam.fx * x + cam.cx, cam.fy * y + cam.cy], dim=-1)
    opacities = torch.where(valid, torch.sigmoid(opacity_logits), torch.zeros_like(z))
    with torch.no_grad():
        mid = 0.5 * (a + c)
        lam = mid + torch.sqrt(torch.clamp(mid * mid - det, min=0.1))
        radii = torch.where(valid, torch.ceil(3.0 * torch.sqrt(lam)), torch.zeros_like(lam)).long()
    return Projected(means2d=means2d, conics=conics, depths=z, opacities=opacities, radii=radii)


def alpha_bboxes(
    means2d: Tensor,  # [N, 2]
    conics: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
) -> Tensor:  # [N, 4] float (x_min, x_max, y_min, y_max) in image coordinates
    """Bounding boxes of the ellipses where alpha >= 1/255; empty (min > max) when opacity < 1/255."""
    a, b, c = conics.detach().unbind(-1)
    det = a * c - b * b
    r2 = 2.0 * torch.log(torch.clamp(opacities.detach() / ALPHA_MIN, min=1e-30))
    ok = (r2 > 0) & (det > 0)
    r2 = torch.clamp(r2, min=0.0)
    ex = torch.sqrt(r2 * c / det) * 1.001 + 1e-3
    ey = torch.sqrt(r2 * a / det) * 1.001 + 1e-3
    m = means2d.detach()
    box = torch.stack([m[:, 0] - ex, m[:, 0] + ex, m[:, 1] - ey, m[:, 1] + ey], dim=-1)
    empty = torch.tensor([1.0, -1.0, 1.0, -1.0], dtype=box.dtype) * 1e30
    return torch.where(ok[:, None], box, empty)

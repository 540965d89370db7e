"""The mapping loss of DL-SLAM (SPEC.md, stage map):

    (1 - P) (lambda_c L_color + (1 - lambda_c) L_depth) + lambda_reg L_iso
    L_color = (1 - lambda_ssim) |C^ - C|_1 + lambda_ssim (1 - SSIM(C^, C))
    L_depth = |D^ - D~|_1,   L_iso = mean_i |s_i - mean(s_i)|_1

The photometric and depth terms are per-pixel maps, weighted by (1 - P) and
averaged over the image; the depth term counts only pixels with a measurement.

`mapping_loss` runs the C++ kernel (csrc/loss.cpp: value and gradient in one pass; at 160x120
2.4-3.3 ms against 15-23 ms through autograd and the blur matrices) when it is built and the
inputs are CPU tensors; `mapping_loss_torch` is its twin, the definition of the maths.
"""

from __future__ import annotations

import torch
from torch import Tensor

from . import backend as _backend

SSIM_WINDOW = 11  # Gaussian window of the usual SSIM (Wang et al. 2004)
SSIM_SIGMA = 1.5
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def _blur_matrix(n: int, dtype: torch.dtype) -> Tensor:  # [n, n]
    """The 1D Gaussian window as a banded matrix, replicate borders folded in: blur(x) = B @ x."""
    x = torch.arange(SSIM_WINDOW, dtype=torch.float64) - (SSIM_WINDOW - 1) / 2
    g = torch.exp(-(x**2) / (2 * SSIM_SIGMA**2))
    g = g / g.sum()
    rows = torch.arange(n)[:, None].expand(n, SSIM_WINDOW)
    cols = (rows + torch.arange(SSIM_WINDOW)[None] - SSIM_WINDOW // 2).clamp(0, n - 1)
    b = torch.zeros((n, n), dtype=torch.float64)
    b.index_put_((rows.reshape(-1), cols.reshape(-1)), g.repeat(n), accumulate=True)
    return b.to(dtype)


_BLUR_CACHE: dict[tuple, Tensor] = {}


def _blur(n: int, dtype: torch.dtype) -> Tensor:
    key = (n, dtype)
    if key not in _BLUR_CACHE:
        _BLUR_CACHE[key] = _blur_matrix(n, dtype)
    return _BLUR_CACHE[key]


def ssim_map(a: Tensor, b: Tensor) -> Tensor:  # [H, W, 3], [H, W, 3] in [0, 1] -> [H, W]
    """Per-pixel SSIM averaged over the channels (separable Gaussian window as two matrix products,
    replicate borders)."""
    if a.shape != b.shape or a.dim() != 3:
        raise ValueError(f"ssim_map needs two [H, W, C] images, got {list(a.shape)} and {list(b.shape)}")
    h, w, c = a.shape
    by, bx = _blur(h, a.dtype), _blur(w, a.dtype)
    x = torch.stack([a, b, a * a, b * b, a * b]).permute(0, 3, 1, 2)  # [5, C, H, W]
    x = by @ x @ bx.T
    mu_a, mu_b, e_aa, e_bb, e_ab = x
    var_a, var_b, cov = e_aa - mu_a**2, e_bb - mu_b**2, e_ab - mu_a * mu_b
    s = ((2 * mu_a * mu_b + SSIM_C1) * (2 * cov + SSIM_C2)) / ((mu_a**2 + mu_b**2 + SSIM_C1) * (var_a + var_b + SSIM_C2))
    return s.mean(0)


def iso_loss(log_scales: Tensor) -> Tensor:  # [N, 3] -> scalar
    """L_iso: mean over Gaussians of |s_i - mean(s_i)|_1 (scales in metres; MonoGS's isotropy term)."""
    if log_scales.shape[0] == 0:
        return log_scales.sum()
    s = torch.exp(log_scales)
    return (s - s.mean(dim=1, keepdim=True)).abs().sum(dim=1).mean()


def mapping_loss(
    color: Tensor,  # [H, W, 3] rendered
    depth: Tensor,  # [H, W] rendered (sum d_i a_i T_i)
    target_color: Tensor,  # [H, W, 3]
    target_depth: Tensor | None,  # [H, W], 0 = no measurement; None = no depth term
    weight: Tensor,  # [H, W] the (1 - P) weight (ones for the ablation)
    lambda_c: float,
    lambda_ssim: float,
    backend: str = "auto",  # "cpp", "torch", or "auto": cpp for CPU tensors when it builds
) -> Tensor:
    """The image part of the loss (everything but lambda_reg L_iso), a scalar; differentiable in
    color and depth (the targets and the weight are data)."""
    if backend not in ("auto", "cpp", "torch"):
        raise ValueError(f"unknown loss backend {backend!r}")
    tensors = [t for t in (color, depth, target_color, target_depth, weight) if t is not None]
    data_grad = any(t.requires_grad for t in tensors[2:])
    usable = all(t.device.type == "cpu" and t.dtype == color.dtype for t in tensors) and color.dtype in (
        torch.float32, torch.float64) and not data_grad
    if backend == "cpp" and not usable:
        raise ValueError("the C++ loss needs CPU tensors of one float dtype and no gradient for targets or weight")
    if backend == "torch" or not usable or (backend == "auto" and not _backend.cpp_available()):
        return mapping_loss_torch(color, depth, target_color, target_depth, weight, lambda_c, lambda_ssim)
    return _MappingLossCpp.apply(color, depth, target_color, target_depth, weight, float(lambda_c), float(lambda_ssim))


class _MappingLossCpp(torch.autograd.Function):
    """csrc/loss.cpp: the loss and its gradient in one call; backward scales the stored gradient."""

    @staticmethod
    def forward(ctx, color, depth, target_color, target_depth, weight, lambda_c, lambda_ssim):
        ext = _backend.load_extension()
        empty = color.new_zeros(0)
        need = ctx.needs_input_grad[0] or ctx.needs_input_grad[1]
        loss, g_color, g_depth = ext.mapping_loss(
            color.contiguous(), depth.contiguous(), target_color.contiguous(),
            empty if target_depth is None else target_depth.contiguous(), weight.contiguous(),
            lambda_c, lambda_ssim, need, torch.get_num_threads(),
        )
        ctx.save_for_backward(g_color, g_depth)
        return loss

    @staticmethod
    def backward(ctx, grad):
        g_color, g_depth = ctx.saved_tensors
        return grad * g_color, grad * g_depth, None, None, None, None, None


def mapping_loss_torch(color: Tensor, depth: Tensor, target_color: Tensor, target_depth: Tensor | None,
                       weight: Tensor, lambda_c: float, lambda_ssim: float) -> Tensor:
    """`mapping_loss` with autograd (same arguments and shapes): the twin of the C++ kernel."""
    l1 = (color - target_color).abs().mean(dim=2)
    l_color = (1 - lambda_ssim) * l1 + lambda_ssim * (1 - ssim_map(color, target_color))
    if target_depth is None:
        return (weight * l_color).mean()
    valid = (target_depth > 0).to(depth.dtype)
    l_depth = (depth - target_depth).abs() * valid
    return (weight * (lambda_c * l_color + (1 - lambda_c) * l_depth)).mean()

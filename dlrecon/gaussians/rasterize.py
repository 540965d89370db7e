"""Differentiable rasterization of 3D Gaussians: the public entry point.

`rasterize` projects the 3D Gaussians to screen-space 2D Gaussians (EWA) and blends
them front to back, with one of three backends chosen at call time:
  "cpp"    C++/OpenMP kernels with hand-written backwards: the projection (csrc/projection.cpp,
           gradients for means, log-scales, quaternions, opacity logits and viewmat) and the
           tile rasterizer (csrc/rasterize.cpp); one autograd node each, so `out.means2d`
           is the projection's output and its .grad is dL/dmeans2d after backward,
  "torch"  the PyTorch twins (projection.project_gaussians with autograd, reference.py),
           slow, the definition of the maths,
  "gsplat" gsplat's CUDA rasterizer, for CUDA tensors when gsplat is installed,
  "auto"   gsplat for CUDA tensors when importable, else cpp, else torch (with one warning).

Depth, accumulated alpha and the extra channels are blended as extra feature
channels (depth d_i, a constant 1, extras), so one kernel gives all of them.
`light=True` renders colour and depth only (no alpha channel, top index or contributor
count): what the optimiser reads, about a fifth less work in the kernels; colour, depth,
their gradients and `visible` are the same bits as the full render's.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from . import backend as _backend
from .camera import Camera
from .projection import Projected, project_gaussians
from .reference import rasterize_2d_reference


@dataclass
class RasterOutput:
    """What `rasterize` returns. Images are [H, W, ...]; per-Gaussian tensors are [N]."""

    color: Tensor  # [H, W, 3] blended colour over the background
    depth: Tensor  # [H, W] sum_i d_i a_i T_i (camera z, not normalised by alpha)
    alpha: Tensor | None  # [H, W] sum_i a_i T_i (None with light)
    extras: Tensor | None  # [H, W, C] blended extra channels (no background)
    label: Tensor | None  # [H, W] int64 label with the largest summed a_i T_i, 0 where none (labels given)
    top_index: Tensor | None  # [H, W] int64 index of the most-contributing Gaussian, -1 where none (None with light)
    contributors: Tensor | None  # [H, W] int32 number of Gaussians blended at each pixel (None with light)
    means2d: Tensor  # [N, 2] screen-space means (pixels); .grad holds dL/dmeans2d after backward
    radii: Tensor  # [N] int64 3-sigma screen radius (pixels), 0 if behind the near plane
    visible: Tensor  # [N] bool, Gaussian contributed to at least one pixel


class _ProjectCpp(torch.autograd.Function):
    """C++ EWA projection (csrc/projection.cpp) and its hand-written backward, viewmat included."""

    @staticmethod
    def forward(ctx, means, log_scales, quats, opacity_logits, viewmat, intr):
        ext = _backend.load_extension()
        means2d, conics, depths, opacities, radii = ext.project_forward(
            means, log_scales, quats, opacity_logits, viewmat, *intr, torch.get_num_threads()
        )
        ctx.save_for_backward(means, log_scales, quats, opacity_logits, viewmat)
        ctx.intr = intr
        ctx.mark_non_differentiable(radii)
        return means2d, conics, depths, opacities, radii

    @staticmethod
    def backward(ctx, g_means2d, g_conics, g_depths, g_opacities, _):
        saved = ctx.saved_tensors
        n, like = saved[0].shape[0], saved[0]
        grads = [
            g.contiguous() if g is not None else like.new_zeros(shape)
            for g, shape in ((g_means2d, (n, 2)), (g_conics, (n, 3)), (g_depths, (n,)), (g_opacities, (n,)))
        ]
        ext = _backend.load_extension()
        g_means, g_log_scales, g_quats, g_logits, g_viewmat = ext.project_backward(
            *saved, *ctx.intr, *grads, torch.get_num_threads()
        )
        return g_means, g_log_scales, g_quats, g_logits, g_viewmat, None


def _project_cpp(means, log_scales, quats, opacity_logits, cam: Camera) -> Projected:
    """`projection.project_gaussians` in C++: same outputs, same gradients."""
    intr = (float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy), int(cam.width), int(cam.height), float(cam.near))
    means2d, conics, depths, opacities, radii = _ProjectCpp.apply(
        means.contiguous(), log_scales.to(means).contiguous(), quats.to(means).contiguous(),
        opacity_logits.to(means).contiguous(), cam.viewmat.to(means).contiguous(), intr,
    )
    return Projected(means2d=means2d, conics=conics, depths=depths, opacities=opacities, radii=radii)


class _RasterizeCpp(torch.autograd.Function):
    """C++ forward and hand-written backward of the 2D blending."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, features, order, labels, width, height, full):
        ext = _backend.load_extension()
        nt = torch.get_num_threads()
        (feat, trans, last, ncon, top, label, visible, boxes, tile_start, tile_gauss, gauss_start, gauss_pair, hit) = (
            ext.forward(means2d, conics, opacities, features, order, labels, width, height, full, nt)
        )
        ctx.save_for_backward(
            means2d, conics, opacities, features, boxes, tile_start, tile_gauss, gauss_start, gauss_pair, trans, last,
            hit,
        )
        ctx.size = (width, height)
        ctx.mark_non_differentiable(trans, ncon, top, label, visible)
        return feat, trans, ncon, top, label, visible

    @staticmethod
    def backward(ctx, grad_feat, *_):
        width, height = ctx.size
        ext = _backend.load_extension()
        g_means, g_conics, g_opac, g_feat = ext.backward(
            *ctx.saved_tensors, grad_feat.contiguous(), width, height, torch.get_num_threads()
        )
        return g_means, g_conics, g_opac, g_feat, None, None, None, None, None


def _blend_2d(means2d, conics, opacities, features, depths, width, height, labels, backend, full=True):
    """Dispatch the 2D blending to the C++ kernel or the twin; same outputs either way (full=False: no
    contributor count or top index, None for both)."""
    if backend == "torch":
        out = rasterize_2d_reference(means2d, conics, opacities, features, depths, width, height, labels)
        ncon, top = (out["contributors"], out["top_index"]) if full else (None, None)
        return out["features"], ncon, top, out.get("label"), out["visible"]
    order = _backend.load_extension().depth_order(depths.detach())  # = torch.argsort(depths, stable=True)
    lab = labels.long().contiguous() if labels is not None else torch.empty(0, dtype=torch.int64)
    feat, _, ncon, top, label, visible = _RasterizeCpp.apply(
        means2d.contiguous(), conics.contiguous(), opacities.contiguous(), features.contiguous(), order, lab,
        width, height, full,
    )
    return feat, (ncon if full else None), (top if full else None), (label if labels is not None else None), visible


def _check(t: Tensor | None, name: str, shape: tuple, n: int | None = None) -> None:
    if t is None:
        return
    want = tuple(n if s == "N" else s for s in shape)
    got = tuple(t.shape)
    if len(got) != len(want) or any(w is not None and w != g for w, g in zip(want, got)):
        raise ValueError(f"{name} must have shape {list(shape)}, got {list(got)}")


def rasterize(
    means: Tensor,  # [N, 3] world (metres)
    log_scales: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4] (w, x, y, z), normalised inside
    opacity_logits: Tensor,  # [N]
    colors: Tensor,  # [N, 3]
    cam: Camera,
    extras: Tensor | None = None,  # [N, C]
    labels: Tensor | None = None,  # [N] int
    background: Tensor | None = None,  # [3]
    backend: str = "auto",
    light: bool = False,  # colour and depth only (alpha, top_index, contributors None); no extras, labels, background
) -> RasterOutput:
    """Render one view of the Gaussians; differentiable in every float input and in cam.viewmat.

    The densification signal is `out.means2d.grad` ([N, 2], pixels) after `backward()`.
    """
    n = means.shape[0]
    _check(means, "means", (None, 3))
    _check(log_scales, "log_scales", ("N", 3), n)
    _check(quats, "quats", ("N", 4), n)
    _check(opacity_logits, "opacity_logits", ("N",), n)
    _check(colors, "colors", ("N", 3), n)
    _check(extras, "extras", ("N", None), n)
    _check(labels, "labels", ("N",), n)
    _check(background, "background", (3,))
    if backend not in ("auto", "cpp", "torch", "gsplat"):
        raise ValueError(f"backend must be auto, cpp, torch or gsplat, got {backend!r}")
    if light and (extras is not None or labels is not None or background is not None):
        raise ValueError("a light render has no extras, labels or background (it blends colour and depth only)")
    if backend == "auto":
        if means.is_cuda and labels is None and _backend.gsplat_available():  # gsplat has no label vote
            backend = "gsplat"
        else:
            backend = "cpp" if (means.device.type == "cpu" and _backend.cpp_available()) else "torch"
    if backend == "gsplat":
        return _rasterize_gsplat(means, log_scales, quats, opacity_logits, colors, cam, extras, labels, background)

    if backend == "cpp":
        proj = _project_cpp(means, log_scales, quats, opacity_logits, cam)
    else:
        proj = project_gaussians(means, log_scales, quats, opacity_logits, cam)
    means2d = proj.means2d
    if means2d.requires_grad:
        means2d.retain_grad()
    n_extra = 0 if extras is None else extras.shape[1]
    if light:  # the colour's and depth's blending does not depend on the other channels
        features = torch.cat([colors, proj.depths[:, None]], dim=1)  # [N, 4]
    else:
        features = torch.cat(
            [colors, proj.depths[:, None], torch.ones_like(proj.depths[:, None])]
            + ([extras.to(colors)] if extras is not None else []),
            dim=1,
        )  # [N, 5 + C]
    feat, ncon, top, label, visible = _blend_2d(
        means2d, proj.conics, proj.opacities, features, proj.depths, cam.width, cam.height, labels, backend,
        full=not light,
    )
    alpha = None if light else feat[..., 4]
    color = feat[..., :3]
    if background is not None:
        color = color + (1.0 - alpha)[..., None] * background.to(color)
    return RasterOutput(
        color=color,
        depth=feat[..., 3],
        alpha=alpha,
        extras=feat[..., 5 : 5 + n_extra] if extras is not None else None,
        label=label,
        top_index=top,
        contributors=ncon,
        means2d=means2d,
        radii=proj.radii,
        visible=visible,
    )


def _rasterize_gsplat(means, log_scales, quats, opacity_logits, colors, cam, extras, labels, background):
    """CUDA path through gsplat (untested here: no GPU). No label vote, top index or contributor count."""
    from gsplat import rasterization

    if labels is not None:
        raise ValueError("label voting needs backend 'cpp' or 'torch': gsplat has no label vote")
    feats = colors if extras is None else torch.cat([colors, extras.to(colors)], dim=1)
    d = feats.shape[1]
    K = torch.tensor([[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]], device=means.device)
    bg = None
    if background is not None:
        bg = torch.cat([background.to(feats), feats.new_zeros(d - 3)])[None]
    render, alphas, meta = rasterization(
        means, quats, torch.exp(log_scales), torch.sigmoid(opacity_logits), feats,
        cam.viewmat.to(means)[None], K[None].to(means), cam.width, cam.height,
        near_plane=cam.near, render_mode="RGB+D", backgrounds=bg, packed=False,
    )
    render, alphas = render[0], alphas[0, ..., 0]
    means2d = meta["means2d"]
    if means2d.requires_grad:
        means2d.retain_grad()
    radii = meta["radii"][0]
    radii = radii.max(dim=-1).values if radii.dim() == 2 else radii
    return RasterOutput(
        color=render[..., :3], depth=render[..., d], alpha=alphas,
        extras=render[..., 3:d] if extras is not None else None,
        label=None, top_index=None, contributors=None,
        means2d=means2d[0] if means2d.dim() == 3 else means2d, radii=radii.long(), visible=radii > 0,
    )

"""The optimiser's light render (colour and depth only) against the full render and the twin, and the
projection backward without the viewmat gradient (issue 22: the map stage's speed, same bits)."""

import pytest
import torch
from test_rasterizer import make_camera, random_scene

from dlrecon.gaussians import Camera, rasterize
from dlrecon.gaussians import backend as gbackend
from dlrecon.gaussians.rasterize import _project_cpp

pytestmark = pytest.mark.skipif(not gbackend.cpp_available(), reason="C++ rasterizer not built")


def colour_depth_loss(params, cam, backend, light):
    """Render, take a loss on colour and depth only; (output, gradients of every input and of means2d)."""
    p = {k: v.clone().requires_grad_(True) for k, v in params.items() if k != "extras"}
    out = rasterize(p["means"], p["log_scales"], p["quats"], p["opacity_logits"], p["colors"], cam,
                    backend=backend, light=light)
    g = torch.Generator().manual_seed(1)
    loss = (out.color * torch.rand(out.color.shape, generator=g, dtype=out.color.dtype)).sum()
    loss = loss + (out.depth * torch.rand(out.depth.shape, generator=g, dtype=out.depth.dtype)).sum()
    loss.backward()
    grads = {k: v.grad for k, v in p.items()}
    grads["means2d"] = out.means2d.grad
    return out, grads


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_light_render_is_the_full_render_bit_for_bit(dtype):
    params, _ = random_scene(400, dtype, seed=7, extras=0)
    cam = make_camera(dtype)
    full, g_full = colour_depth_loss(params, cam, "cpp", light=False)
    light, g_light = colour_depth_loss(params, cam, "cpp", light=True)
    assert (full.alpha > 0.999).any(), "scene should saturate some pixels (the backward's skipped pairs)"
    assert light.alpha is None and light.top_index is None and light.contributors is None
    for name in ("color", "depth", "visible", "radii"):
        assert torch.equal(getattr(light, name), getattr(full, name)), name
    for name in g_full:
        assert g_full[name].abs().sum() > 0, name
        assert torch.equal(g_light[name], g_full[name]), name


def test_light_render_matches_twin():
    dtype = torch.float64
    params, _ = random_scene(300, dtype, seed=8, extras=0)
    cam = make_camera(dtype)
    out_c, g_c = colour_depth_loss(params, cam, "cpp", light=True)
    out_t, g_t = colour_depth_loss(params, cam, "torch", light=True)
    assert out_t.alpha is None and out_t.contributors is None
    torch.testing.assert_close(out_c.color, out_t.color, rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(out_c.depth, out_t.depth, rtol=1e-9, atol=1e-10)
    assert torch.equal(out_c.visible, out_t.visible)
    for name in g_t:
        scale = g_t[name].abs().max().clamp(min=1.0)
        torch.testing.assert_close(g_c[name] / scale, g_t[name] / scale, rtol=1e-8, atol=1e-9, msg=name)


def test_light_render_refuses_what_it_does_not_blend():
    params, labels = random_scene(20, torch.float32, extras=1)
    cam = make_camera(torch.float32)
    p = [params[k] for k in ("means", "log_scales", "quats", "opacity_logits", "colors")]
    for kw in (dict(extras=params["extras"]), dict(labels=labels), dict(background=torch.zeros(3))):
        with pytest.raises(ValueError, match="light"):
            rasterize(*p, cam, light=True, **kw)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_projection_backward_skips_gaussians_without_incoming_gradient(dtype):
    """Gaussians no loss term reaches (here rows 30-59) get exact zeros; the rest, the viewmat's included,
    match the twin (projection.project_gaussians through autograd)."""
    from dlrecon.gaussians.projection import project_gaussians

    params, _ = random_scene(300, dtype, seed=9, extras=0)
    means = params["means"].clone()
    means[:10, 2] = -1.0  # behind the camera
    g = torch.Generator().manual_seed(4)
    weights = [torch.rand(s, generator=g, dtype=dtype) for s in [(300, 2), (300, 3), (300,), (300,)]]
    for w in weights:
        w[30:60] = 0.0

    def run(project):
        inputs = [t.clone().requires_grad_(True) for t in (means, params["log_scales"], params["quats"],
                                                             params["opacity_logits"])]
        viewmat = make_camera(dtype).viewmat.clone().requires_grad_(True)
        cam = Camera(viewmat=viewmat, fx=40.0, fy=42.0, cx=20.8, cy=17.3, width=41, height=35, near=0.01)
        proj = project(*inputs, cam)
        outs = [proj.means2d, proj.conics, proj.depths, proj.opacities]
        sum(((o * w).sum() for o, w in zip(outs, weights))).backward()
        return [t.grad for t in inputs] + [viewmat.grad]

    got, want = run(_project_cpp), run(project_gaussians)
    tol = dict(rtol=1e-4, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-9, atol=1e-10)
    for a, b in zip(got, want):
        scale = b.abs().max().clamp(min=1.0)
        torch.testing.assert_close(a / scale, b / scale, **tol)
    for a in got[:4]:
        assert torch.equal(a[30:60], torch.zeros_like(a[30:60])) and a[60:].abs().sum() > 0

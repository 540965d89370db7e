"""The C++ rasterizer against its PyTorch twin, and the twin against the maths."""

import math
import warnings

import pytest
import torch

from dlrecon.gaussians import Camera, rasterize
from dlrecon.gaussians import backend as gbackend

W, H = 41, 35  # several tiles, ragged edges


def make_camera(dtype, width=W, height=H, viewmat=None):
    if viewmat is None:
        viewmat = torch.eye(4, dtype=dtype)
        viewmat[:3, 3] = torch.tensor([0.05, -0.03, 0.1], dtype=dtype)
    return Camera(viewmat=viewmat, fx=40.0, fy=42.0, cx=width / 2 + 0.3, cy=height / 2 - 0.2,
                  width=width, height=height, near=0.01)


def random_scene(n, dtype, seed=0, extras=2):
    g = torch.Generator().manual_seed(seed)
    z = 2.0 + 3.0 * torch.rand(n, generator=g, dtype=dtype)
    xy = (torch.rand(n, 2, generator=g, dtype=dtype) - 0.5) * 2.4 * z[:, None] * 0.5
    means = torch.cat([xy, z[:, None]], 1)
    log_scales = torch.log(0.04 + 0.12 * torch.rand(n, 3, generator=g, dtype=dtype))
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    logits = -1.0 + 4.0 * torch.rand(n, generator=g, dtype=dtype)
    logits[: n // 8] = 6.0  # a few nearly opaque ones: occlusion, the 0.99 clamp, T < 1e-4 stops
    colors = torch.rand(n, 3, generator=g, dtype=dtype)
    ex = torch.rand(n, extras, generator=g, dtype=dtype) if extras else None
    labels = torch.randint(0, 4, (n,), generator=g) * 7 - 3
    return dict(means=means, log_scales=log_scales, quats=quats, opacity_logits=logits, colors=colors, extras=ex), labels


def render(params, cam, backend, labels=None, background=None):
    p = {k: (v.clone().requires_grad_(True) if v is not None else None) for k, v in params.items()}
    viewmat = cam.viewmat.clone().requires_grad_(True)
    cam = Camera(viewmat=viewmat, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy,
                 width=cam.width, height=cam.height, near=cam.near)
    out = rasterize(p["means"], p["log_scales"], p["quats"], p["opacity_logits"], p["colors"], cam,
                    extras=p["extras"], labels=labels, background=background, backend=backend)
    g = torch.Generator().manual_seed(1)
    loss = (out.color * torch.rand(out.color.shape, generator=g, dtype=out.color.dtype)).sum()
    loss = loss + (out.depth * torch.rand(out.depth.shape, generator=g, dtype=out.depth.dtype)).sum()
    loss = loss + (out.alpha * torch.rand(out.alpha.shape, generator=g, dtype=out.alpha.dtype)).sum()
    if out.extras is not None:
        loss = loss + (out.extras * torch.rand(out.extras.shape, generator=g, dtype=out.extras.dtype)).sum()
    loss.backward()
    grads = {k: v.grad for k, v in p.items() if v is not None}
    grads["viewmat"] = viewmat.grad
    grads["means2d"] = out.means2d.grad
    return out, grads


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cpp_matches_twin(dtype):
    params, labels = random_scene(300, dtype)
    cam = make_camera(dtype)
    bg = torch.tensor([0.2, 0.5, 0.9], dtype=dtype)
    out_c, g_c = render(params, cam, "cpp", labels, bg)
    out_t, g_t = render(params, cam, "torch", labels, bg)
    tol = dict(rtol=1e-4, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-9, atol=1e-10)
    assert out_t.contributors.float().mean() > 5, "scene should overlap"
    assert (out_t.alpha > 0.999).any(), "scene should saturate some pixels"
    for name in ["color", "depth", "alpha", "extras"]:
        torch.testing.assert_close(getattr(out_c, name), getattr(out_t, name), **tol, msg=name)
    for name in ["label", "top_index", "contributors", "visible"]:
        assert torch.equal(getattr(out_c, name), getattr(out_t, name)), name
    assert out_c.label.dtype == torch.int64 and out_c.top_index.dtype == torch.int64
    gtol = dict(rtol=1e-3, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-8, atol=1e-9)
    for name in g_t:
        scale = g_t[name].abs().max().clamp(min=1.0)
        torch.testing.assert_close(g_c[name] / scale, g_t[name] / scale, **gtol, msg=name)


def test_means2d_gradient_matches_twin():
    params, _ = random_scene(200, torch.float64, seed=3, extras=0)
    cam = make_camera(torch.float64)
    _, g_c = render(params, cam, "cpp")
    _, g_t = render(params, cam, "torch")
    assert g_c["means2d"].shape == (200, 2) and g_c["means2d"].abs().sum() > 0
    torch.testing.assert_close(g_c["means2d"], g_t["means2d"], rtol=1e-8, atol=1e-10)


def test_twin_gradients_match_finite_differences():
    dtype = torch.float64
    means = torch.tensor([[0.0, 0.0, 2.0], [0.05, 0.03, 2.5], [-0.04, 0.02, 3.0]], dtype=dtype)
    log_scales = torch.log(torch.tensor([[0.05, 0.04, 0.06], [0.06, 0.05, 0.04], [0.08, 0.07, 0.05]], dtype=dtype))
    quats = torch.tensor([[1.0, 0.1, 0.2, 0.0], [0.9, -0.2, 0.1, 0.3], [1.0, 0.0, 0.0, 0.4]], dtype=dtype)
    logits = torch.tensor([0.5, 1.0, -0.2], dtype=dtype)
    colors = torch.tensor([[1.0, 0.2, 0.1], [0.1, 0.9, 0.3], [0.3, 0.2, 0.8]], dtype=dtype)
    extras = torch.tensor([[0.9], [0.1], [0.5]], dtype=dtype)
    viewmat = torch.eye(4, dtype=dtype)
    viewmat[:3, 3] = torch.tensor([0.01, 0.02, 0.0], dtype=dtype)
    bg = torch.tensor([0.3, 0.3, 0.3], dtype=dtype)

    def f(means, log_scales, quats, logits, colors, extras, viewmat):
        cam = Camera(viewmat=viewmat, fx=30.0, fy=30.0, cx=8.3, cy=7.6, width=16, height=15)
        out = rasterize(means, log_scales, quats, logits, colors, cam, extras=extras, background=bg, backend="torch")
        return out.color, out.depth, out.alpha, out.extras

    inputs = [t.clone().requires_grad_(True) for t in (means, log_scales, quats, logits, colors, extras, viewmat)]
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_single_gaussian_is_the_analytic_gaussian():
    dtype = torch.float64
    z, s, fx, op = 2.0, 0.05, 40.0, 0.8
    cam = Camera(viewmat=torch.eye(4, dtype=dtype), fx=fx, fy=fx, cx=16.0, cy=12.0, width=32, height=24)
    args = (torch.tensor([[0.0, 0.0, z]], dtype=dtype), torch.full((1, 3), math.log(s), dtype=dtype),
            torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=dtype), torch.tensor([math.log(op / (1 - op))], dtype=dtype),
            torch.tensor([[1.0, 0.5, 0.25]], dtype=dtype), cam)
    for backend in ("cpp", "torch"):
        out = rasterize(*args, backend=backend)
        var = (fx * s / z) ** 2 + 0.3  # EWA plus the low-pass
        v, u = torch.meshgrid(torch.arange(24, dtype=dtype) + 0.5, torch.arange(32, dtype=dtype) + 0.5, indexing="ij")
        alpha = op * torch.exp(-0.5 * ((u - 16.0) ** 2 + (v - 12.0) ** 2) / var)
        alpha = torch.where(alpha >= 1 / 255, alpha, torch.zeros_like(alpha))
        torch.testing.assert_close(out.alpha, alpha)
        torch.testing.assert_close(out.color[..., 1], 0.5 * alpha)
        torch.testing.assert_close(out.depth, z * alpha)
        assert (out.top_index == torch.where(alpha > 0, 0, -1)).all()


def test_vote_picks_the_front_gaussian():
    dtype = torch.float32
    cam = Camera(viewmat=torch.eye(4, dtype=dtype), fx=40.0, fy=40.0, cx=16.0, cy=16.0, width=32, height=32)
    means = torch.tensor([[0.0, 0.0, 3.0], [0.0, 0.0, 2.0]], dtype=dtype)  # second one is in front
    args = (means, torch.full((2, 3), math.log(0.1), dtype=dtype), torch.tensor([[1.0, 0, 0, 0]] * 2, dtype=dtype),
            torch.tensor([2.0, 2.0], dtype=dtype), torch.rand(2, 3, dtype=dtype), cam)
    labels = torch.tensor([5, 9])
    for backend in ("cpp", "torch"):
        out = rasterize(*args, labels=labels, backend=backend)
        assert out.label[16, 16] == 9 and out.top_index[16, 16] == 1
        assert out.label[0, 0] == 0 and out.top_index[0, 0] == -1


@pytest.mark.parametrize("backend", ["cpp", "torch"])
def test_empty_and_behind_camera_render_background(backend):
    dtype = torch.float32
    cam = make_camera(dtype)
    bg = torch.tensor([0.1, 0.2, 0.3])
    for n, z in [(0, 1.0), (5, -2.0)]:
        means = torch.zeros(n, 3)
        means[:, 2] = z
        p = [means, torch.zeros(n, 3), torch.tensor([[1.0, 0, 0, 0]] * n).reshape(n, 4), torch.zeros(n),
             torch.rand(n, 3)]
        p = [t.requires_grad_(True) for t in p]
        out = rasterize(*p, cam, extras=torch.zeros(n, 1), labels=torch.zeros(n, dtype=torch.long),
                        background=bg, backend=backend)
        assert torch.equal(out.color, bg.expand(H, W, 3))
        assert (out.alpha == 0).all() and (out.top_index == -1).all() and (out.label == 0).all()
        out.color.sum().backward()
        for t in p:
            assert t.grad is None or (t.grad == 0).all()  # the twin may leave unused inputs without grad


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_depth_order_is_torch_stable_argsort(dtype):
    ext = gbackend.load_extension()
    g = torch.Generator().manual_seed(4)
    d = torch.randn(5000, generator=g, dtype=dtype) * 3
    d[:300] = d[300:600]  # ties keep their index order
    d[7], d[8], d[9], d[10] = -0.0, 0.0, float("inf"), -float("inf")
    d[11] = -0.0
    assert torch.equal(ext.depth_order(d), torch.argsort(d, stable=True))
    same = torch.full((40,), 2.5, dtype=dtype)  # every pass skipped: identity
    assert torch.equal(ext.depth_order(same), torch.arange(40))
    assert ext.depth_order(torch.zeros(0, dtype=dtype)).numel() == 0
    with pytest.raises(RuntimeError, match="float32 or float64"):
        ext.depth_order(torch.zeros(3, dtype=torch.int32))


def test_auto_falls_back_to_twin_without_compiler(monkeypatch):
    monkeypatch.setattr(gbackend.EXTENSION, "_module", None)
    monkeypatch.setattr(gbackend.EXTENSION, "_failed", "no compiler (simulated)")
    monkeypatch.setattr(gbackend.EXTENSION, "_warned", False)
    params, _ = random_scene(20, torch.float32, extras=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = rasterize(*[params[k] for k in ["means", "log_scales", "quats", "opacity_logits", "colors"]],
                        make_camera(torch.float32))
    assert any("falling back" in str(w.message) for w in caught)
    assert out.color.shape == (H, W, 3)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cpp_projection_matches_twin(dtype):
    from dlrecon.gaussians.projection import project_gaussians
    from dlrecon.gaussians.rasterize import _project_cpp

    params, _ = random_scene(500, dtype, seed=5, extras=0)
    means = params["means"].clone()
    means[:20, 2] = -1.0  # behind the camera
    means[20:40, 0] *= 4.0  # far off-screen: the Jacobian's clamp
    g = torch.Generator().manual_seed(2)
    angle = 0.2
    viewmat = torch.eye(4, dtype=dtype)
    viewmat[:3, :3] = torch.tensor([[math.cos(angle), 0, math.sin(angle)], [0, 1, 0],
                                    [-math.sin(angle), 0, math.cos(angle)]], dtype=dtype)
    viewmat[:3, 3] = torch.tensor([0.1, -0.05, 0.2], dtype=dtype)
    weights = [torch.rand(s, generator=g, dtype=dtype) for s in [(500, 2), (500, 3), (500,), (500,)]]

    def run(project):
        inputs = [t.clone().requires_grad_(True) for t in
                  (means, params["log_scales"], params["quats"], params["opacity_logits"], viewmat)]
        cam = make_camera(dtype, viewmat=inputs[4])
        proj = project(*inputs[:4], cam)
        outs = [proj.means2d, proj.conics, proj.depths, proj.opacities]
        sum(((o * w).sum() for o, w in zip(outs, weights))).backward()
        return outs + [proj.radii], [t.grad for t in inputs]

    outs_c, grads_c = run(_project_cpp)
    outs_t, grads_t = run(project_gaussians)
    tol = dict(rtol=2e-5, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-10)
    for name, a, b in zip(["means2d", "conics", "depths", "opacities"], outs_c, outs_t):
        torch.testing.assert_close(a, b, **tol, msg=name)
    assert (outs_c[4] - outs_t[4]).abs().max() <= (1 if dtype == torch.float32 else 0), "radii"
    assert (outs_c[4][:20] == 0).all() and (outs_c[3][:20] == 0).all()
    gtol = dict(rtol=1e-4, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-9, atol=1e-10)
    for name, a, b in zip(["means", "log_scales", "quats", "opacity_logits", "viewmat"], grads_c, grads_t):
        scale = b.abs().max().clamp(min=1.0)
        torch.testing.assert_close(a / scale, b / scale, **gtol, msg=name)


@pytest.mark.parametrize("spread", [1, 1000])
def test_label_vote_matches_twin_dense_and_sparse_labels(spread):
    # spread 1: labels within a small range (dense per-pixel table); 1000: far apart labels, up to
    # 30 distinct ones per pixel (inline pairs plus the spill list)
    params, _ = random_scene(300, torch.float64, seed=7, extras=0)
    labels = (torch.arange(300) % 30) * spread - 5
    cam = make_camera(torch.float64)
    args = [params[k] for k in ["means", "log_scales", "quats", "opacity_logits", "colors"]]
    with torch.no_grad():
        out_c = rasterize(*args, cam, labels=labels, backend="cpp")
        out_t = rasterize(*args, cam, labels=labels, backend="torch")
    assert out_t.contributors.max() > 8
    assert torch.equal(out_c.label, out_t.label)

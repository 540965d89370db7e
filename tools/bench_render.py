"""Benchmark the Gaussian rasterizer: C++ kernel against the PyTorch twin, same run.

Scenes are sized so each pixel blends about 20 Gaussians (scales calibrated once,
the measured mean is printed). Times are medians in ms; memory is the peak rise of
the process RSS (sampled from /proc/self/statm) during one call.

    python tools/bench_render.py [--quick] [--threads N] [--phases]

--phases prints the single-thread CPU time (time.thread_time, steadier than wall time on a
shared machine; min of 9) of each C++ phase at 320x240 with 50k Gaussians instead.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import threading
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, no install needed

from dlrecon.gaussians import Camera, rasterize
from dlrecon.gaussians.projection import alpha_bboxes, project_gaussians

PAGE = os.sysconf("SC_PAGE_SIZE")
TWIN_LIMIT_GB = 6.0
TWIN_BYTES_PER_PIXEL_PAIR = 80  # measured order of magnitude for fwd+bwd in float32 (saved [P, L] tensors)


def rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE


class PeakRss:
    """Samples RSS in a thread; .peak - .base is the rise during the with-block."""

    def __enter__(self):
        self.base = self.peak = rss()
        self._stop = False
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self):
        while not self._stop:
            self.peak = max(self.peak, rss())
            time.sleep(0.0005)

    def __exit__(self, *exc):
        self._stop = True
        self._t.join()
        self.peak = max(self.peak, rss())


def make_scene(n: int, width: int, height: int, sigma_px: float, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    fx = fy = 0.8 * width
    z = 2.0 + 4.0 * torch.rand(n, generator=g)
    u = torch.rand(n, generator=g) * width
    v = torch.rand(n, generator=g) * height
    means = torch.stack([(u - width / 2) / fx * z, (v - height / 2) / fy * z, z], 1)
    s = sigma_px * z / fx  # world scale that projects to sigma_px
    log_scales = torch.log(s[:, None] * (0.6 + 0.8 * torch.rand(n, 3, generator=g)))
    quats = torch.randn(n, 4, generator=g)
    logits = torch.logit(0.05 + 0.3 * torch.rand(n, generator=g))  # mean 0.2: ~20 layers rarely saturate
    colors = torch.rand(n, 3, generator=g)
    extras = torch.rand(n, 1, generator=g)  # the dynamic probability
    labels = torch.randint(0, 8, (n,), generator=g)
    cam = Camera(viewmat=torch.eye(4), fx=fx, fy=fy, cx=width / 2, cy=height / 2, width=width, height=height)
    return [means, log_scales, quats, logits, colors], extras, labels, cam


def calibrated_scene(n, width, height, target=20.0):
    sigma = math.sqrt(target * width * height / (30.0 * n))  # ellipse area ~30 sigma^2 at alpha >= 1/255
    for _ in range(2):
        params, extras, labels, cam = make_scene(n, width, height, sigma)
        with torch.no_grad():
            mean_c = rasterize(*params, cam, extras=extras, backend="cpp").contributors.float().mean().item()
        sigma *= math.sqrt(target / mean_c)
    params, extras, labels, cam = make_scene(n, width, height, sigma)
    with torch.no_grad():
        mean_c = rasterize(*params, cam, extras=extras, backend="cpp").contributors.float().mean().item()
    return params, extras, labels, cam, mean_c


def twin_pixel_pairs(params, cam) -> float:
    """Pixel-Gaussian pairs the twin materialises (tiles x 256 x Gaussians per tile)."""
    with torch.no_grad():
        proj = project_gaussians(*params[:4], cam)
        box = alpha_bboxes(proj.means2d, proj.conics, proj.opacities)
        x0 = torch.clamp(torch.floor(box[:, 0] / 16), 0, (cam.width - 1) // 16)
        x1 = torch.clamp(torch.floor(box[:, 1] / 16), 0, (cam.width - 1) // 16)
        y0 = torch.clamp(torch.floor(box[:, 2] / 16), 0, (cam.height - 1) // 16)
        y1 = torch.clamp(torch.floor(box[:, 3] / 16), 0, (cam.height - 1) // 16)
        ok = (box[:, 0] <= box[:, 1]) & (box[:, 1] >= 0) & (box[:, 0] <= cam.width) & (box[:, 3] >= 0) & (
            box[:, 2] <= cam.height
        )
        return float((((x1 - x0 + 1) * (y1 - y0 + 1))[ok]).sum()) * 256


def time_backend(params, extras, labels, cam, backend, repeats):
    def fwd():
        with torch.no_grad():
            rasterize(*params, cam, extras=extras, labels=labels, backend=backend)

    leaves = [p.clone().requires_grad_(True) for p in params]
    ex = extras.clone().requires_grad_(True)

    def fwd_bwd():
        out = rasterize(*leaves, cam, extras=ex, labels=labels, backend=backend)
        (out.color.sum() + out.depth.sum() + out.alpha.sum() + out.extras.sum()).backward()

    fwd()  # warm-up
    with PeakRss() as mem:
        fwd_bwd()
    tf, tb = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fwd()
        tf.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        fwd_bwd()
        tb.append(time.perf_counter() - t0)
    # min next to the median: on a shared machine the min is the least disturbed run
    return (f"{statistics.median(tf) * 1e3:.0f} ({min(tf) * 1e3:.0f})", f"{statistics.median(tb) * 1e3:.0f} ({min(tb) * 1e3:.0f})",
            (mem.peak - mem.base) / 2**20, statistics.median(tb))


def phases() -> None:
    """Single-thread CPU ms of each C++ phase (projection, blending, with/without labels)."""
    from dlrecon.gaussians import backend
    from dlrecon.gaussians.rasterize import _project_cpp

    torch.set_num_threads(1)
    ext = backend.load_extension()
    params, extras, labels, cam, mean_c = calibrated_scene(50_000, 320, 240)

    def cpu_ms(fn, reps=9):
        best = float("inf")
        for _ in range(reps):
            t0 = time.thread_time()
            fn()
            best = min(best, time.thread_time() - t0)
        return best * 1e3

    leaves = [p.clone().requires_grad_(True) for p in params]
    ex = extras.clone().requires_grad_(True)

    def proj_fb():
        pr = _project_cpp(*leaves[:4], cam)
        (pr.means2d.sum() + pr.conics.sum() + pr.depths.sum() + pr.opacities.sum()).backward()

    with torch.no_grad():
        pr = _project_cpp(*params[:4], cam)
    feats = torch.cat([params[4], pr.depths[:, None], torch.ones_like(pr.depths[:, None]), extras], 1).contiguous()
    order = torch.argsort(pr.depths, stable=True)
    args = (pr.means2d, pr.conics, pr.opacities, feats, order)
    none = torch.empty(0, dtype=torch.int64)
    out = ext.forward(*args, none, cam.width, cam.height, True, 1)
    grad = torch.rand(cam.height, cam.width, feats.shape[1])

    def full(lab):
        out = rasterize(*leaves, cam, extras=ex, labels=lab, backend="cpp")
        (out.color.sum() + out.depth.sum() + out.alpha.sum() + out.extras.sum()).backward()

    print(f"single-thread CPU ms, 320x240, 50k Gaussians, {mean_c:.1f} per pixel, float32; loadavg "
          + open("/proc/loadavg").read().split(" ", 3)[0])
    rows = [
        ("projection fwd", lambda: _project_cpp(*params[:4], cam)),
        ("projection fwd+bwd", proj_fb),
        ("depth argsort", lambda: torch.argsort(pr.depths, stable=True)),
        ("raster fwd", lambda: ext.forward(*args, none, cam.width, cam.height, True, 1)),
        ("raster fwd, light", lambda: ext.forward(*args, none, cam.width, cam.height, False, 1)),
        ("raster fwd, labels", lambda: ext.forward(*args, labels, cam.width, cam.height, True, 1)),
        ("raster bwd", lambda: ext.backward(*args[:4], *out[7:12], out[1], out[2], out[12], grad, cam.width,
                                            cam.height, 1)),
        ("rasterize fwd+bwd", lambda: full(None)),
        ("rasterize fwd+bwd, labels", lambda: full(labels)),
    ]
    for name, fn in rows:
        print(f"  {name:<28} {cpu_ms(fn):7.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats; the twin only on the 320x240/50k row")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--phases", action="store_true", help="single-thread CPU time per C++ phase instead")
    args = ap.parse_args()
    if args.phases:
        phases()
        return
    if args.threads:
        torch.set_num_threads(args.threads)
    reps_c, reps_t = (3, 1) if args.quick else (9, 3)
    print(f"threads={torch.get_num_threads()}  float32  (times: median (min) ms; mem: peak RSS rise of one fwd+bwd, MB)")
    head = f"{'size':>8} {'N':>7} {'contrib':>7} | {'cpp fwd':>11} {'cpp f+b':>11} {'cpp MB':>7} | "
    head += f"{'twin fwd':>13} {'twin f+b':>13} {'twin MB':>7} | {'ratio f+b':>9}"
    print(head)
    for (w, h) in [(320, 240), (640, 480)]:
        for n in [10_000, 50_000, 200_000]:
            params, extras, labels, cam, mean_c = calibrated_scene(n, w, h)
            cf, cb, cm, cmed = time_backend(params, extras, labels, cam, "cpp", reps_c)
            row = f"{w}x{h:<4} {n:>7} {mean_c:>7.1f} | {cf:>11} {cb:>11} {cm:>7.0f} | "
            need_gb = twin_pixel_pairs(params, cam) * TWIN_BYTES_PER_PIXEL_PAIR / 2**30
            must = (w, h, n) == (320, 240, 50_000)
            if must or (need_gb < TWIN_LIMIT_GB and not args.quick):
                tf, tb, tm, tmed = time_backend(params, extras, labels, cam, "torch", reps_t)
                row += f"{tf:>13} {tb:>13} {tm:>7.0f} | {tmed / cmed:>8.1f}x"
            elif args.quick:
                row += "skipped (--quick)"
            else:
                row += f"skipped: would need ~{need_gb:.1f} GB"
            print(row, flush=True)


if __name__ == "__main__":
    main()

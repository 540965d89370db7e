"""OpenMP wait policy: Open3D TSDF integration and the C++ rasterizer after torch ran on every core.

    python tools/bench_threads.py [--views 6]

Runs the same work in two fresh processes, OMP_WAIT_POLICY=ACTIVE (libgomp's spinning default before
dlrecon set it) and PASSIVE (dlrecon's default, dlrecon/__init__.py), and prints per policy and torch
thread count the median ms of one rasterizer forward (320x240, 20k Gaussians) and of one TSDF
integration of its depth. The load average is printed with them: the spinning hurts most on a busy machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, math, os, statistics, sys, time
import numpy as np, torch
from dlrecon.gaussians import Camera, rasterize
from dlrecon.export.mesh import TSDFFusion
from dlrecon.geometry.camera import Intrinsics
views = int(sys.argv[1])
g = torch.Generator().manual_seed(0)
n = 20000
means = torch.rand(n, 3, generator=g) * torch.tensor([4.0, 3.0, 1.0]) + torch.tensor([-2.0, -1.5, 3.0])
log_scales = torch.full((n, 3), math.log(0.03))
quats = torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1)
opac = torch.full((n,), 2.0)
colors = torch.rand(n, 3, generator=g)
intr = Intrinsics(277.0, 277.0, 159.5, 119.5, 320, 240)
cam = Camera(viewmat=torch.eye(4), fx=277.0, fy=277.0, cx=160.0, cy=120.0, width=320, height=240)
res = {}
for threads in (1, 2):
    torch.set_num_threads(threads)
    fusion = TSDFFusion(intr, 0.02, 0.08, 100.0)
    raster, tsdf = [], []
    for _ in range(views):
        t = time.perf_counter()
        with torch.no_grad():
            out = rasterize(means, log_scales, quats, opac, colors, cam)
        raster.append(time.perf_counter() - t)
        depth = (out.depth / out.alpha.clamp(min=1e-6)).numpy().astype(np.float32)
        depth[out.alpha.numpy() < 0.5] = 0
        t = time.perf_counter()
        fusion.integrate(depth, out.color.clamp(0, 1).numpy(), np.eye(4))
        tsdf.append(time.perf_counter() - t)
    res[threads] = (1000 * statistics.median(raster), 1000 * statistics.median(tsdf))
print(json.dumps(res))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=6)
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f}")
    print(f"{'policy':<9}{'threads':>8}{'raster ms':>11}{'TSDF ms':>10}")
    for policy in ("ACTIVE", "PASSIVE"):
        env = dict(os.environ, OMP_WAIT_POLICY=policy, PYTHONPATH=str(REPO))
        out = subprocess.run([sys.executable, "-c", CHILD, str(args.views)], env=env, cwd=REPO, check=True,
                             capture_output=True, text=True).stdout
        for threads, (raster, tsdf) in json.loads(out.strip().splitlines()[-1]).items():
            print(f"{policy:<9}{threads:>8}{raster:>11.1f}{tsdf:>10.1f}")


if __name__ == "__main__":
    main()

"""Whole-chain benchmark: ms per input frame and peak memory of every stage, model size, and the metrics.

    python tools/bench_process.py [--presets moved_box] [--frames 100] [--seed 21] [--no-sample] [--out runs/bench_process]

Runs `dlrecon process` on the bundled sample's video (monocular, as the README demo) and on freshly
generated scenes at 320x240 (TUM layout: with sensor depth), then prints, per run, each stage's wall
time per input frame, its peak resident memory, the map's size in MB and what `dlrecon eval` reports
(the paper's Table 4 for this build). Timings depend on the machine's load: the load average is
printed with them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def dlrecon(*args: str) -> None:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    subprocess.run([sys.executable, "-m", "pipelines.cli", "-q", *args], check=True, env=env, cwd=REPO)


def table(run: Path, label: str) -> dict:
    frames = json.loads((run / "ingest" / "frames.json").read_text())["count"]
    rows, total_s, peak = [], 0.0, 0.0
    for stage in ("ingest", "precompute", "track", "map", "refine", "export"):
        m = run / stage / "manifest.json"
        if not m.is_file():
            continue
        man = json.loads(m.read_text())
        wall, mem = man["wall_time_s"], max(man["peak_rss_mb"], man.get("children_peak_rss_mb", 0.0))
        total_s += wall
        peak = max(peak, mem)
        rows.append((stage, 1000 * wall / frames, mem))
    model = next((run / s / "gaussians.npz" for s in ("refine", "map") if (run / s / "gaussians.npz").is_file()), None)
    size_mb = model.stat().st_size / 2**20 if model else float("nan")
    metrics = json.loads((run / "eval.json").read_text()) if (run / "eval.json").is_file() else {}
    print(f"\n{label}: {frames} frames, load average {os.getloadavg()[0]:.1f}")
    print(f"{'stage':<12}{'ms/frame':>10}{'peak MB':>10}")
    for stage, ms, mem in rows:
        print(f"{stage:<12}{ms:>10.0f}{mem:>10.0f}")
    print(f"{'total':<12}{1000 * total_s / frames:>10.0f}{peak:>10.0f}")
    print(f"model size {size_mb:.1f} MB")
    for key in ("ate_rmse_m", "psnr_db", "ssim", "clean_psnr_db", "clean_psnr_moving_db"):
        if key in metrics:
            print(f"{key:<22}{metrics[key]:.4f}")
    return {"frames": frames, "stages": rows, "total_ms_per_frame": 1000 * total_s / frames, "peak_mb": peak,
            "model_mb": size_mb, "metrics": metrics}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", default="moved_box")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--no-sample", action="store_true")
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "bench_process")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    results = {}
    if not args.no_sample:
        run = args.out / "sample_video"
        start = time.perf_counter()
        dlrecon("process", str(REPO / "sample_data" / "room_moved_box" / "video.mp4"), "-o", str(run), "--force")
        dlrecon("eval", str(run), "--gt", str(REPO / "sample_data" / "room_moved_box"))
        print(f"sample: {time.perf_counter() - start:.0f} s wall including process start-up")
        results["sample_video"] = table(run, "sample video (monocular)")
    for preset in [p for p in args.presets.split(",") if p]:
        scene = args.out / f"scene_{preset}_{args.seed}"
        if not (scene / "rgb.txt").is_file():
            from dlrecon.scenes import write_scene

            write_scene(scene, preset, 320, 240, args.frames, 15.0, args.seed)
        run = args.out / f"run_{preset}_{args.seed}"
        dlrecon("process", str(scene), "-o", str(run), "--force")
        dlrecon("eval", str(run))
        results[f"{preset}_{args.seed}"] = table(run, f"{preset} seed {args.seed} (RGB-D)")
    (args.out / "bench_process.json").write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()

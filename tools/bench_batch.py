"""Which way of running a pile of videos is fastest here: `dlrecon batch` with 1 and 2 workers on Ray and on
the local engine, against one plain `dlrecon process` at a time with all cores.

    python tools/bench_batch.py [--scenes 4] [--width 128 --height 96 --frames 12] [--out runs/bench_batch]
        [--modes local-1,ray-1,local-2,ray-2,process] [--repeat 1]

Generates the scenes (moved_box / walk, seeds 41...), then times each mode from start to end of its command
(the engine's start-up included, as a user meets it) on fresh output folders. In the batch modes every
task is given one core: --cpus-per-task 1 (OMP/MKL threads 1) and the stages' own thread settings at 1
(precompute.workers, track.flow_threads, track.global_threads, map.threads). `process` uses the defaults
(all cores). Targets of issue 26: ray-2 at least 1.7x faster than ray-1; ray at most 10% slower than local
with the same workers. The batch modes' run folders are checked equal to each other (sha256 of every
manifest-listed file but export/report.html, which records timings). The machine is shared: the
machine_speed lines and load averages are printed before and after, and `--repeat N` runs the modes N times
in turn (local-1, ray-1, ..., then again) and compares the fastest of each mode's N walls, so that a spell of
load from other jobs lands on one repeat of one mode rather than on the comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

sys.path.insert(0, str(REPO / "tools"))
from machine_speed import line as speed_line  # noqa: E402  (tools/, beside this script)

ONE_CORE = ["--set", "precompute.workers=1", "--set", "track.flow_threads=1", "--set", "track.global_threads=1",
            "--set", "map.threads=1"]
STAGES = ("ingest", "precompute", "track", "map", "refine", "export")


def dlrecon(*args: str) -> float:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "pipelines.cli", "-q", *args], env=env, cwd=REPO,
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"dlrecon {' '.join(args)} failed:\n{r.stdout}\n{r.stderr}")
    return time.perf_counter() - t0


def files(run: Path) -> dict:
    out = {}
    for s in STAGES:
        for f, info in json.loads((run / s / "manifest.json").read_text())["files"].items():
            if f"{s}/{f}" != "export/report.html":
                out[f"{s}/{f}"] = info["sha256"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "bench_batch")
    ap.add_argument("--modes", default="local-1,ray-1,local-2,ray-2,process")
    ap.add_argument("--repeat", type=int, default=1, help="run the modes this many times in turn; the fastest counts")
    args = ap.parse_args(argv)

    from dlrecon.scenes import write_scene

    print(speed_line("before"), f"load {os.getloadavg()[0]:.1f}", flush=True)
    scenes = []
    for k in range(args.scenes):
        p = args.out / "scenes" / f"scene{k}"
        if not (p / "rgb.txt").is_file():
            shutil.rmtree(p, ignore_errors=True)
            write_scene(p, ("moved_box", "walk")[k % 2], args.width, args.height, args.frames, 15.0, 41 + k, workers=1)
        scenes.append(p)
    times, runs, inside, walls = {}, {}, {}, {}
    for mode in [m for _ in range(max(1, args.repeat)) for m in args.modes.split(",")]:
        out = args.out / mode
        shutil.rmtree(out, ignore_errors=True)
        load = os.getloadavg()[0]
        if mode == "process":
            t = 0.0
            for p in scenes:
                t += dlrecon("process", str(p), "-o", str(out / p.name))
        else:
            engine, workers = mode.split("-")
            t = dlrecon("batch", *map(str, scenes), "-o", str(out), "--engine", engine, "--workers", workers,
                        "--cpus-per-task", "1", *ONE_CORE)
            runs[mode] = {p.name: files(out / p.name) for p in scenes}
            b = json.loads((out / "batch.json").read_text())
            if t < times.get(mode, float("inf")):
                inside[mode] = (b["wall_s"], sum(r["seconds"] for r in b["inputs"]))
        walls.setdefault(mode, []).append(t)
        times[mode] = min(walls[mode])
        print(f"{mode:<8} {t:7.1f} s  (load at start {load:.1f})", flush=True)
    print(speed_line("after"), f"load {os.getloadavg()[0]:.1f}", flush=True)

    print(f"\n{args.scenes} scenes {args.width}x{args.height}, {args.frames} frames each"
          + (f"; the fastest of {args.repeat} runs per mode (all: "
             + ", ".join(f"{m} {'/'.join(f'{w:.1f}' for w in ws)}" for m, ws in walls.items()) + ")"
             if args.repeat > 1 else ""))
    # engine wall: the batch's own clock (engine start to the last result); task s: the sum of the inputs'
    # `dlrecon process` times inside their workers (what neither engine can make faster)
    print(f"{'mode':<10}{'wall s':>9}{'s/scene':>9}{'vs 1 worker':>13}{'vs local':>10}{'engine wall':>13}{'task s':>9}")
    for mode, t in times.items():
        engine, _, workers = mode.partition("-")
        one = times.get(f"{engine}-1") if workers == "2" else None
        local = times.get(f"local-{workers}") if engine == "ray" else None
        ew, ts = inside.get(mode, (None, None))
        print(f"{mode:<10}{t:>9.1f}{t / args.scenes:>9.1f}{(f'{one / t:.2f}x' if one else '-'):>13}"
              f"{(f'{100 * (t / local - 1):+.0f}%' if local else '-'):>10}"
              f"{(f'{ew:.1f}' if ew else '-'):>13}{(f'{ts:.1f}' if ts else '-'):>9}")
    if len(runs) > 1:
        first = next(iter(runs.values()))
        same = all(r == first for r in runs.values())
        print(f"batch modes' run folders identical (manifest files but report.html): {same}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""How fast this machine is right now: fixed reference workloads, timed, so that a benchmark's figures can be
read against the machine's state when they were taken.

    python tools/machine_speed.py [--repeats 7]

The machine these benchmarks run on is shared: the same code has run 1.3-1.6x slower in one hour than in the
next. Every bench_* tool prints this line before and after its runs; a time per frame means something only
beside the reference figures of the same run.

Workloads (one thread each, median of --repeats):
- `dis_medium_ms`: OpenCV DIS optical flow, MEDIUM preset, on a fixed textured 320x240 pair (FACTS.md
  measured 6-15 ms on this kind of machine);
- `matmul_ms`: a 384x384 float32 torch matrix product, 20 times (arithmetic throughput);
- `sort_ms`: numpy argsort of 1M float32 values (memory traffic).
"""

from __future__ import annotations

import argparse
import sys
import time

import cv2
import numpy as np
import torch


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times))


def _textured_pair() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    noise = rng.random((60, 80)).astype(np.float32)
    a = cv2.resize(noise, (320, 240), interpolation=cv2.INTER_CUBIC)
    a = cv2.GaussianBlur(a, (0, 0), 1.5)
    a = cv2.normalize(a, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    shift = np.float32([[1, 0, 2.5], [0, 1, -1.5]])
    b = cv2.warpAffine(a, shift, (320, 240), borderMode=cv2.BORDER_REFLECT)
    return a, b


def measure(repeats: int = 7) -> dict:
    """The reference timings, each single-threaded; restores the thread settings it found."""
    cv_threads, torch_threads = cv2.getNumThreads(), torch.get_num_threads()
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    try:
        a, b = _textured_pair()
        dis = cv2.DISOpticalFlow.create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        m = torch.randn(384, 384, generator=torch.Generator().manual_seed(0))
        v = np.random.default_rng(1).random(1_000_000).astype(np.float32)

        def matmul():
            for _ in range(20):
                m @ m

        return {"dis_medium_ms": round(_median_ms(lambda: dis.calc(a, b, None), repeats), 2),
                "matmul_ms": round(_median_ms(matmul, repeats), 2),
                "sort_ms": round(_median_ms(lambda: np.argsort(v), repeats), 2)}
    finally:
        cv2.setNumThreads(cv_threads)
        torch.set_num_threads(torch_threads)


def line(tag: str, repeats: int = 7) -> str:
    """One printable line: `machine speed (tag): dis_medium_ms=... matmul_ms=... sort_ms=...`."""
    figures = measure(repeats)
    return f"machine speed ({tag}): " + " ".join(f"{k}={v}" for k, v in figures.items())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    print(line("now", args.repeats))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Render a synthetic dynamic room scene with full ground truth (TUM-style folder).

    python tools/make_scene.py OUT --preset walk|moved_box|crowd|static
        [--width 320 --height 240 --frames 100 --fps 15 --seed 0] [--rgb-format jpg]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dlrecon.errors import DlreconError  # noqa: E402
from dlrecon.scenes import PRESETS, write_scene  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path, help="output folder (created; must be empty)")
    ap.add_argument("--preset", choices=PRESETS, default="moved_box")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rgb-format", choices=("png", "jpg"), default="png")
    ap.add_argument("--clean-format", choices=("png", "jpg"), default="png")
    ap.add_argument("--jpeg-quality", type=int, default=92)
    ap.add_argument("--workers", type=int, default=None, help="render processes (default: up to 2)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    try:
        write_scene(args.out, args.preset, args.width, args.height, args.frames, args.fps, args.seed,
                    rgb_format=args.rgb_format, clean_format=args.clean_format, jpeg_quality=args.jpeg_quality,
                    workers=args.workers)
    except DlreconError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {args.frames} frames of '{args.preset}' to {args.out} in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

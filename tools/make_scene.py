"""Render a synthetic dynamic scene with full ground truth (TUM-style folder).

    python tools/make_scene.py OUT --preset walk|moved_box|crowd|static
        [--width 320 --height 240 --frames 100 --fps 15 --seed 0] [--rgb-format jpg]
        [--world room|hall] [--path arc|handheld|walk|fast] [--fov DEG] [--realism 0|1|2] [effect flags]

Worlds: room (the original textured room), hall (checkers, stripes, plain, photographic noise and marble
surfaces, columns, plinths, a cart rolling its own loop in moved_box, a warm light).
Paths: arc (the original 90 degree arc), handheld (arc + hand shake), walk (arc + step bob and sway),
fast (150 degree arc in bursts, view swinging +-40 degrees: fast turns, large steps).

Realism levels (each effect flag below overrides its level's value; 0 turns an effect off (--h264-crf -1),
and a level-2 scene with every effect off is the level-0 scene byte for byte):
  effect              flag                level 0   level 1   level 2
  motion blur         --blur              0         0.5       0.8     exposure / frame interval
  blur instants       --blur-samples      4         4         8
  rolling shutter     --rolling-shutter   0         0         0.5     readout / frame interval, top row first
  shutter row bands   --rs-bands          16        16        24
  exposure drift      --exposure-drift    0         0.15      0.35    stops
  white-balance drift --wb-drift          0         0         0.06    red / blue gain
  vignetting          --vignetting        0         0.2       0.4     light lost in the corners
  lens distortion     --distortion        0,0,0,0   0,0,0,0   -0.12,0.03,0.0006,-0.0004   k1,k2,p1,p2
  noise               --noise             2 (gauss) 3         5       8-bit read noise + shot noise
  H.264 video         --h264-crf          off(mp4v) off       28      x264 CRF of video.mp4; -1 = off
Distortion goes to calibration.json (k1 k2 p1 p2); ingest of the folder undoes it (video.mp4 stays distorted,
as a phone's video would be). Ground-truth poses are the camera at the middle of the middle row's exposure.
Details: dlrecon/scenes/realism.py.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dlrecon.errors import DlreconError  # noqa: E402
from dlrecon.scenes import PATHS, PRESETS, WORLDS, effects_for, write_scene  # noqa: E402


def _distortion(text: str) -> tuple:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError("distortion must be k1,k2,p1,p2") from None
    if len(values) != 4:
        raise argparse.ArgumentTypeError("distortion must be four numbers k1,k2,p1,p2")
    return values


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path, help="output folder (created; must be empty)")
    ap.add_argument("--preset", choices=PRESETS, default="moved_box")
    ap.add_argument("--world", choices=WORLDS, default="room")
    ap.add_argument("--path", choices=PATHS, default="arc", help="camera path preset")
    ap.add_argument("--fov", type=float, default=None, help="horizontal field of view, degrees (default 64)")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rgb-format", choices=("png", "jpg"), default="png")
    ap.add_argument("--clean-format", choices=("png", "jpg"), default="png")
    ap.add_argument("--jpeg-quality", type=int, default=92)
    ap.add_argument("--workers", type=int, default=None, help="render processes (default: up to 2)")
    fx = ap.add_argument_group("camera effects (see the table above)")
    fx.add_argument("--realism", type=int, choices=(0, 1, 2), default=0)
    fx.add_argument("--blur", type=float, default=None)
    fx.add_argument("--blur-samples", type=int, default=None)
    fx.add_argument("--rolling-shutter", type=float, default=None)
    fx.add_argument("--rs-bands", type=int, default=None)
    fx.add_argument("--exposure-drift", type=float, default=None)
    fx.add_argument("--wb-drift", type=float, default=None)
    fx.add_argument("--vignetting", type=float, default=None)
    fx.add_argument("--distortion", type=_distortion, default=None, metavar="K1,K2,P1,P2")
    fx.add_argument("--noise", type=float, default=None)
    fx.add_argument("--h264-crf", type=int, default=None, help="x264 CRF of video.mp4 (-1: mp4v)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    try:
        effects = effects_for(args.realism, blur=args.blur, blur_samples=args.blur_samples,
                              rolling_shutter=args.rolling_shutter, rs_bands=args.rs_bands, exposure_drift=args.exposure_drift,
                              wb_drift=args.wb_drift, vignetting=args.vignetting, distortion=args.distortion,
                              noise=args.noise, h264_crf=args.h264_crf)
        write_scene(args.out, args.preset, args.width, args.height, args.frames, args.fps, args.seed,
                    rgb_format=args.rgb_format, clean_format=args.clean_format, jpeg_quality=args.jpeg_quality,
                    workers=args.workers, world=args.world, path=args.path, fov_deg=args.fov, effects=effects)
    except DlreconError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {args.frames} frames of '{args.preset}' ({args.world}, path {args.path}, realism {args.realism}) "
          f"to {args.out} in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

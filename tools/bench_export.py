"""Time each export format on a box-room map of about 50k Gaussians at the working resolution.

    python tools/bench_export.py [--gaussians 50000] [--width 640] [--height 480] [--frames 60] [--keyframes 20]

Builds a run folder of stand-in earlier stages (tests/export_world.py: a box room with
known surfaces), runs the export stage once, prints seconds per format, the peak
memory and how far the mesh lies from the true surfaces.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--gaussians", type=int, default=50000)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--keyframes", type=int, default=20)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args()

    import torch
    import trimesh
    from export_world import World, box_room, make_run, room_intrinsics, room_poses, surface_distance

    from dlrecon.config import EXPORT_FORMATS, Config

    if args.threads:
        torch.set_num_threads(args.threads)
    spacing = float(np.sqrt(75.0 / args.gaussians))  # room surface 72 m^2, the boxes about 3 m^2
    gmap = box_room(spacing)
    kf = np.unique(np.round(np.linspace(0, args.frames - 1, args.keyframes)).astype(int))
    world = World(gmap, room_poses(args.frames), room_intrinsics(args.width, args.height), kf)
    print(f"map: {len(gmap)} Gaussians (spacing {spacing * 100:.1f} cm), {args.frames} frames, {len(kf)} keyframes, "
          f"{args.width}x{args.height}, torch threads {torch.get_num_threads()}")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "source").mkdir()
        (root / "source" / "clip.mp4").write_bytes(b"stand-in")
        t = time.perf_counter()
        folder, stages = make_run(root / "run", world, root / "source")
        print(f"stand-in stages (render {args.frames} frames): {time.perf_counter() - t:.1f} s")
        config = Config()
        rows = []
        for fmt in EXPORT_FORMATS:  # one format at a time, each in a fresh export stage
            config.export.formats = [fmt]
            with folder.lock():
                m = folder.run_stage(stages[-1], config)
            parts = m["summary"]["timings_s"]
            rows.append((fmt, m["wall_time_s"], parts, m["peak_rss_mb"]))
            if fmt == "mesh":
                mesh = trimesh.load(folder.path / "export" / "mesh" / "mesh.ply")
                d = surface_distance(np.asarray(mesh.vertices))
                mesh_info = (len(mesh.faces), m["summary"].get("mesh_voxel", 0), np.percentile(d, [50, 95]))
        config.export.formats = list(EXPORT_FORMATS)
        with folder.lock():
            m_all = folder.run_stage(stages[-1], config)
        size = sum(p.stat().st_size for p in (folder.path / "export").rglob("*") if p.is_file())
    print(f"{'format':<14}{'stage wall s':>13}{'peak MB':>9}  parts (s)")
    for fmt, wall, parts, peak in rows:
        print(f"{fmt:<14}{wall:>13.2f}{peak:>9.0f}  {json.dumps(parts)}")
    print(f"{'all':<14}{m_all['wall_time_s']:>13.2f}{m_all['peak_rss_mb']:>9.0f}  {json.dumps(m_all['summary']['timings_s'])}")
    print(f"export folder {size / 2**20:.0f} MB; mesh {mesh_info[0]} triangles, voxel {mesh_info[1] * 100:.1f} cm, "
          f"distance to the true surfaces median {mesh_info[2][0] * 1000:.1f} mm, 95% {mesh_info[2][1] * 1000:.1f} mm")


if __name__ == "__main__":
    main()

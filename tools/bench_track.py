"""Benchmark the track stage: ATE and time per frame of (a) dlrecon with the (1 - P) weighting, (a0) the same
with the paper's P alone (Sampson error only, every pixel voting for its object: track.reprojection_cue=false,
track.vote_confidence=0, the stage before issue 6's follow-up), (b) without the weighting
(track.use_probability=false) and (c) pycolmap's incremental SfM on the same frames and intrinsics.

    python tools/bench_track.py [--presets moved_box,crowd] [--sample] [--frames 100] [--seeds 11,12]
        [--cache DIR] [--colmap-frames 50] [--colmap-seconds 300] [--depth] [--no-colmap] [--no-paper]

Scenes come from the generator (rendered into --cache once) and the bundled sample. Labels are the
dataset's (what precompute's `dataset` segmenter passes on), so P_k is aggregated per true object.
Monocular ATE is after a Sim(3) alignment, with --depth (metric prior from the dataset's depth) after SE(3).
pycolmap runs on at most --colmap-frames frames (evenly strided) under a --colmap-seconds cap: its ATE is
over the frames it registered, and its time is per frame it was given.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dlrecon.config import Config, IngestConfig  # noqa: E402
from dlrecon.eval.trajectory import ate  # noqa: E402
from dlrecon.io.frames import FrameSet, write_frameset  # noqa: E402
from dlrecon.io.sources import open_source  # noqa: E402
from dlrecon.scenes import write_scene  # noqa: E402
from dlrecon.tracking.tracker import Tracker, TrackInputs  # noqa: E402

import machine_speed  # noqa: E402  (tools/, beside this script)

REPO = Path(__file__).resolve().parents[1]


def ingest(scene: Path, out: Path) -> FrameSet:
    if not (out / "frames.json").exists():
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        cfg = IngestConfig(long_side=320)
        write_frameset(out, open_source(scene, cfg.depth_factor, cfg.max_time_diff, cfg.fps), cfg)
    return FrameSet(out)


def run_dlrecon(fs: FrameSet, use_probability: bool, depth: bool, paper: bool = False) -> dict:
    cfg = Config().track
    cfg.use_probability = use_probability
    if paper:
        cfg.reprojection_cue, cfg.vote_confidence = False, 0.0
    imgs = [fs.rgb(i) for i in range(fs.count)]
    labels = [fs.label(i) for i in range(fs.count)]
    depths = [fs.depth(i) for i in range(fs.count)] if depth else None
    inputs = TrackInputs(fs.count, fs.timestamps, fs.intrinsics, lambda i: imgs[i], lambda i: labels[i],
                         (lambda i: depths[i]) if depths else (lambda i: None))
    torch.set_num_threads(1)
    cpu, wall = time.process_time(), time.perf_counter()
    res = Tracker(cfg, inputs).run()
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    gt, valid = fs.ground_truth()
    err = ate(gt[valid], res.cam_to_world[valid], "se3" if res.metric else "sim3")
    objects = fs.objects() or {}
    moving = [int(k) for k, v in objects.items() if v.get("motion") == "moving"]
    p_mov, p_sta = [], []
    for f in res.keyframes:
        lab, P = labels[f], res.prob[f]
        if lab is None:
            continue
        m = np.isin(lab, moving)
        if m.any():
            p_mov.append(float(P[m].mean()))
        p_sta.append(float(P[~m & (lab > 0)].mean()))
    posed = int(np.isfinite(res.cam_to_world).all((1, 2)).sum())
    return {"ate": err["rmse"], "posed": posed, "frames": fs.count, "ms_cpu": 1000 * cpu / fs.count,
            "ms_wall": 1000 * wall / fs.count, "keyframes": len(res.keyframes),
            "p_moving": float(np.mean(p_mov)) if p_mov else float("nan"), "p_static": float(np.mean(p_sta))}


def run_colmap(fs: FrameSet, max_frames: int, seconds: float) -> dict:
    import pycolmap

    stride = max(1, int(np.ceil(fs.count / max_frames)))
    chosen = list(range(0, fs.count, stride))
    work = Path(tempfile.mkdtemp(prefix="bench_colmap_"))
    try:
        images = work / "images"
        images.mkdir()
        for i in chosen:
            shutil.copy(fs.folder / "frames" / f"{i:06d}.png", images / f"{i:06d}.png")
        k = fs.intrinsics
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "PINHOLE"
        reader.camera_params = f"{k.fx},{k.fy},{k.cx},{k.cy}"
        cpu, wall = time.process_time(), time.perf_counter()
        db = work / "database.db"
        pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  device=pycolmap.Device.cpu)
        pycolmap.match_sequential(db, device=pycolmap.Device.cpu)
        opts = pycolmap.IncrementalPipelineOptions()
        opts.max_runtime_seconds = int(seconds)
        opts.ba_refine_focal_length = False
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = False
        (work / "sparse").mkdir()
        recs = pycolmap.incremental_mapping(db, images, work / "sparse", opts)
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
        gt, valid = fs.ground_truth()
        best = max(recs.values(), key=lambda r: r.num_reg_images()) if recs else None
        est, ref = [], []
        if best is not None:
            for img in best.images.values():
                if not img.has_pose:
                    continue
                i = int(Path(img.name).stem)
                cw = img.cam_from_world().matrix() if callable(img.cam_from_world) else img.cam_from_world.matrix()
                T = np.eye(4)
                T[:3, :4] = cw
                est.append(np.linalg.inv(T))
                ref.append(gt[i])
        err = ate(np.array(ref), np.array(est), "sim3")["rmse"] if len(est) >= 3 else float("nan")
        return {"ate": err, "posed": len(est), "frames": len(chosen), "ms_cpu": 1000 * cpu / len(chosen),
                "ms_wall": 1000 * wall / len(chosen), "keyframes": len(chosen),
                "p_moving": float("nan"), "p_static": float("nan")}
    finally:
        shutil.rmtree(work, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", default="moved_box,crowd")
    ap.add_argument("--sample", action="store_true", help="also the bundled sample_data/room_moved_box")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seeds", default="11", help="comma-separated generator seeds (tune on others)")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "dlrecon_bench_track")
    ap.add_argument("--colmap-frames", type=int, default=50)
    ap.add_argument("--colmap-seconds", type=float, default=300)
    ap.add_argument("--no-colmap", action="store_true")
    ap.add_argument("--no-paper", action="store_true", help="skip (a0), the paper's P alone")
    ap.add_argument("--depth", action="store_true", help="also (a) and (b) with the dataset depth as metric prior")
    args = ap.parse_args(argv)

    scenes = []
    for seed in [int(x) for x in args.seeds.split(",") if x]:
        for preset in [p for p in args.presets.split(",") if p]:
            folder = args.cache / f"{preset}_s{seed}_{args.frames}"
            if not (folder / "rgb.txt").exists():
                shutil.rmtree(folder, ignore_errors=True)
                write_scene(folder, preset, 320, 240, args.frames, 15.0, seed)
            scenes.append((f"{preset} s{seed}", folder))
    if args.sample:
        scenes.append(("sample", REPO / "sample_data" / "room_moved_box"))

    print(machine_speed.line("before"), flush=True)
    rows = []
    for name, folder in scenes:
        fs = ingest(folder, args.cache / "ingest" / name.replace(" ", "_"))
        gt = fs.ground_truth()[0]
        path = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
        methods = [("(a) dlrecon (1-P)", lambda: run_dlrecon(fs, True, False))]
        if not args.no_paper:
            methods.append(("(a0) paper P only", lambda: run_dlrecon(fs, True, False, paper=True)))
        methods.append(("(b) dlrecon no P", lambda: run_dlrecon(fs, False, False)))
        if args.depth:
            methods += [("(a) + depth prior", lambda: run_dlrecon(fs, True, True)),
                        ("(b) + depth prior", lambda: run_dlrecon(fs, False, True))]
        if not args.no_colmap:
            methods.append(("(c) pycolmap SfM", lambda: run_colmap(fs, args.colmap_frames, args.colmap_seconds)))
        for label, fn in methods:
            r = fn()
            rows.append((name, path, label, r))
            print(f"{name:14s} {label:20s} ATE {100 * r['ate']:7.2f} cm  posed {r['posed']:3d}/{r['frames']:3d}  "
                  f"{r['ms_cpu']:6.0f} ms/frame CPU {r['ms_wall']:6.0f} wall  kf {r['keyframes']:3d}  "
                  f"P mov {r['p_moving']:.2f} static {r['p_static']:.2f}", flush=True)

    print("\n| scene | path m | method | ATE cm | posed | ms/frame (CPU) | ms/frame (wall) | mean P moving / static |")
    print("|---|---|---|---|---|---|---|---|")
    for name, path, label, r in rows:
        pm = "" if np.isnan(r["p_moving"]) else f"{r['p_moving']:.2f} / {r['p_static']:.2f}"
        print(f"| {name} | {path:.2f} | {label} | {100 * r['ate']:.2f} | {r['posed']}/{r['frames']} | "
              f"{r['ms_cpu']:.0f} | {r['ms_wall']:.0f} | {pm} |")
    print(machine_speed.line("after"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

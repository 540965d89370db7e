"""Benchmark the track stage: Sim(3) ATE and time per frame, every tracker on the same frames in one run.

    python tools/bench_track.py [--presets moved_box,crowd,walk] [--seeds 11,12] [--frames 100] [--realism 0,2]
        [--real DIR ...] [--sample] [--cache DIR] [--colmap-frames 50] [--colmap-seconds 300] [--no-colmap]
        [--no-oracle] [--paper] [--depth] [--set KEY=VALUE ...] [--rs 0.25,0.5 [--rs-unweighted]]
        [--variant KEY=VALUE[,KEY=VALUE] ... [--variant-unweighted]]

Headline columns run the default monocular path, with nothing from the ground truth reaching tracking:
  (a) dlrecon          `dlrecon process --until precompute` (segmenter graph, no labels from the data set),
                       then the track stage's Tracker with default settings and no depth prior
  (b) unweighted       the same with track.use_probability=false (the ablation)
  (c) pycolmap SfM     pycolmap's incremental SfM on at most --colmap-frames of the same frames (evenly
                       strided), same intrinsics; its ATE is over the frames it registered
Diagnostics (labelled "oracle"): (d) the data set's own labels instead of the graph segmenter (generator
scenes only), (a0) --paper: the paper's P alone (Sampson only, every pixel voting), --depth: the data set's
depth as metric prior (SE(3) ATE), (e) --clean: the generator's clean plates (the movers taken out of the
images, same camera effects), unweighted: the floor that a perfect weighting could reach. The movers' share of
the pixels is printed per scene. `--set KEY=VALUE` sets a track key for every dlrecon row; `--rs LIST` adds
(a) with `track.rolling_shutter` at each value and the estimate off (a fixed readout), `est` for
`track.rs_estimate=true` (the default), `off` for the estimate off at readout 0 (the global shutter), and (b)
with each with `--rs-unweighted`, in the same run; the readout used is printed. `--variant KEYS` adds (a) with
those track keys on top of `--set` (e.g. `--variant reprojection_mad=2`), in the same run, and (b) with them
with `--variant-unweighted`.

Scenes: generator presets x seeds x --realism levels (rendered into --cache once; tune on seeds 1-6, report
on 11-14), the bundled sample with --sample, and any TUM-layout folder with groundtruth.txt with --real
(e.g. kitti_seq2). Time is per input frame (wall / process CPU); machine_speed lines are printed around.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import machine_speed  # noqa: E402  (tools/, beside this script)

from dlrecon.config import Config, apply_overrides  # noqa: E402
from dlrecon.eval.trajectory import ate  # noqa: E402
from dlrecon.io.frames import FrameSet  # noqa: E402
from dlrecon.scenes import write_scene  # noqa: E402
from dlrecon.scenes.realism import effects_for  # noqa: E402
from dlrecon.tracking.tracker import Tracker, TrackInputs  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def prepare(scene: Path, run: Path) -> Path:
    """`dlrecon process SCENE -o RUN --until precompute --set precompute.depth=none` once (the default ingest and
    segmenter, monocular: a generator scene's depth images would otherwise reach the segmenter's rigid motion cue,
    which a video never has); returns RUN."""
    if not (run / "precompute" / "manifest.json").exists():
        shutil.rmtree(run, ignore_errors=True)
        run.parent.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, PYTHONPATH=str(REPO))
        subprocess.run([sys.executable, "-m", "pipelines.cli", "-q", "process", str(scene), "-o", str(run),
                        "--until", "precompute", "--set", "precompute.depth=none"], check=True, env=env, cwd=REPO)
    return run


def graph_labels(run: Path, count: int) -> list:
    folder = run / "precompute" / "labels"
    return [cv2.imread(str(folder / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED) if (folder / f"{i:06d}.png").is_file()
            else None for i in range(count)]


def run_dlrecon(fs: FrameSet, labels: list, use_probability: bool, depth: bool, paper: bool = False,
                overrides: tuple = ()) -> dict:
    cfg = apply_overrides(Config(), ["track." + o for o in overrides]).track
    cfg.use_probability = use_probability
    if paper:
        cfg.reprojection_cue, cfg.vote_confidence = False, 0.0
    imgs = [fs.rgb(i) for i in range(fs.count)]
    depths = [fs.depth(i) for i in range(fs.count)] if depth else None
    inputs = TrackInputs(fs.count, fs.timestamps, fs.intrinsics, lambda i: imgs[i], lambda i: labels[i],
                         (lambda i: depths[i]) if depths else (lambda i: None))
    torch.set_num_threads(1)
    cpu, wall = time.process_time(), time.perf_counter()
    res = Tracker(cfg, inputs).run()
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    gt, valid = fs.ground_truth()
    err = ate(gt[valid], res.cam_to_world[valid], "se3" if res.metric else "sim3")
    truth = [fs.label(i) for i in range(fs.count)]
    objects = fs.objects() or {}
    moving = [int(k) for k, v in objects.items() if v.get("motion") == "moving"]
    p_mov, p_sta = [], []
    for f in res.keyframes:
        lab, P = truth[f], res.prob[f]
        if lab is None:
            continue
        m = np.isin(lab, moving)
        if m.any():
            p_mov.append(float(P[m].mean()))
        if (~m & (lab > 0)).any():
            p_sta.append(float(P[~m & (lab > 0)].mean()))
    posed = int(np.isfinite(res.cam_to_world).all((1, 2)).sum())
    return {"ate": err["rmse"], "posed": posed, "frames": fs.count, "ms_cpu": 1000 * cpu / fs.count,
            "size": "x".join(map(str, res.size)), "seeded": sum(x["seeded"] for x in res.seeded),
            "restarts": len(res.restarts), "readout": res.rolling.get("readout", 0.0),
            "rs_costs": res.rolling.get("costs"),
            "ms_wall": 1000 * wall / fs.count, "keyframes": len(res.keyframes),
            "p_moving": float(np.mean(p_mov)) if p_mov else float("nan"),
            "p_static": float(np.mean(p_sta)) if p_sta else float("nan")}


def clean_scene(folder: Path) -> Path | None:
    """A sibling of a generator scene whose frames are its clean plates (static objects only, the same camera
    and effects): what tracking gives with the movers gone from the images, the floor no weighting can beat.
    None when the scene has no clean plates."""
    if not (folder / "clean").is_dir():
        return None
    out = folder.parent / (folder.name + "_clean")
    if not (out / "rgb.txt").exists():   # copies: ingest refuses files that resolve outside the scene folder
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        for item in folder.iterdir():
            if item.is_file() and item.name != "video.mp4":
                shutil.copy(item, out / item.name)
        shutil.copytree(folder / "clean", out / "rgb")
        shutil.copytree(folder / "depth", out / "depth")
    return out


def mover_share(fs: FrameSet) -> tuple[float, float] | None:
    """(mean, largest) share of a frame's pixels that the data set labels as moving objects (None without
    labels): the most any weighting can take out of the BA (a small share bounds the gain over unweighted)."""
    objects = fs.objects() or {}
    moving = [int(k) for k, v in objects.items() if v.get("motion") in ("moving", "moved")]
    if fs.label(0) is None:
        return None
    shares = [float(np.isin(fs.label(i), moving).mean()) for i in range(fs.count)]
    return float(np.mean(shares)), float(np.max(shares))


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
                "ms_wall": 1000 * wall / len(chosen), "keyframes": len(chosen), "size": "", "seeded": 0, "restarts": 0,
                "p_moving": float("nan"), "p_static": float("nan")}
    finally:
        shutil.rmtree(work, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", default="moved_box,crowd")
    ap.add_argument("--sample", action="store_true", help="also the bundled sample_data/room_moved_box")
    ap.add_argument("--real", type=Path, action="append", default=[], metavar="DIR",
                    help="a TUM-layout folder with groundtruth.txt (repeatable)")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seeds", default="11", help="comma-separated generator seeds (tune on others)")
    ap.add_argument("--realism", default="0", help="comma-separated generator realism levels (0, 1, 2)")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "dlrecon_bench_track")
    ap.add_argument("--colmap-frames", type=int, default=50)
    ap.add_argument("--colmap-seconds", type=float, default=300)
    ap.add_argument("--no-colmap", action="store_true")
    ap.add_argument("--no-oracle", action="store_true", help="skip (d), the data set's labels")
    ap.add_argument("--paper", action="store_true", help="also (a0), the paper's P alone (oracle labels)")
    ap.add_argument("--depth", action="store_true", help="also (a) and (b) with the dataset depth as metric prior")
    ap.add_argument("--clean", action="store_true",
                    help="also (e), an oracle: the scene's clean plates (no movers, same camera effects), unweighted")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a track key for every dlrecon row (e.g. rolling_shutter=0.5; repeatable)")
    ap.add_argument("--rs", default="", help="comma-separated readouts: also (a) with track.rolling_shutter at each, estimate off ('est': track.rs_estimate=true; 'off': the estimate off at readout 0)")
    ap.add_argument("--rs-unweighted", action="store_true", help="... and (b) with each")
    ap.add_argument("--variant", action="append", default=[], metavar="KEY=VALUE[,KEY=VALUE]",
                    help="also (a) with these track keys on top of --set (an ablation beside the default; repeatable)")
    ap.add_argument("--variant-unweighted", action="store_true", help="... and (b) with each --variant's keys")
    args = ap.parse_args(argv)
    sets = tuple(args.set)
    readouts = [x if x in ("est", "off") else f"{float(x):g}" for x in args.rs.split(",") if x]

    scenes = []
    for level in [int(x) for x in args.realism.split(",") if x]:
        for seed in [int(x) for x in args.seeds.split(",") if x]:
            for preset in [p for p in args.presets.split(",") if p]:
                tag = f"{preset}_s{seed}_{args.frames}" + (f"_r{level}" if level else "")
                folder = args.cache / tag
                if not (folder / "rgb.txt").exists():
                    shutil.rmtree(folder, ignore_errors=True)
                    write_scene(folder, preset, 320, 240, args.frames, 15.0, seed, video=False,
                                effects=effects_for(level) if level else None)
                scenes.append((f"{preset} s{seed}" + (f" r{level}" if level else ""), folder, True))
    if args.sample:
        scenes.append(("sample", REPO / "sample_data" / "room_moved_box", True))
    for real in args.real:
        if not (real / "groundtruth.txt").is_file():
            ap.error(f"--real {real}: no groundtruth.txt there")
        scenes.append((real.name, real, False))

    print(machine_speed.line("before"), flush=True)
    rows = []
    for name, folder, generated in scenes:
        run = prepare(folder, args.cache / "runs" / name.replace(" ", "_"))
        fs = FrameSet(run / "ingest")
        labels = graph_labels(run, fs.count)
        gt = fs.ground_truth()[0]
        path = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
        share = mover_share(fs)
        if share is not None:
            print(f"{name}: movers cover {100 * share[0]:.1f}% of the pixels on average, {100 * share[1]:.1f}% at most",
                  flush=True)
        methods = [("(a) dlrecon", lambda: run_dlrecon(fs, labels, True, False, overrides=sets)),
                   ("(b) unweighted", lambda: run_dlrecon(fs, labels, False, False, overrides=sets))]
        for x in readouts:
            rs = sets + (("rs_estimate=true",) if x == "est" else ("rs_estimate=false",) if x == "off"
                         else ("rs_estimate=false", f"rolling_shutter={x}"))
            methods.append((f"(a) rs {x}", lambda rs=rs: run_dlrecon(fs, labels, True, False, overrides=rs)))
            if args.rs_unweighted:
                methods.append((f"(b) rs {x}", lambda rs=rs: run_dlrecon(fs, labels, False, False, overrides=rs)))
        for v in args.variant:
            keys = sets + tuple(x for x in v.split(",") if x)
            methods.append((f"(a) {v}", lambda keys=keys: run_dlrecon(fs, labels, True, False, overrides=keys)))
            if args.variant_unweighted:
                methods.append((f"(b) {v}", lambda keys=keys: run_dlrecon(fs, labels, False, False, overrides=keys)))
        if not args.no_colmap:
            methods.append(("(c) pycolmap SfM", lambda: run_colmap(fs, args.colmap_frames, args.colmap_seconds)))
        if generated and not args.no_oracle and fs.label(0) is not None:
            truth = [fs.label(i) for i in range(fs.count)]
            methods.append(("(d) oracle labels", lambda: run_dlrecon(fs, truth, True, False)))
            if args.paper:
                methods.append(("(a0) oracle, paper P", lambda: run_dlrecon(fs, truth, True, False, paper=True)))
        if generated and args.clean and clean_scene(folder) is not None:
            plates = prepare(clean_scene(folder), args.cache / "runs" / (name.replace(" ", "_") + "_clean"))
            cfs = FrameSet(plates / "ingest")
            methods.append(("(e) clean plates, no P", lambda: run_dlrecon(cfs, [None] * cfs.count, False, False)))
        if args.depth:
            methods += [("(a) + depth prior", lambda: run_dlrecon(fs, labels, True, True)),
                        ("(b) + depth prior", lambda: run_dlrecon(fs, labels, False, True))]
        for label, fn in methods:
            r = fn()
            rows.append((name, path, label, r))
            if r.get("rs_costs"):
                c0 = r["rs_costs"].get(0.0)
                print(f"{name:16s} {label:22s} readout estimate, summed cost relative to readout 0: " + "  ".join(
                    f"{c:g}: {v / c0:.4f}" if c0 else f"{c:g}: {v:.1f}" for c, v in r["rs_costs"].items()), flush=True)
            print(f"{name:16s} {label:22s} ATE {100 * r['ate']:7.2f} cm  posed {r['posed']:3d}/{r['frames']:3d}  "
                  f"{r['ms_cpu']:6.0f} ms/frame CPU {r['ms_wall']:6.0f} wall  kf {r['keyframes']:3d}  {r['size']:>7s}  "
                  f"seeded {r['seeded']} restarts {r['restarts']}  readout {r.get('readout', 0.0):g}  P mov {r['p_moving']:.2f} static {r['p_static']:.2f}",
                  flush=True)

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

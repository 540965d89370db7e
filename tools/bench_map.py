"""Benchmark of the map stage on generated scenes: the full method against the no-pruning ablation.

    python tools/bench_map.py [--path oracle|default] [--presets moved_box,walk] [--seed 5] [--frames 100]
                              [--width 320 --height 240] [--stride 4] [--work /tmp/bench_map] [--reference]
                              [--set map.key=value ...]

--path default: the user's path. `dlrecon process` on the scene's video (monocular: no depth, no poses, no labels
reach any stage; the stages ingest, precompute, track, map, refine with default settings), beside the same-seed
`static` preset through the same path (the "static ref" row, always on). The map scored is the static export
(refine/gaussians.npz, what `dlrecon export` writes), rendered at the keyframes' tracked poses. Extra columns:
"p>.5": Gaussians with p_i > 0.5 in the static export; "beyond %": the share of its Gaussians that no keyframe
has within 1.5x its farthest observed depth (its frustum, behind no far plane); "bbox x": the diagonal of the
Gaussian centres' box over that of the observed scene (every keyframe's BA depth back-projected). "inside %"
places the map in the ground truth's frame first (Sim(3) of the keyframe positions onto the true ones).
The movers' pixels now ("PSNR now"), by class (dlrecon/eval/behind_movers.py), shares of those pixels: "hole %": the
export renders alpha < 0.5 there; "ghost %": opaque, and nearer the frame's colour (the mover's) than the clean
plate's where the two differ; "unseen %" (ground truth, a diagnostic: the static scene's depth and the true poses):
the background point there is free of movers in no other keyframe, so no map can know it; "PSNR seen": "PSNR now"
over the rest, what a map can be asked to reach (the static ref row: the same pixels).

--path oracle (the default, a diagnostic): the track input is the ground truth (poses, depth, labels, and P_k = 0.95 on objects that moved since
the previous keyframe, else 0.05: dlrecon/scenes/oracle.py), so the figures measure mapping alone.
Per preset and variant it prints: clean-plate PSNR over all pixels and over the pixels that moving
objects cover at any time of the sequence (in each keyframe view), the share of the map's Gaussians whose
centres lie inside a moving object's volume at any time, model size, seconds per keyframe and per input frame.
"PSNR moving": pixels any moving object covers at any time (its surface projected into each keyframe view,
no occlusion test); "PSNR now": pixels the moving objects cover in that very frame (ground-truth labels);
"PSNR rest": the pixels no moving object ever covers (the map's quality where pruning cannot matter);
"PSNR moved": like "PSNR moving", but only over the pixels the transiently static objects (motion "moved": the
box that rests, is carried, rests again) ever cover: where the paper's object-level pruning claim lies;
"cov %": the share of the image that "PSNR moving" is taken over (a walker crossing the room covers half of it).
Every PSNR is the mean over keyframes of the PSNR over that keyframe's mask, against its clean plate.

--reference adds a row "static ref": the same command on the `static` preset of the same seed (the same room,
camera path and sensor noise, no moving objects at all; its frames equal the dynamic scene's clean plates),
scored on the dynamic scene's masks and clean plates. It is what a map can reach where nothing ever moved:
the ceiling for the full method's PSNR columns, whatever the pruning does.
"ms/frame" is wall time of the map stage per input frame, "cpu ms" its process CPU time per input frame.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import machine_speed  # noqa: E402  (tools/, beside this script)

from dlrecon.config import Config, apply_overrides  # noqa: E402
from dlrecon.eval.behind_movers import background_points, free_view_counts, render_classes  # noqa: E402
from dlrecon.eval.map_checks import seen_within_far_plane  # noqa: E402
from dlrecon.eval.renders import render_run_alpha  # noqa: E402
from dlrecon.eval.trajectory import align  # noqa: E402
from dlrecon.io.frames import FrameSet  # noqa: E402
from dlrecon.io.tum import read_trajectory  # noqa: E402
from dlrecon.mapping.cleanup import observed_bounds  # noqa: E402
from dlrecon.mapping.keyframes import load_inputs  # noqa: E402
from dlrecon.scenes import load_dynamic, points_inside_dynamic, write_scene  # noqa: E402
from dlrecon.scenes.oracle import write_oracle_precompute, write_oracle_track  # noqa: E402
from pipelines import ingest  # noqa: E402
from pipelines import map as map_stage  # noqa: E402
from pipelines.runner import RunFolder, Stage  # noqa: E402
from pipelines.stages import STAGES  # noqa: E402

VARIANTS = {"full": [], "no-pruning": ["map.use_pruning=false"]}


def _part_points(part: dict, n: int = 600) -> np.ndarray:
    """Points on the surface of one part of a moving object (world, metres)."""
    rng = np.random.default_rng(0)
    d = rng.normal(size=(n, 3))
    if part["shape"] == "ellipsoid":
        q = d / np.linalg.norm(d, axis=1, keepdims=True)
    else:  # box: push each direction onto the cube surface
        q = d / np.abs(d).max(axis=1, keepdims=True)
    T = np.asarray(part["T"], float)
    return (q * np.asarray(part["size"], float)) @ T[:3, :3].T + T[:3, 3]


def ever_covered(scene: Path, frames: FrameSet, view: int, step: int = 2, motions=("moving", "moved"),
                 pose: np.ndarray | None = None) -> np.ndarray:
    """[H, W] bool: pixels of keyframe `view` onto which the surface of an object whose motion is in `motions`
    projects at any time (no occlusion test: a conservative superset), dilated by two pixels. pose: the view's
    true camera-to-world (default: the run's ingested ground truth)."""
    dyn = load_dynamic(scene)
    pose = frames.ground_truth()[0][view] if pose is None else pose
    w2c = np.linalg.inv(pose)
    k = frames.intrinsics
    mask = np.zeros((frames.height, frames.width), np.uint8)
    for obj in dyn["objects"].values():
        if obj.get("motion") not in motions:
            continue
        for rec in obj["frames"][::step]:
            for part in rec["parts"]:
                p = _part_points(part) @ w2c[:3, :3].T + w2c[:3, 3]
                p = p[p[:, 2] > 0.05]
                u = np.round(k.fx * p[:, 0] / p[:, 2] + k.cx).astype(int)
                v = np.round(k.fy * p[:, 1] / p[:, 2] + k.cy).astype(int)
                ok = (u >= 0) & (u < frames.width) & (v >= 0) & (v < frames.height)
                mask[v[ok], u[ok]] = 1
    mask = cv2.dilate(mask, np.ones((5, 5), np.uint8))  # surface samples are sparse at close range
    return mask.astype(bool)


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    d = (a.astype(np.float64) - b.astype(np.float64)) / 255.0
    if mask is not None:
        d = d[mask]
    return float(-10 * np.log10(max(np.mean(d**2), 1e-12))) if d.size else float("nan")


def run_variant(scene: Path, work: Path, stride: int, overrides: list[str], p_moving: float) -> tuple[dict, float]:
    """Run the chain (oracle precompute and track) and the map stage; the manifest and the map stage's CPU seconds."""
    stages = [
        ingest.STAGE,
        Stage("precompute", ("ingest",), (), lambda ctx: write_oracle_precompute(ctx.inputs["ingest"], ctx.out)),
        Stage("track", ("ingest",), (), lambda ctx: write_oracle_track(ctx.inputs["ingest"], ctx.source, ctx.out, stride,
                                                                          p_moving=p_moving)),
        map_stage.STAGE,
    ]
    folder = RunFolder(work, stages)
    folder.create()
    folder.set_source(scene)
    cfg = apply_overrides(Config(), overrides)
    cpu = 0.0
    with folder.lock():
        for stage in stages:
            if stage.name == "map" or folder.state(stage.name, cfg).state != "done":
                c0 = time.process_time()
                manifest = folder.run_stage(stage, cfg)
                cpu = time.process_time() - c0
    return manifest, cpu


def run_default(video: Path, work: Path, overrides: list[str]) -> tuple[dict, float]:
    """`dlrecon process` up to refine (export only rewrites refine's map as files); the map manifest and the map
    stage's CPU seconds."""
    stages = [s for s in STAGES if s.name != "export"]
    folder = RunFolder(work, stages)
    folder.create()
    folder.set_source(video)
    cfg = apply_overrides(Config(), overrides)
    cpu, manifest = 0.0, None
    with folder.lock():
        for stage in stages:
            if stage.name in ("map", "refine") or folder.state(stage.name, cfg).state != "done":
                c0 = time.process_time()
                m = folder.run_stage(stage, cfg)
                if stage.name == "map":
                    manifest, cpu = m, time.process_time() - c0
    return manifest, cpu


def truth_frames(scene: Path) -> FrameSet:
    """The scene's ground truth (frames, clean plates, labels, depth, poses) as an ingest folder beside it, for
    scoring only."""
    truth_run = scene.parent / "truth"
    if not (truth_run / "ingest" / "frames.json").is_file():
        folder = RunFolder(truth_run, [ingest.STAGE])
        folder.create()
        folder.set_source(scene)
        with folder.lock():
            folder.run_stage(ingest.STAGE, Config())
    return FrameSet(truth_run / "ingest")


def unseen_behind(truth: FrameSet, static: FrameSet, keyframes: list[int]) -> dict[int, np.ndarray]:
    """{keyframe: [M] bool over its movers' pixels (ground-truth labels, in row-major order)}: the background point
    there (the static scene's depth, true pose) is free in no other keyframe (`free_view_counts`): ground truth, a
    diagnostic that no stage sees."""
    objects = truth.objects() or {}
    movers = [int(k) for k, v in objects.items() if v.get("motion") in ("moving", "moved")]
    poses = truth.ground_truth()[0]
    views = {f: (poses[f], static.depth(f), truth.depth(f), np.isin(truth.label(f), movers)) for f in keyframes}
    out = {}
    for f in keyframes:
        pts = background_points(views[f][1], poses[f], truth.intrinsics, views[f][3])
        out[f] = free_view_counts(pts, [v for j, v in views.items() if j != f], truth.intrinsics) == 0
    return out


def export_checks(run: Path, scene: Path, far_factor: float = 1.5) -> dict:
    """The static export against what the keyframes observed, and (aligned to the truth) the movers' volumes."""
    g = np.load(run / "refine" / "gaussians.npz")
    means = g["means"].astype(np.float64)
    inputs = load_inputs(run / "ingest", run / "precompute", run / "track", 0.5)
    intr = inputs.map_intrinsics
    seen = seen_within_far_plane(means, inputs.keyframes, intr, far_factor)
    lo, hi = observed_bounds(inputs.keyframes, intr)
    diag = float(np.linalg.norm(np.ptp(means, axis=0))) if len(means) else 0.0
    gt_stamps, gt_poses = read_trajectory(scene / "groundtruth.txt")
    est = np.load(run / "track" / "poses.npz")
    kfs = est["keyframes"]
    _, sim = align(est["poses"][kfs], gt_poses[kfs], "sim3")
    world = sim["scale"] * means @ sim["R"].T + sim["t"]
    return {"high_p": int((g["prob"] > 0.5).sum()), "beyond_share": float((~seen).mean()) if len(means) else 0.0,
            "bbox_ratio": diag / max(float(np.linalg.norm(hi - lo)), 1e-12),
            "inside_share": float(points_inside_dynamic(world, scene).mean()) if len(means) else 0.0,
            "colors_outside": float(((g["colors"] < 0) | (g["colors"] > 1)).any(1).mean()) if len(means) else 0.0}


def evaluate(scene: Path, run: Path, manifest: dict, cpu_s: float, covered: dict[int, np.ndarray],
             moved: dict[int, np.ndarray], truth: FrameSet | None = None, default_path: bool = False,
             unseen: dict[int, np.ndarray] | None = None) -> dict:
    """Scores of the map in `run`; `truth`: the frames whose clean plates and labels score it (default: the run's own).
    default_path: score the static export rendered at the tracked poses (else map/renders), with the classes of
    the movers' pixels now (`render_classes`; unseen: `unseen_behind`, for "unseen %" and "PSNR seen")."""
    frames = FrameSet(run / "ingest")
    truth = truth or frames
    objects = truth.objects() or {}
    movers = [int(k) for k, v in objects.items() if v.get("motion") in ("moving", "moved")]
    all_p, mov_p, now_p, rest_p, moved_p, share = [], [], [], [], [], []
    seen_p, classes = [], {"hole": [], "ghost": [], "unseen": []}
    renders = render_run_alpha(run, sorted(covered)) if default_path else {}
    for f, mask in covered.items():
        render = renders[f][0] if default_path else cv2.imread(str(run / "map" / "renders" / f"{f:06d}.png"))[:, :, ::-1]
        clean = truth.clean(f)
        all_p.append(psnr(render, clean))
        share.append(mask.mean())
        if mask.any():
            mov_p.append(psnr(render, clean, mask))
        if not mask.all():
            rest_p.append(psnr(render, clean, ~mask))
        if moved[f].any():
            moved_p.append(psnr(render, clean, moved[f]))
        now = np.isin(truth.label(f), movers)
        if now.any():
            now_p.append(psnr(render, clean, now))
            if default_path:
                for k, v in render_classes(render, renders[f][1], truth.rgb(f), clean, now).items():
                    classes[k].append(v)
            if unseen is not None:
                classes["unseen"].append(unseen[f])
                seen = now.copy()
                seen[now] = ~unseen[f]
                if seen.any():
                    seen_p.append(psnr(render, clean, seen))
    g = np.load(run / ("refine" if default_path else "map") / "gaussians.npz")
    extra = export_checks(run, scene) if default_path else \
        {"inside_share": float(points_inside_dynamic(g["means"], scene).mean())}
    s = manifest["summary"]
    extra.update({f"{k}_share": float(np.concatenate(v).mean()) if v else float("nan") for k, v in classes.items()})
    return {**extra,
        "psnr_clean_seen": float(np.mean(seen_p)) if seen_p else float("nan"),
        "psnr_clean": float(np.mean(all_p)),
        "psnr_clean_moving": float(np.mean(mov_p)) if mov_p else float("nan"),
        "psnr_clean_now": float(np.mean(now_p)) if now_p else float("nan"),
        "psnr_clean_rest": float(np.mean(rest_p)) if rest_p else float("nan"),
        "psnr_clean_moved": float(np.mean(moved_p)) if moved_p else float("nan"),
        "covered_share": float(np.mean(share)),
        "gaussians": int(len(g["means"])),
        "model_mb": (run / ("refine" if default_path else "map") / "gaussians.npz").stat().st_size / 2**20,
        "s_per_keyframe": manifest["wall_time_s"] / s["keyframes"],
        "ms_per_frame": 1000 * manifest["wall_time_s"] / frames.count,
        "cpu_ms_per_frame": 1000 * cpu_s / frames.count,
        "removed": s["dynamic_objects"],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--path", choices=("oracle", "default"), default="oracle",
                    help="oracle: ground truth as the track input (diagnostic); default: `dlrecon process` on the video")
    ap.add_argument("--presets", default="moved_box,walk")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--stride", type=int, default=4, help="oracle path: keyframe every n-th frame")
    ap.add_argument("--p-moving", type=float, default=0.95, help="oracle P_k on moving objects (a less sure tracker: lower)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_map"))
    ap.add_argument("--reference", action="store_true", help="also map the static preset of the same seed (the ceiling; "
                                                             "always on with --path default)")
    ap.add_argument("--ablation", action="store_true", help="--path default: also the no-pruning variant")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args(argv)
    default = args.path == "default"
    print(machine_speed.line("before"), flush=True)
    rows, reference = [], []
    size = f"{args.width}x{args.height}_{args.frames}_s{args.seed}"
    tag = "default" if default else f"p{args.p_moving:g}"
    variants = VARIANTS if not default or args.ablation else {"full": []}

    def run_one(scene: Path, run: Path, extra: list[str]) -> tuple[dict, float]:
        if default:
            return run_default(scene / "video.mp4", run, extra + args.overrides)
        return run_variant(scene, run, args.stride, extra + args.overrides, args.p_moving)

    for preset in args.presets.split(","):
        scene = args.work / f"{preset}_{size}" / "scene"
        if not scene.exists():
            write_scene(scene, preset, args.width, args.height, args.frames, 15.0, args.seed, video=default)
        covered = moved = frames = truth = unseen = None
        ref = args.work / f"static_{size}"
        if default:  # the scene's ground truth (clean plates, labels, poses) as an ingest folder, for scoring only
            truth = truth_frames(scene)
            if not (ref / "scene").exists():
                write_scene(ref / "scene", "static", args.width, args.height, args.frames, 15.0, args.seed, video=True)
        for name, extra in variants.items():
            run = scene.parent / f"run_{name}_{tag}"
            t0 = time.perf_counter()
            manifest, cpu = run_one(scene, run, extra)
            if covered is None:
                frames = truth or FrameSet(run / "ingest")
                kfs = np.load(run / "track" / "poses.npz")["keyframes"].tolist()
                covered = {f: ever_covered(scene, frames, f) for f in kfs}
                moved = {f: ever_covered(scene, frames, f, motions=("moved",)) for f in kfs}
                unseen = unseen_behind(truth, truth_frames(ref / "scene"), kfs) if default else None
            row = {"preset": preset, "variant": name,
                   **evaluate(scene, run, manifest, cpu, covered, moved, truth=truth, default_path=default, unseen=unseen)}
            row["wall_s"] = time.perf_counter() - t0
            rows.append(row)
            print(json.dumps(row), flush=True)
        if args.reference or default:
            if not (ref / "scene").exists():
                write_scene(ref / "scene", "static", args.width, args.height, args.frames, 15.0, args.seed, video=default)
            run = ref / f"run_full_{tag}"
            t0 = time.perf_counter()
            if not reference:  # one static map serves every preset of this seed
                reference.extend(run_one(ref / "scene", run, []))
            row = {"preset": preset, "variant": "static ref",
                   **evaluate(ref / "scene" if default else scene, run, *reference, covered, moved, truth=frames,
                              default_path=default, unseen=unseen)}
            row["wall_s"] = time.perf_counter() - t0
            rows.append(row)
            print(json.dumps(row), flush=True)
    print()
    if default:
        print(f"default path (dlrecon process on the video, monocular, no ground truth to any stage), static export "
              f"scored, {args.width}x{args.height}, {args.frames} frames, seed {args.seed}")
    else:
        print(f"map stage, GT poses/depth/labels/P as track input, {args.width}x{args.height}, {args.frames} frames, "
              f"keyframe every {args.stride}, seed {args.seed}, oracle P on movers {args.p_moving:g}")
    print(f"{'preset':<10}{'variant':<12}{'PSNR clean':>11}{'PSNR moving':>12}{'PSNR now':>9}{'PSNR rest':>10}"
          f"{'PSNR moved':>11}{'cov %':>6}{'inside %':>9}{'Gaussians':>10}{'MB':>7}{'s/kf':>7}{'ms/frame':>9}"
          f"{'cpu ms':>7}" + (f"{'p>.5':>6}{'beyond %':>9}{'bbox x':>7}{'hole %':>7}{'ghost %':>8}{'unseen %':>9}"
                              f"{'PSNR seen':>10}" if default else "") + "  removed")
    for r in rows:
        extra = (f"{r['high_p']:>6d}{100 * r['beyond_share']:>9.2f}{r['bbox_ratio']:>7.2f}{100 * r['hole_share']:>7.1f}"
                 f"{100 * r['ghost_share']:>8.1f}{100 * r['unseen_share']:>9.1f}{r['psnr_clean_seen']:>10.2f}") if default else ""
        print(f"{r['preset']:<10}{r['variant']:<12}{r['psnr_clean']:>11.2f}{r['psnr_clean_moving']:>12.2f}"
              f"{r['psnr_clean_now']:>9.2f}{r['psnr_clean_rest']:>10.2f}{r['psnr_clean_moved']:>11.2f}"
              f"{100 * r['covered_share']:>6.0f}{100 * r['inside_share']:>9.2f}{r['gaussians']:>10d}{r['model_mb']:>7.2f}"
              f"{r['s_per_keyframe']:>7.2f}{r['ms_per_frame']:>9.0f}{r['cpu_ms_per_frame']:>7.0f}{extra}  {r['removed']}")
    print(machine_speed.line("after"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

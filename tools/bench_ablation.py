"""The paper's Table 5 on the default path: each level of the dynamic probability against its own absence.

    python tools/bench_ablation.py [SCENE ...] [--presets moved_box,crowd,walk] [--seeds 21] [--frames 100]
        [--width 320 --height 240] [--real DIR ...] [--rows full,no-pixel,no-object,no-refine]
        [--work /tmp/bench_ablation] [--generate-arg=--realism=2 ...] [--json out.json]
        [--variant NAME=SECTION.KEY=VALUE[,SECTION.KEY=VALUE...] ...] [--set SECTION.KEY=VALUE ...]

Every row is `dlrecon process` on monocular input, as a user runs it: the scene's RGB frames and its
calibration, nothing else (a generated scene is handed over as a copy without depth, labels, clean plates
or objects), default settings but for the row's switches. `dlrecon eval RUN --gt SCENE` then scores the run
against the scene's ground truth: ATE after a Sim(3) alignment, PSNR / SSIM of the map against the input
frames, clean-plate PSNR over all pixels and over the pixels a moving object covers (and that split by the
objects' motion in the scene's objects.json: "moving" ones, e.g. walkers, and "moved" ones, e.g. a box put
down elsewhere, each scored by the same `evaluate_run` on a view of the scene that marks only that class
non-static), plus the share of the
exported static map's Gaussians (`export/map_3dgs.ply`, mapped into the ground-truth frame by the trajectory's
Sim(3) alignment) whose centres lie inside a moving or moved object's volume at any time, and wall time per
input frame over all stages.

Rows (the paper's Table 5; the presets in `dlrecon/config.py` PRESETS carry the same switches):
- `full`: the method;
- `no-pixel`: without pixel-level probability: P_k reaches neither the bundle adjustment's weights
  (`track.use_probability=false`) nor the map's loss (`map.use_pixel_probability=false`);
- `no-object`: without object-level probability: no pruning of objects from the map (`map.use_pruning=false`);
- `no-refine`: without semantic refinement (`refine.enabled=false`).
Real sequences (`--real`, any TUM-layout folder with groundtruth.txt, e.g. KITTI frames) give ATE only.
`--variant NAME=KEYS` adds a row: `paper-full` plus those `--set` overrides (e.g. the loop's orders,
`--variant purified=map.feedback_after_pruning=true`); `--set` applies to every row.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import machine_speed  # noqa: E402  (tools/, beside this script)

from dlrecon.config import PRESETS  # noqa: E402
from dlrecon.eval.report import MAX_DIFF_S, load_ground_truth  # noqa: E402
from dlrecon.eval.trajectory import umeyama  # noqa: E402
from dlrecon.io.tum import associate  # noqa: E402
from dlrecon.scenes import points_inside_dynamic  # noqa: E402

ROWS = ("full", "no-pixel", "no-object", "no-refine")
# what a user's monocular input holds of a generated scene: frames, their list and the lens
MONOCULAR_FILES = ("rgb", "rgb.txt", "calibration.json")


def monocular_copy(scene: Path, out: Path) -> Path:
    """A folder with only the scene's frames and calibration (copies), so no stage can see its ground truth."""
    if out.exists():
        return out
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name in MONOCULAR_FILES:
        src = scene / name
        if src.is_dir():
            shutil.copytree(src, tmp / name)
        elif src.is_file():
            shutil.copy2(src, tmp / name)
    tmp.rename(out)
    return out


def generate(preset: str, seed: int, frames: int, width: int, height: int, extra: list[str], cache: Path) -> Path:
    tag = "_".join([preset, f"s{seed}", f"{width}x{height}", f"f{frames}"] + [e.strip("-").replace("=", "") for e in extra])
    out = cache / tag
    if not (out / "groundtruth.txt").is_file():
        shutil.rmtree(out, ignore_errors=True)
        cmd = [sys.executable, str(REPO / "tools" / "make_scene.py"), str(out), "--preset", preset, "--frames", str(frames),
               "--width", str(width), "--height", str(height), "--seed", str(seed), *extra]
        subprocess.run(cmd, check=True, cwd=REPO, stdout=subprocess.DEVNULL)
    return out


def cli(*args: str, timeout: float = 3600) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "pipelines.cli", "-q", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout)


def inside_share(run: Path, scene: Path, alignment: str) -> float:
    """Share of the exported static map's Gaussians inside a moving or moved object (ground-truth frame)."""
    ply = run / "export" / "map_3dgs.ply"  # the static map in the run's own frame (map.ply is levelled, +Y up)
    if not ply.is_file() or not (scene / "dynamic_poses.json").is_file():
        return math.nan
    from plyfile import PlyData

    v = PlyData.read(str(ply))["vertex"]
    means = np.stack([v["x"], v["y"], v["z"]], 1).astype(float)
    if not len(means):
        return 0.0
    gt = load_ground_truth(run, scene)
    est = np.load(run / "track" / "poses.npz")
    ig, ie = associate(gt[0], np.asarray(est["timestamps"], float), MAX_DIFF_S)
    R, t, s = umeyama(np.asarray(est["poses"], float)[ie][:, :3, 3], gt[1][ig][:, :3, 3], alignment == "sim3")
    return float(points_inside_dynamic(s * means @ R.T + t, scene).mean())


def class_view(scene: Path, motion: str, cache: Path) -> Path | None:
    """A view of a generated scene (links to its files) whose objects.json marks only the objects of this
    motion class non-static; None when the scene has none of them."""
    table = json.loads((scene / "objects.json").read_text()) if (scene / "objects.json").is_file() else {}
    if not any(v.get("motion") == motion for v in table.values()):
        return None
    out = cache / f"{scene.name}.{motion}"
    if not out.is_dir():
        tmp = out.with_name(out.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for entry in scene.iterdir():
            if entry.name != "objects.json":
                (tmp / entry.name).symlink_to(entry.resolve())
        view = {k: {**v, "motion": v.get("motion") if v.get("motion") == motion else "static"} for k, v in table.items()}
        (tmp / "objects.json").write_text(json.dumps(view))
        tmp.rename(out)
    return out


PHASES = ("start", "carried", "end")  # a moved object at rest where it started, on its way, at rest where it ended


def moved_phases(scene: Path) -> dict[int, list[str]]:
    """{object id: the phase of each frame} for the scene's "moved" objects (dynamic_poses.json): "start" while
    its volume is where it was at the first frame, "end" once it is where it is at the last, "carried" between."""
    path = scene / "dynamic_poses.json"
    objects = json.loads(path.read_text()).get("objects", {}) if path.is_file() else {}
    out = {}
    for o, rec in objects.items():
        if rec.get("motion") != "moved":
            continue
        boxes = [np.asarray(f["aabb"], float) for f in rec["frames"]]
        out[int(o)] = ["start" if np.allclose(b, boxes[0], atol=1e-6) else "end" if np.allclose(b, boxes[-1], atol=1e-6)
                       else "carried" for b in boxes]
    return out


def phase_psnrs(frames: dict[int, np.ndarray], scene: Path) -> dict[str, float]:
    """Clean-plate PSNR over the moved objects' pixels (ground-truth labels) in the frames of each phase
    (`moved_phases`), frames: {frame index: uint8 RGB render}. Where the box ends, removing it is what the map
    gains; where it started, the map must paint what the box hid, seen only after the carry."""
    phases = moved_phases(scene)
    stems = [line.split()[1].rsplit("/", 1)[-1].rsplit(".", 1)[0] for line in (scene / "rgb.txt").read_text().splitlines()
             if line.strip() and not line.startswith("#")]
    sq, n = dict.fromkeys(PHASES, 0.0), dict.fromkeys(PHASES, 0)
    for f, render in sorted(frames.items()):
        label_path = scene / "labels" / f"{stems[f]}.png" if f < len(stems) else None
        clean_path = next(iter(sorted((scene / "clean").glob(f"{stems[f]}.*"))), None) if label_path else None
        if render is None or clean_path is None or not label_path.is_file():
            continue
        h, w = render.shape[:2]
        labels = cv2.resize(cv2.imread(str(label_path), cv2.IMREAD_UNCHANGED), (w, h), interpolation=cv2.INTER_NEAREST)
        clean = cv2.resize(cv2.cvtColor(cv2.imread(str(clean_path)), cv2.COLOR_BGR2RGB), (w, h), interpolation=cv2.INTER_AREA)
        diff = (render.astype(np.float64) - clean.astype(np.float64)) / 255.0
        for o, ph in phases.items():
            m = labels == o
            if f < len(ph) and m.any():
                sq[ph[f]] += float((diff[m] ** 2).sum())
                n[ph[f]] += int(m.sum()) * 3
    return {f"clean_psnr_moved_{p}_db": -10.0 * math.log10(max(sq[p] / n[p], 1e-12)) if n[p] else math.nan for p in PHASES}


def class_psnrs(run: Path, scene: Path, cache: Path) -> dict[str, float]:
    """Clean-plate PSNR over the pixels of the "moving" and of the "moved" objects, one class at a time, and over
    the moved objects' pixels by phase (`phase_psnrs`)."""
    from dlrecon.eval.renders import render_run
    from dlrecon.eval.report import evaluate_run

    frames = None
    out = {}
    for motion in ("moving", "moved"):
        view = class_view(scene, motion, cache)
        if view is None:
            out[f"clean_psnr_only_{motion}_db"] = math.nan
            continue
        frames = render_run(run) if frames is None else frames
        out[f"clean_psnr_only_{motion}_db"] = evaluate_run(run, view, renders=frames).get("clean_psnr_moving_db", math.nan)
    out.update(phase_psnrs(frames, scene) if frames is not None else {f"clean_psnr_moved_{p}_db": math.nan for p in PHASES})
    return out


def removed_static(run: Path, scene: Path) -> int | float:
    """How many of the objects the map removed (map/dynamic_objects.json) are static in the scene's ground truth:
    most of the pixels their id covers, over every frame the map's labels give, lie on no moving or moved object.
    A diagnostic that reads ground truth after the run; NaN without labels."""
    from dlrecon.io.artifacts import PrecomputeArtifact, SegmentArtifact

    removed = json.loads((run / "map" / "dynamic_objects.json").read_text()) if (run / "map" / "dynamic_objects.json").is_file() else []
    table = json.loads((scene / "objects.json").read_text()) if (scene / "objects.json").is_file() else {}
    if not removed or not (scene / "labels").is_dir():
        return 0 if not removed else math.nan
    seg = SegmentArtifact(run / "segment")
    ours = seg if seg.has_labels else PrecomputeArtifact(run / "precompute")
    moving = np.array(sorted(int(k) for k, v in table.items() if v.get("motion", "static") != "static"), np.int64)
    stems = [line.split()[1].rsplit("/", 1)[-1].rsplit(".", 1)[0] for line in (scene / "rgb.txt").read_text().splitlines()
             if line.strip() and not line.startswith("#")]
    ids = np.array([int(r["id"]) for r in removed], np.int64)
    on_mover, total = np.zeros(len(ids)), np.zeros(len(ids))
    for i, stem in enumerate(stems):
        lab = ours.labels(i)
        if lab is None:
            continue
        gt = cv2.imread(str(scene / "labels" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        if gt.shape != lab.shape:
            gt = cv2.resize(gt, lab.shape[::-1], interpolation=cv2.INTER_NEAREST)
        dyn = np.isin(gt, moving)
        for j, o in enumerate(ids):
            m = lab == o
            total[j] += m.sum()
            on_mover[j] += (m & dyn).sum()
    return int(((total > 0) & (on_mover <= 0.5 * total)).sum())


UPSTREAM = ("run.json", "config.yaml", "ingest", "precompute", "track")  # what a row may take from the full row
SHARED_SECTIONS = ("segment.", "map.", "refine.")  # rows that change only these (stages after track) take the full row's tracking


def shares_track(preset: str, overrides) -> bool:
    return all(o.startswith(SHARED_SECTIONS) for o in [*PRESETS[preset], *overrides])


def run_row(name: str, source: Path, gt: Path, work: Path, synthetic: bool, overrides: list[str] = (),
            extra: list[str] = (), preset: str | None = None, base: Path | None = None) -> dict:
    """One row; with `base` (the full row's run, same input and tracking config) a row whose switches are all
    map / refine keys starts from a copy of its ingest, precompute and track (the same files the row would
    make again), so only map, refine and export run, and ms/frame counts those."""
    run = work / name
    shutil.rmtree(run, ignore_errors=True)
    preset = preset or (f"paper-{name}" if name != "full" else "paper-full")
    shared = base is not None and (base / "track").is_dir() and shares_track(preset, extra)
    if shared:
        run.mkdir(parents=True)
        for entry in UPSTREAM:
            src = base / entry
            (shutil.copytree if src.is_dir() else shutil.copy2)(src, run / entry)
    t0 = time.perf_counter()
    overrides = [*overrides, *extra]
    sets = [a for o in overrides for a in ("--set", o)]
    proc = cli("process", str(source), "-o", str(run), "--preset", preset, *sets)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        return {"row": name, "error": (proc.stderr.strip().splitlines() or ["?"])[-1]}
    ev = cli("eval", str(run), "--gt", str(gt))
    result = json.loads((run / "eval.json").read_text()) if ev.returncode == 0 and (run / "eval.json").is_file() else {}
    frames = json.loads((run / "ingest" / "frames.json").read_text())
    count = len(frames.get("frames", frames.get("timestamps", []))) or 1
    row = {"row": name, "wall_s": wall, "shared_track": shared, "ms_per_frame": 1000 * wall / count, "frames": count,
           "ate_cm": 100 * result["ate_rmse_m"] if "ate_rmse_m" in result else math.nan,
           "ate_sd_cm": 100 * result["ate_std_m"] if "ate_std_m" in result else math.nan,
           "alignment": result.get("alignment", "-"), "overrides": list(overrides)}
    for key in ("psnr_db", "ssim", "clean_psnr_db", "clean_psnr_moving_db"):
        row[key] = result.get(key, math.nan)
    row.update(class_psnrs(run, gt, work.parent.parent / "views") if synthetic else
               {"clean_psnr_only_moving_db": math.nan, "clean_psnr_only_moved_db": math.nan,
                **{f"clean_psnr_moved_{p}_db": math.nan for p in PHASES}})
    row["inside_pct"] = 100 * inside_share(run, gt, result.get("alignment", "sim3")) if synthetic else math.nan
    summary = json.loads((run / "map" / "manifest.json").read_text()).get("summary", {})
    row["removed"] = summary.get("dynamic_objects", "-")
    row["removed_static"] = removed_static(run, gt) if synthetic else math.nan
    return row


def fmt(v, spec: str) -> str:
    return "-" if isinstance(v, float) and math.isnan(v) else format(v, spec)


def removed_cell(r: dict) -> str:
    n = len(r["removed"]) if isinstance(r.get("removed"), list) else r.get("removed", "-")
    return f"{n} ({fmt(r.get('removed_static', math.nan), 'd') if isinstance(r.get('removed_static'), int) else '-'})"


def table(scene: str, rows: list[dict]) -> str:
    head = ("| scene | row | ATE cm | ATE S.D. cm | PSNR dB | SSIM | clean PSNR dB | clean PSNR movers dB | "
            "moving only dB | moved only dB | moved start / carried / end dB | inside % | removed (static) | ms/frame |")
    lines = [head, "|" + "---|" * 14]
    for r in rows:
        if "error" in r:
            lines.append(f"| {scene} | {r['row']} | error: {r['error']} ||||||||||||")
            continue
        lines.append(f"| {scene} | {r['row']} | {fmt(r['ate_cm'], '.3f')} | {fmt(r['ate_sd_cm'], '.3f')} | "
                     f"{fmt(r['psnr_db'], '.2f')} | {fmt(r['ssim'], '.3f')} | {fmt(r['clean_psnr_db'], '.2f')} | "
                     f"{fmt(r['clean_psnr_moving_db'], '.2f')} | {fmt(r['clean_psnr_only_moving_db'], '.2f')} | "
                     f"{fmt(r['clean_psnr_only_moved_db'], '.2f')} | "
                     f"{' / '.join(fmt(r.get(f'clean_psnr_moved_{p}_db', math.nan), '.2f') for p in PHASES)} | {fmt(r['inside_pct'], '.2f')} | {removed_cell(r)} | {r['ms_per_frame']:.0f}{'*' if r.get('shared_track') else ''} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenes", nargs="*", type=Path, help="generated scene folders (ground truth inside)")
    ap.add_argument("--presets", default="", help="generate scenes of these presets (comma-separated)")
    ap.add_argument("--seeds", default="21", help="seeds of the generated scenes (held out from tuning)")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--generate-arg", action="append", default=[], metavar="ARG",
                    help="extra make_scene.py argument for generated scenes, e.g. --generate-arg=--realism=2")
    ap.add_argument("--real", action="append", default=[], type=Path, metavar="DIR", help="real TUM-layout sequence (ATE only)")
    ap.add_argument("--rows", default=",".join(ROWS))
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_ablation"))
    ap.add_argument("--json", type=Path, help="write every row here")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=OVERRIDES",
                    help="an extra row: paper-full plus comma-separated SECTION.KEY=VALUE overrides")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="an override for every row")
    ap.add_argument("--no-share", action="store_true",
                    help="every row runs all stages (default: map/refine-only rows reuse the full row's tracking)")
    args = ap.parse_args(argv)
    variants = {}
    for v in args.variant:
        name, _, keys = v.partition("=")
        if not name or not keys or name in ROWS:
            ap.error(f"--variant wants NAME=SECTION.KEY=VALUE[,...] with a new name, got {v!r}")
        variants[name] = [k for k in keys.split(",") if k]
    rows = [r for r in args.rows.split(",") if r]
    bad = [r for r in rows if r not in ROWS]
    if bad:
        ap.error(f"unknown rows {bad} (choose from {ROWS})")
    for r in rows:
        assert f"paper-{r}" in PRESETS, f"config has no preset paper-{r}"

    scenes: list[tuple[str, Path, Path, bool]] = []  # name, input, ground truth, synthetic
    for s in args.scenes:
        scenes.append((s.name, monocular_copy(s, args.work / "inputs" / s.name), s, True))
    for preset in [p for p in args.presets.split(",") if p]:
        for seed in [int(x) for x in args.seeds.split(",") if x]:
            s = generate(preset, seed, args.frames, args.width, args.height, args.generate_arg, args.work / "scenes")
            scenes.append((s.name, monocular_copy(s, args.work / "inputs" / s.name), s, True))
    for real in args.real:
        scenes.append((real.name, real, real, False))
    if not scenes:
        ap.error("no scenes: give scene folders, --presets or --real")

    print(machine_speed.line("before"), flush=True)
    everything = {}
    for name, source, gt, synthetic in scenes:
        out = []
        work = args.work / "runs" / name
        base = None
        for r in (["full"] if "full" in rows else []) + [r for r in rows if r != "full"]:
            out.append(run_row(r, source, gt, work, synthetic, args.overrides, base=base))
            base = work / "full" if r == "full" and not args.no_share and "error" not in out[-1] else base
            print(json.dumps({"scene": name, **out[-1]}), flush=True)
        for r, keys in variants.items():
            out.append(run_row(r, source, gt, work, synthetic, args.overrides, keys, "paper-full", base))
            print(json.dumps({"scene": name, **out[-1]}), flush=True)
        everything[name] = out
        print(table(name, out), flush=True)
    print(machine_speed.line("after"), flush=True)
    if args.json:
        args.json.write_text(json.dumps(everything, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Precompute benchmark: the monocular path first (no depth, default settings), per world and per object class,
against generator ground truth; then the same with ground-truth depth (a diagnostic); ms/frame of segmentation,
embedding and association at the scene's resolution (640x480 for the timing target).

    python tools/bench_precompute.py SCENE [SCENE ...] [--frames 60] [--embedder histogram mobilenet]
        [--onnx-model MODEL.onnx] [--onnx-shaped] [--stage] [--person] [--homography] [--table]

Per moving or moved object (objects.json motion != static), over the frames where it is visible (at least 0.1 %
of the image):
- "IoU": the mean over those frames of its best-matching segment's IoU (predicted id 0, the background, never
  matches);
- "dominant": the share of those frames in which its best-matching id is its most common best-matching id;
- "switches/100": changes of its best-matching id (IoU >= 0.3) between consecutive matched frames, per 100 frames;
- "static leak": the mean over frames of the share of the static scene's pixels that the ids holding the mover
  (its best-matching id, and any id whose pixels are mostly the mover's) hold, and the share of frames where
  that exceeds 5 % (the target: a label that holds a mover holds no more than 5 % of the static scene);
- "dominant id static": over all frames, the share of the pixels of its dominant id that lie on the static scene
  (an id that holds the box in some frames and the floor in others: the map prunes both with it).
Variants: "mono" = the stage's default without depth (no motion cue; --person adds the mediapipe person
channel); --homography adds the monocular path with the homography motion cue (precompute.motion=homography); "GT depth" = the default with the scene's depth (rigid cue), a diagnostic. The world is scene.json's
`world` (else "room"). --table prints markdown rows per world, variant and class, averaged over objects.

--after-track RUNS (issue 21): the path a video takes, on the keyframes the map reads. Each scene's video.mp4
(monocular: no depth, intrinsics guessed) goes through ingest, precompute and track with the defaults into
RUNS/SCENE (reused when complete); then on track's keyframes: "precompute (mono)" = that run's labels, "segment
(BA rigid cue)" = the segment pass (dlrecon/semantics/posed.py) on track's poses and BA depth, and "GT depth
(diagnostic)" = the precompute segmenter with the scene's depth run on every frame, scored on the keyframes.
Switches are then per 100 keyframes. --permanence / --change add the pass with segment.permanence / segment.change
on, beside the pass without it (their ablation) on the same tracked runs; --relink the pass with segment.change and
segment.relink on (its ablation: --change's row).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import types
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import machine_speed  # noqa: E402  (tools/, beside this script)

from dlrecon.allocator import keep_freed_memory  # noqa: E402
from dlrecon.config import PrecomputeConfig  # noqa: E402
from dlrecon.semantics.association import AssociationParams, Associator  # noqa: E402
from dlrecon.semantics.batch import make_embedder, make_segmenter  # noqa: E402
from dlrecon.semantics.instances import pack, segment_packed  # noqa: E402
from dlrecon.semantics.yolo import YoloSegmenter  # noqa: E402


def load(root: Path, n: int):
    rgbs = sorted((root / "rgb").iterdir())[:n]
    depths = sorted((root / "depth").iterdir())[:n]
    labels = sorted((root / "labels").iterdir())[:n]
    factor = json.loads((root / "calibration.json").read_text()).get("depth_factor", 5000)
    for r, d, l in zip(rgbs, depths, labels):
        yield (cv2.cvtColor(cv2.imread(str(r)), cv2.COLOR_BGR2RGB),
               cv2.imread(str(d), cv2.IMREAD_UNCHANGED).astype(np.float32) / factor,
               cv2.imread(str(l), cv2.IMREAD_UNCHANGED))


def evaluate(preds: list[np.ndarray], gts: list[np.ndarray], movers: dict[int, str]) -> dict[int, dict]:
    """Per mover id (movers: {gt id: class}): IoU, dominant, switches_per_100, leak, leak_frames (module
    docstring); preds and gts int id maps [H, W] per frame (pred 0 = background)."""
    best: dict[int, list] = {o: [] for o in movers}
    leak: dict[int, list] = {o: [] for o in movers}
    moving_ids = list(movers)
    held: list[tuple[np.ndarray, np.ndarray]] = []  # per frame: pixels of each predicted id, and its static ones
    for pred, gt in zip(preds, gts):
        p = pred.astype(np.int64); g = gt.astype(np.int64)
        n, m = int(p.max()) + 1, int(max(g.max(), max(moving_ids))) + 1
        joint = np.bincount(g.ravel() * n + p.ravel(), minlength=n * m).reshape(m, n)
        ga, pa = joint.sum(1), joint.sum(0)
        iou = joint / np.maximum(ga[:, None] + pa[None, :] - joint, 1)
        iou[:, 0] = 0
        static_rows = np.ones(m, bool)
        static_rows[moving_ids] = False
        static_rows[0] = True  # unlabelled ground truth counts as static scene
        static_px = joint[static_rows].sum(0)  # [n] static pixels per predicted id
        held.append((pa, static_px))
        for o in movers:
            if ga[o] < 0.001 * g.size:
                continue
            j = int(iou[o].argmax())
            best[o].append((iou[o, j], j))
            holders = {j} | {int(k) for k in np.flatnonzero(joint[o] > 0.5 * pa) if k > 0}
            holders.discard(0)
            leak[o].append(float(static_px[list(holders)].sum() / max(static_px.sum(), 1)) if holders else 0.0)
    out = {}
    for o, seq in best.items():
        if not seq:
            continue
        ids = [j for _, j in seq]
        dom = max(set(ids), key=ids.count)
        matched = [j for v, j in seq if v >= 0.3]
        switches = sum(a != b for a, b in zip(matched, matched[1:]))
        px = sum(float(pa[dom]) for pa, _ in held if dom < len(pa))
        static = sum(float(st[dom]) for _, st in held if dom < len(st))
        out[o] = {"class": movers[o], "iou": float(np.mean([v for v, _ in seq])), "dominant": ids.count(dom) / len(ids),
                  "switches_per_100": 100.0 * switches / len(preds), "leak": float(np.mean(leak[o])),
                  "leak_frames": float(np.mean(np.asarray(leak[o]) > 0.05)), "visible": len(seq),
                  "id_static": static / max(px, 1.0)}
    return out


def median_ms(fn, frames) -> float:
    times = []
    for f in frames:
        t = time.perf_counter()
        fn(f)
        times.append(time.perf_counter() - t)
    return 1000.0 * float(np.median(times))


def run_stage(scene: Path, frames: int) -> tuple[float, dict]:
    """Ingest the scene's first `frames` frames and run the precompute stage on them with its default
    configuration (worker processes and all): (wall seconds of the precompute stage, its summary)."""
    from dlrecon.config import Config
    from pipelines import ingest, precompute
    from pipelines.runner import RunFolder

    with tempfile.TemporaryDirectory() as tmp:
        folder = RunFolder(Path(tmp) / "run", [ingest.STAGE, precompute.STAGE])
        folder.create()
        folder.set_source(scene)
        cfg = Config()
        cfg.ingest.max_frames = frames
        with folder.lock():
            folder.run_stage(ingest.STAGE, cfg)
            t = time.perf_counter()
            manifest = folder.run_stage(precompute.STAGE, cfg)
            wall = time.perf_counter() - t
        return wall, manifest["summary"]


def shaped_yolo_model(path: Path) -> Path:
    """An untrained ONNX model with yolov8n-seg's outputs at 640x640 (8400 anchors, 80 classes, 32 prototypes
    at 160x160): twelve anchors score 0.9 on fixed boxes, the rest 0.01, so the segmenter decodes, suppresses
    and paints a realistic number of masks, and the timing is the adapter's own work beside a tiny network."""
    import torch

    class Shaped(torch.nn.Module):
        def __init__(self):
            super().__init__()
            g = torch.Generator().manual_seed(0)
            det = torch.full((4 + 80 + 32, 8400), 0.01)
            det[:4] = torch.rand(4, 8400, generator=g) * torch.tensor([[640.0], [640.0], [120.0], [120.0]])
            det[4 + 80:] = torch.randn(32, 8400, generator=g)
            for k in range(12):
                det[:4, k] = torch.tensor([60.0 + 45 * k, 120.0 + 30 * (k % 4), 80.0, 120.0])
                det[4 + k % 80, k] = 0.9
            self.register_buffer("det", det[None])
            self.register_buffer("protos", torch.randn(1, 32, 160, 160, generator=g))

        def forward(self, x):
            z = 0.0 * x.mean()
            return self.det + z, self.protos + z

    torch.onnx.export(Shaped().eval(), torch.rand(1, 3, 640, 640), str(path), input_names=["images"],
                      output_names=["output0", "output1"], dynamo=False, opset_version=17)
    return path


def tracked_run(scene: Path, runs: Path, frames: int) -> Path:
    """RUNS/SCENE with ingest (scene's video.mp4), precompute and track at their defaults (reused when done)."""
    from dlrecon.config import Config
    from pipelines import ingest, precompute, track
    from pipelines.runner import RunFolder

    stages = [ingest.STAGE, precompute.STAGE, track.STAGE]
    folder = RunFolder(runs / scene.name, stages)
    folder.create()
    folder.set_source(scene / "video.mp4")
    cfg = Config()
    cfg.ingest.max_frames = frames
    with folder.lock():
        for stage in stages:
            if folder.state(stage.name, cfg).state != "done":
                folder.run_stage(stage, cfg)
    return folder.path


def after_track(root: Path, runs: Path, frames: list, movers: dict, world: str, K: np.ndarray, n: int,
                gt_depth: bool, permanence: bool = False, change: bool = False, relink: bool = False) -> list[dict]:
    """The --after-track variants of one scene (module docstring): rows as main's."""
    from dlrecon.config import SegmentConfig
    from dlrecon.io.artifacts import PrecomputeArtifact, TrackArtifact
    from dlrecon.io.frames import FrameSet
    from dlrecon.semantics.posed import posed_params, segment_keyframes, track_intrinsics

    run = tracked_run(root, runs, n)
    fs, track, pre = FrameSet(run / "ingest"), TrackArtifact(run / "track"), PrecomputeArtifact(run / "precompute")
    traj = track.trajectory()
    kfs = [int(f) for f in traj.keyframes]
    gts = [frames[f][2] for f in kfs]
    t = time.perf_counter()
    ids, _, timing = segment_keyframes(fs, traj, track.depth, track_intrinsics(track, fs).K, PrecomputeConfig(),
                                       posed_params(SegmentConfig()))
    wall = time.perf_counter() - t
    variants = {"precompute (mono)": [pre.labels(f) for f in kfs], "segment (BA rigid cue)": [ids[f] for f in kfs]}
    extra = {}  # the pass again with one opt-in part on: its ablation is the row above, in the same run
    if permanence:
        extra["segment + permanence"] = (SegmentConfig(permanence=True), "permanence_ms_per_keyframe")
    if change:
        extra["segment + change"] = (SegmentConfig(change=True), "change_ms_per_keyframe")
    if relink:
        extra["segment + change + relink"] = (SegmentConfig(change=True, relink=True), "relink_ms_per_keyframe")
    for name, (cfg, part) in extra.items():
        t = time.perf_counter()
        more, _, more_timing = segment_keyframes(fs, traj, track.depth, track_intrinsics(track, fs).K,
                                                 PrecomputeConfig(), posed_params(cfg))
        print(f"  {name}: {1000 * (time.perf_counter() - t) / len(kfs):.0f} ms/keyframe "
              f"({more_timing[part]:.0f} of it {name.split()[-1]}) against {1000 * wall / len(kfs):.0f} "
              f"without, in the same run")
        variants[name] = [more[f] for f in kfs]
    if gt_depth:
        cfg = PrecomputeConfig()
        source = types.SimpleNamespace(count=len(frames), intrinsics=types.SimpleNamespace(K=K),
                                       rgb=lambda i: frames[i][0])
        seg, emb = make_segmenter(cfg, source, depth_kind="dataset"), make_embedder(cfg)
        assoc = Associator(AssociationParams(tau_sim=cfg.tau_sim, iou_weight=cfg.iou_weight, tau_reid=cfg.tau_reid,
                                             group_after=cfg.group_after, motion_group_after=cfg.motion_group_after))
        preds = []
        for i, (rgb, depth, _) in enumerate(frames[:fs.count]):
            p = segment_packed(seg, rgb, depth, i)
            preds.append(assoc.step(i, rgb, p.labels, p.classes, emb(rgb, p.labels, len(p)), p.moving)[p.labels])
        rename = assoc.renaming()
        variants["GT depth (diagnostic)"] = [rename[preds[f]] for f in kfs]
    print(f"  {len(kfs)} keyframes of {fs.count} frames; segment pass {1000 * wall / len(kfs):.0f} ms/keyframe "
          f"({timing['segment_ms_per_keyframe']:.0f} segmentation incl. flows, {timing['associate_ms_per_keyframe']:.0f} "
          f"embed + association), {1000 * wall / fs.count:.0f} ms per frame of the video")
    rows = []
    for name, preds in variants.items():
        per = evaluate(preds, gts, movers)
        print(f"  {name}")
        for o, r in per.items():
            print(f"    {r['class']:8s} #{o:<3d} IoU {r['iou']:.2f}  dominant {r['dominant']:.2f}  "
                  f"switches/100 kf {r['switches_per_100']:5.1f}  static leak {r['leak']:.3f} "
                  f"(> 5 %: {r['leak_frames']:.2f} of keyframes)  visible {r['visible']}  dominant id static "
                  f"{r['id_static']:.3f}")
            rows.append(dict(r, world=world, variant=name, scene=root.name, ms=1000 * wall / fs.count))
    return rows


def world_of(root: Path) -> str:
    return json.loads((root / "scene.json").read_text()).get("world", "room")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenes", nargs="+", type=Path)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--embedder", nargs="+", default=["histogram"], choices=("histogram", "mobilenet"),
                    help="appearance embedders to run each variant with (precompute.embedder)")
    ap.add_argument("--no-depth-diagnostic", action="store_true", help="skip the ground-truth-depth variant")
    ap.add_argument("--homography", action="store_true", help="also the monocular path with the homography motion cue")
    ap.add_argument("--person", action="store_true", help="precompute.person=auto (the mediapipe channel, when it imports)")
    ap.add_argument("--table", action="store_true", help="print markdown rows per world, variant and class")
    ap.add_argument("--onnx-model", type=Path, help="also time precompute.segmenter=onnx on this YOLOv8-seg model")
    ap.add_argument("--stage", action="store_true",
                    help="also run the precompute stage itself (ingest, then precompute with its defaults and worker "
                         "processes) on the first --frames frames, and print its wall ms per frame")
    ap.add_argument("--onnx-shaped", action="store_true",
                    help="also time the onnx segmenter's own work (letterbox, decoding, NMS, masks) on an untrained "
                         "model with yolov8n-seg's output shapes (needs the onnx test dependency)")
    ap.add_argument("--after-track", type=Path, metavar="RUNS",
                    help="the keyframe variants after track (module docstring), run folders under RUNS")
    ap.add_argument("--permanence", action="store_true",
                    help="with --after-track, also the pass with segment.permanence=true (kept objects)")
    ap.add_argument("--change", action="store_true",
                    help="with --after-track, also the pass with segment.change=true (the long-baseline change cue)")
    ap.add_argument("--relink", action="store_true",
                    help="with --after-track, also the pass with segment.change and segment.relink on (one id per moved "
                         "object over the clip), beside the pass with the change cue alone (--change)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    # as the stage's worker processes do, so that the timings here are theirs
    print(f"glibc keeps freed memory (dlrecon.allocator): {keep_freed_memory()}")
    print(machine_speed.line("before"), flush=True)
    onnx_models = [("onnx " + args.onnx_model.name, args.onnx_model)] if args.onnx_model else []
    if args.onnx_shaped:
        onnx_models.append(("onnx, yolov8n-seg shapes", shaped_yolo_model(Path(tempfile.mkdtemp()) / "shaped.onnx")))
    # (depth given to the segmenter): the monocular default first, ground-truth depth as a diagnostic
    variants = {"mono": (False, "auto")} if args.no_depth_diagnostic else {"mono": (False, "auto"), "GT depth": (True, "auto")}
    if args.homography:
        variants["mono, homography cue"] = (False, "homography")
    rows: list[dict] = []
    for root in args.scenes:
        frames = list(load(root, args.frames))
        objects = json.loads((root / "objects.json").read_text())
        movers = {int(k): v.get("class", "unknown") for k, v in objects.items() if v.get("motion") != "static"}
        h, w = frames[0][0].shape[:2]
        cal = json.loads((root / "calibration.json").read_text())
        K = np.array([[cal["fx"], 0, cal["cx"]], [0, cal["fy"], cal["cy"]], [0, 0, 1.0]])
        world = world_of(root)
        print(f"\n{root.name} (world {world}): {len(frames)} frames {w}x{h}")
        if args.stage:
            wall, summary = run_stage(root, args.frames)
            print(f"  {'precompute stage':24s} {1000 * wall / summary['frames']:6.1f} ms/frame wall over "
                  f"{summary['frames']} frames ({summary['workers']} workers, segmenter {summary['segmenter']}, "
                  f"depth {summary['depth']}; in the workers {summary['segment_ms_per_frame']:.0f} ms/frame "
                  f"segmentation, {summary['associate_ms_per_frame']:.0f} ms/frame association)", flush=True)
        for name, model in onnx_models:
            seg = YoloSegmenter(str(model))
            print(f"  {name:24s} segment {median_ms(lambda f: pack(seg(f[0]), f[0].shape[:2]), frames):6.1f} ms/frame")
        if args.after_track:
            rows += after_track(root, args.after_track, frames, movers, world, K, args.frames,
                                not args.no_depth_diagnostic, args.permanence, args.change, args.relink)
            continue
        source = types.SimpleNamespace(count=len(frames), intrinsics=types.SimpleNamespace(K=K),
                                       rgb=lambda i: frames[i][0])
        for variant, (use_depth, motion) in variants.items():
            for embedder in args.embedder:
                cfg = PrecomputeConfig(embedder=embedder, person="auto" if args.person else "off", motion=motion)
                seg = make_segmenter(cfg, source, depth_kind="dataset" if use_depth else "none")
                emb = make_embedder(cfg)
                assoc = Associator(AssociationParams(tau_sim=cfg.tau_sim, iou_weight=cfg.iou_weight,
                                                     tau_reid=cfg.tau_reid, group_after=cfg.group_after,
                                                     motion_group_after=cfg.motion_group_after))
                preds, t_seg, t_emb, t_assoc = [], [], [], []
                for i, (rgb, depth, _) in enumerate(frames):
                    t = time.perf_counter()
                    p = segment_packed(seg, rgb, depth if use_depth else None, i)
                    t_seg.append(time.perf_counter() - t)
                    t = time.perf_counter()
                    e = emb(rgb, p.labels, len(p))
                    t_emb.append(time.perf_counter() - t)
                    t = time.perf_counter()
                    lut = assoc.step(i, rgb, p.labels, p.classes, e, p.moving)
                    t_assoc.append(time.perf_counter() - t)
                    preds.append(lut[p.labels])
                rename = assoc.renaming()  # parts grouped later: renamed in every frame, as the stage does
                preds = [rename[p] for p in preds]
                classes = {int(k): assoc.tracks[int(k)].cls for k in np.unique(np.concatenate([np.unique(q) for q in preds])) if k}
                per = evaluate(preds, [f[2] for f in frames], movers)
                label = variant if len(args.embedder) == 1 else f"{variant}, {embedder}"
                print(f"  {label:36s} segment {1000 * np.median(t_seg):6.1f} ms/frame  embed {1000 * np.median(t_emb):5.1f}  "
                      f"associate {1000 * np.median(t_assoc):5.1f}  objects {len(classes)} "
                      f"(person {sum(c == 'person' for c in classes.values())})", flush=True)
                for o, r in per.items():
                    print(f"    {r['class']:8s} #{o:<3d} IoU {r['iou']:.2f}  dominant {r['dominant']:.2f}  "
                          f"switches/100 {r['switches_per_100']:5.1f}  static leak {r['leak']:.3f} "
                          f"(> 5 %: {r['leak_frames']:.2f} of frames)  visible {r['visible']}  dominant id static "
                          f"{r['id_static']:.3f}")
                    rows.append(dict(r, world=world, variant=label, scene=root.name,
                                     ms=1000 * (np.median(t_seg) + np.median(t_emb) + np.median(t_assoc))))
    if args.table and rows:
        print("\n| world | variant | class | objects | IoU | dominant | switches/100 | static leak | frames leak > 5 % | "
              "dominant id static |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for key in sorted({(r["world"], r["variant"], r["class"]) for r in rows}, key=lambda k: (k[0], k[1] not in ("mono", "precompute (mono)"), k[2])):
            sel = [r for r in rows if (r["world"], r["variant"], r["class"]) == key]
            mean = lambda f: float(np.mean([r[f] for r in sel]))
            print(f"| {key[0]} | {key[1]} | {key[2]} | {len(sel)} | {mean('iou'):.2f} (min {min(r['iou'] for r in sel):.2f}) | "
                  f"{mean('dominant'):.2f} | {mean('switches_per_100'):.1f} | {mean('leak'):.3f} | {mean('leak_frames'):.2f} | "
                  f"{mean('id_static'):.3f} |")
    print(machine_speed.line("after"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

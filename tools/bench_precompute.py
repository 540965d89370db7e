"""Precompute benchmark: ms/frame of each segmenter, embedder and of association at the scene's resolution (640x480
recommended), and against generator ground truth the mean IoU of matched objects and id switches per 100 frames.

    python tools/bench_precompute.py SCENE [SCENE ...] [--frames 40] [--homography] [--embedder histogram mobilenet]
        [--onnx-model MODEL.onnx] [--onnx-shaped]

Segmenters timed: graph (the default; with depth and the rigid motion cue, without the cue, colour only),
dataset (the scene's label maps as instances), onnx on a user's model (--onnx-model) or on an untrained
model with yolov8n-seg's shapes (--onnx-shaped: the adapter's own cost). person needs mediapipe, which
pins numpy<2 and so is not in this environment.

SCENE is a folder written by tools/make_scene.py. Matching: for each ground-truth object in each frame (at least
0.1 % of the image), the predicted id with the largest IoU; "mean IoU" averages those. An id switch is a change of
an object's matched id (IoU >= 0.3) between consecutive frames where it is matched. "person main id": for each
person, the share of its frames whose most common predicted id (over the person's pixels) is the person's most
common one overall (1.0 = one id through the sequence), averaged over persons; "person ids": the number of
distinct ids that are a person's most common one in some frame, and "changes": how often that id changes from one
frame to the next, per 100 frames (both averaged over persons; 1 and 0 for a walker that keeps one id).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dlrecon.allocator import keep_freed_memory  # noqa: E402
from dlrecon.config import PrecomputeConfig  # noqa: E402
from dlrecon.semantics.association import AssociationParams, Associator  # noqa: E402
from dlrecon.semantics.batch import make_embedder  # noqa: E402
from dlrecon.semantics.graph import GraphParams, GraphSegmenter  # noqa: E402
from dlrecon.semantics.instances import Instance, pack, segment_packed  # noqa: E402
from dlrecon.semantics.yolo import YoloSegmenter  # noqa: E402

import machine_speed  # noqa: E402  (tools/, beside this script)


def load(root: Path, n: int):
    rgbs = sorted((root / "rgb").iterdir())[:n]
    depths = sorted((root / "depth").iterdir())[:n]
    labels = sorted((root / "labels").iterdir())[:n]
    factor = json.loads((root / "calibration.json").read_text()).get("depth_factor", 5000)
    for r, d, l in zip(rgbs, depths, labels):
        yield (cv2.cvtColor(cv2.imread(str(r)), cv2.COLOR_BGR2RGB),
               cv2.imread(str(d), cv2.IMREAD_UNCHANGED).astype(np.float32) / factor,
               cv2.imread(str(l), cv2.IMREAD_UNCHANGED))


def evaluate(preds: list[np.ndarray], gts: list[np.ndarray], moving: set[int], persons: set[int] = frozenset()) -> dict:
    ious, ious_mov, switches, last, dominant = [], [], 0, {}, {}
    for pred, gt in zip(preds, gts):
        p = pred.astype(np.int64); g = gt.astype(np.int64)
        for o in persons:
            inside = p[g == o]
            if inside.size >= 200:
                dominant.setdefault(o, []).append(int(np.bincount(inside).argmax()))
        n, m = int(p.max()) + 1, int(g.max()) + 1
        joint = np.bincount(g.ravel() * n + p.ravel(), minlength=n * m).reshape(m, n)
        ga, pa = joint.sum(1), joint.sum(0)
        iou = joint / np.maximum(ga[:, None] + pa[None, :] - joint, 1)
        iou[:, 0] = 0
        for o in range(1, m):
            if ga[o] < 0.001 * g.size:
                continue
            j = int(iou[o].argmax())
            ious.append(iou[o, j])
            if o in moving:
                ious_mov.append(iou[o, j])
            if iou[o, j] >= 0.3:
                if o in last and last[o] != j:
                    switches += 1
                last[o] = j
    main = [max(d.count(v) for v in set(d)) / len(d) for d in dominant.values()]
    nan = float("nan")
    return {"miou": float(np.mean(ious)), "miou_moving": float(np.mean(ious_mov)) if ious_mov else nan,
            "switches_per_100": 100.0 * switches / len(preds), "person_main": float(np.mean(main)) if main else nan,
            "person_ids": float(np.mean([len(set(d)) for d in dominant.values()])) if dominant else nan,
            "person_changes": float(np.mean([100.0 * sum(a != b for a, b in zip(d, d[1:])) / len(preds)
                                             for d in dominant.values()])) if dominant else nan}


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
    from pipelines import ingest
    from pipelines import precompute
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenes", nargs="+", type=Path)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--homography", action="store_true", help="also run the colour-only path with the homography motion cue")
    ap.add_argument("--embedder", nargs="+", default=["histogram"], choices=("histogram", "mobilenet"),
                    help="appearance embedders to run each variant with (precompute.embedder)")
    ap.add_argument("--onnx-model", type=Path, help="also time precompute.segmenter=onnx on this YOLOv8-seg model")
    ap.add_argument("--stage", action="store_true",
                    help="also run the precompute stage itself (ingest, then precompute with its defaults and worker "
                         "processes) on the first --frames frames, and print its wall ms per frame")
    ap.add_argument("--onnx-shaped", action="store_true",
                    help="also time the onnx segmenter's own work (letterbox, decoding, NMS, masks) on an untrained "
                         "model with yolov8n-seg's output shapes (needs the onnx test dependency)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    # as the stage's worker processes do, so that the timings here are theirs
    print(f"glibc keeps freed memory (dlrecon.allocator): {keep_freed_memory()}")
    print(machine_speed.line("before"), flush=True)
    onnx_models = [("onnx " + args.onnx_model.name, args.onnx_model)] if args.onnx_model else []
    if args.onnx_shaped:
        onnx_models.append(("onnx, yolov8n-seg shapes", shaped_yolo_model(Path(tempfile.mkdtemp()) / "shaped.onnx")))
    # (depth, motion cue): the stage's default with depth is the rigid cue; without depth, no cue
    variants = {"graph rgb+depth (default)": (True, "rigid"), "graph rgb+depth, no motion": (True, None),
                "graph rgb (default)": (False, None)}
    if args.homography:
        variants["graph rgb+homography"] = (False, "homography")
    for root in args.scenes:
        frames = list(load(root, args.frames))
        objects = json.loads((root / "objects.json").read_text())
        moving = {int(k) for k, v in objects.items() if v.get("motion") != "static"}
        persons = {int(k) for k, v in objects.items() if v.get("class") == "person"}
        h, w = frames[0][0].shape[:2]
        cal = json.loads((root / "calibration.json").read_text())
        K = np.array([[cal["fx"], 0, cal["cx"]], [0, cal["fy"], cal["cy"]], [0, 0, 1.0]])
        print(f"\n{root.name}: {len(frames)} frames {w}x{h}")
        # the dataset reader: ids as given (the reference the others are scored against)
        ref = evaluate([f[2] for f in frames], [f[2] for f in frames], moving)
        t_dataset = median_ms(lambda f: pack([Instance(f[2] == i, "unknown", 1.0) for i in np.unique(f[2]) if i > 0],
                                             f[2].shape), frames)
        if args.stage:
            wall, summary = run_stage(root, args.frames)
            print(f"  {'precompute stage':24s} {1000 * wall / summary['frames']:6.1f} ms/frame wall over "
                  f"{summary['frames']} frames ({summary['workers']} workers, segmenter {summary['segmenter']}, "
                  f"depth {summary['depth']}; in the workers {summary['segment_ms_per_frame']:.0f} ms/frame "
                  f"segmentation, {summary['associate_ms_per_frame']:.0f} ms/frame association)", flush=True)
        print(f"  {'dataset labels':24s} miou {ref['miou']:.3f}  (reference)  segment {t_dataset:6.1f} ms/frame")
        for name, model in onnx_models:
            seg = YoloSegmenter(str(model))
            print(f"  {name:24s} segment {median_ms(lambda f: pack(seg(f[0]), f[0].shape[:2]), frames):6.1f} ms/frame")
        runs = [(f"{name}, {e}" if len(args.embedder) > 1 else name, v, e)
                for name, v in variants.items() for e in args.embedder]
        width = max(28, *(len(r[0]) for r in runs))
        for name, (use_depth, motion), embedder in runs:
            nxt = (lambda i: frames[i + 1 if i + 1 < len(frames) else i - 1][0]) if motion else None
            seg = GraphSegmenter(GraphParams(), nxt, K if motion == "rigid" else None)
            emb = make_embedder(PrecomputeConfig(embedder=embedder))
            assoc = Associator(AssociationParams())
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
            r = evaluate(preds, [f[2] for f in frames], moving, persons)
            print(f"  {name:{width}s} segment {1000 * np.median(t_seg):6.1f} ms/frame  embed {1000 * np.median(t_emb):6.1f}  "
                  f"associate {1000 * np.median(t_assoc):5.1f} ms/frame  miou {r['miou']:.3f}  moving {r['miou_moving']:.3f}  id switches/100 frames "
                  f"{r['switches_per_100']:.1f}  person main id {r['person_main']:.2f}  person ids {r['person_ids']:.1f}  "
                  f"changes/100 frames {r['person_changes']:.0f}  objects {assoc.next_id - 1}")
    print(machine_speed.line("after"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

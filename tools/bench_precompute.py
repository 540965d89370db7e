"""Precompute benchmark: ms/frame of each segmenter, embedder and of association at the scene's resolution (640x480
recommended), and against generator ground truth the mean IoU of matched objects and id switches per 100 frames.

    python tools/bench_precompute.py SCENE [SCENE ...] [--frames 40] [--homography] [--embedder histogram mobilenet]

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
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dlrecon.config import PrecomputeConfig  # noqa: E402
from dlrecon.semantics.association import AssociationParams, Associator  # noqa: E402
from dlrecon.semantics.batch import make_embedder  # noqa: E402
from dlrecon.semantics.graph import GraphParams, GraphSegmenter  # noqa: E402
from dlrecon.semantics.instances import pack  # noqa: E402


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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenes", nargs="+", type=Path)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--homography", action="store_true", help="also run the colour-only path with the homography motion cue")
    ap.add_argument("--embedder", nargs="+", default=["histogram"], choices=("histogram", "mobilenet"),
                    help="appearance embedders to run each variant with (precompute.embedder)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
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
        print(f"  {'dataset labels':24s} miou {ref['miou']:.3f}  (reference)")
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
                p = pack(seg(rgb, depth if use_depth else None, i), rgb.shape[:2])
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
    return 0


if __name__ == "__main__":
    sys.exit(main())

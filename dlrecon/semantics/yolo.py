"""A user's instance segmentation model in the YOLOv8-seg ONNX export layout, run through onnxruntime.

Layout (what the common YOLOv8/YOLO11 `-seg` exports produce):
- input [1, 3, S, S] float RGB in [0, 1], the frame letterboxed (aspect kept, centred, padded with grey 114);
- output0 [1, 4 + nc + nm, A]: per anchor a box (cx, cy, w, h in input pixels), nc class scores in [0, 1] and nm
  mask coefficients;
- output1 [1, nm, mh, mw]: mask prototypes; an instance mask is sigmoid(coefficients . prototypes), cropped to
  its box.
Class names come from the model's metadata (`names`, e.g. "{0: 'person', 1: 'car'}") or from a text file with
one name per line; without either, class k is called "class_k".
"""

from __future__ import annotations

import ast
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from dlrecon.errors import DlreconError
from dlrecon.models.onnx import OnnxModel
from dlrecon.semantics.instances import Instance

OPTION = "precompute.segmenter_model"


def read_class_names(path: str | Path, option: str = "precompute.class_names") -> list[str]:
    """One class name per line (blank lines and '#' comments skipped)."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise DlreconError(f"{option}: file not found: {path}")
    names = [ln.strip() for ln in path.read_text().splitlines() if ln.strip() and not ln.strip().startswith("#")]
    if not names:
        raise DlreconError(f"{option}: {path} holds no class names")
    return names


def names_from_metadata(meta: dict[str, str]) -> Optional[list[str]]:
    """Class names from the `names` metadata entry (a dict {index: name} or a list, as Python literal)."""
    raw = meta.get("names")
    if raw is None:
        return None
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        return None
    if isinstance(value, dict):
        return [str(value[k]) for k in sorted(value)]
    if isinstance(value, (list, tuple)):
        return [str(v) for v in value]
    return None


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float) -> list[int]:
    """Greedy non-maximum suppression; boxes [N, 4] x0 y0 x1 y1 -> kept indices, best first."""
    order = np.argsort(-scores)
    area = (boxes[:, 2] - boxes[:, 0]).clip(0) * (boxes[:, 3] - boxes[:, 1]).clip(0)
    keep = []
    while len(order):
        i = order[0]
        keep.append(int(i))
        rest = order[1:]
        xx0 = np.maximum(boxes[i, 0], boxes[rest, 0])
        yy0 = np.maximum(boxes[i, 1], boxes[rest, 1])
        xx1 = np.minimum(boxes[i, 2], boxes[rest, 2])
        yy1 = np.minimum(boxes[i, 3], boxes[rest, 3])
        inter = (xx1 - xx0).clip(0) * (yy1 - yy0).clip(0)
        order = rest[inter / (area[i] + area[rest] - inter + 1e-9) <= iou]
    return keep


def letterbox(rgb: np.ndarray, size: int) -> tuple[np.ndarray, float, tuple[int, int]]:
    """Resize rgb [H, W, 3] into a size x size grey canvas, centred -> (canvas, scale, (pad_x, pad_y))."""
    H, W = rgb.shape[:2]
    r = min(size / H, size / W)
    w, h = max(1, round(W * r)), max(1, round(H * r))
    canvas = np.full((size, size, 3), 114, np.uint8)
    px, py = (size - w) // 2, (size - h) // 2
    canvas[py:py + h, px:px + w] = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_LINEAR)
    return canvas, r, (px, py)


class YoloSegmenter:
    """Instances from a YOLOv8-seg-layout ONNX model (see the module docstring)."""

    def __init__(self, model_path: Optional[str], class_names: Optional[str] = None, score_threshold: float = 0.25,
                 nms_iou: float = 0.45, input_size: int = 640, threads: int = 1):
        self.model = OnnxModel(model_path, OPTION, threads)
        outs = self.model.outputs
        ranks = sorted(len(o.shape) for o in outs)
        if len(outs) < 2 or ranks[:2] != [3, 4]:
            raise DlreconError(f"{OPTION}: {self.model.path.name} does not have the YOLOv8-seg outputs "
                               f"(detections [1, 4+nc+nm, A] and prototypes [1, nm, mh, mw]); it has "
                               + ", ".join(f"{o.name} {o.shape}" for o in outs))
        fixed = self.model.fixed_hw()
        self.size = fixed[0] if fixed else input_size
        self.names = read_class_names(class_names) if class_names else names_from_metadata(self.model.metadata())
        self.score_threshold = score_threshold
        self.nms_iou = nms_iou

    def class_name(self, k: int) -> str:
        if self.names is None:
            return f"class_{k}"
        if k >= len(self.names):
            raise DlreconError(f"precompute.class_names: the model predicts class {k} but only "
                               f"{len(self.names)} names are given")
        return self.names[k]

    def __call__(self, rgb: np.ndarray, depth: Optional[np.ndarray] = None, index: int = 0) -> list[Instance]:
        H, W = rgb.shape[:2]
        canvas, r, (px, py) = letterbox(rgb, self.size)
        outs = self.model.run(canvas.transpose(2, 0, 1)[None].astype(np.float32) / 255.0)
        det = next(o for o in outs if o.ndim == 3)[0]     # [4 + nc + nm, A]
        protos = next(o for o in outs if o.ndim == 4)[0]  # [nm, mh, mw]
        nm, mh, mw = protos.shape
        nc = det.shape[0] - 4 - nm
        if nc < 1:
            raise DlreconError(f"{OPTION}: detections have {det.shape[0]} rows, too few for 4 box values, "
                               f"class scores and {nm} mask coefficients")
        det = det.T
        cls_scores = det[:, 4:4 + nc]
        cls = cls_scores.argmax(1)
        score = cls_scores[np.arange(len(det)), cls]
        keep = score >= self.score_threshold
        if not keep.any():
            return []
        det, cls, score = det[keep], cls[keep], score[keep]
        cx, cy, bw, bh = det[:, 0], det[:, 1], det[:, 2], det[:, 3]
        boxes = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], 1)
        out: list[Instance] = []
        kept = []
        for c in np.unique(cls):  # class-wise suppression, as the exports' reference post-processing does
            idx = np.nonzero(cls == c)[0]
            kept += [idx[i] for i in nms(boxes[idx], score[idx], self.nms_iou)]
        coeffs = det[kept, 4 + nc:]
        masks = 1.0 / (1.0 + np.exp(-(coeffs @ protos.reshape(nm, -1)))).reshape(-1, mh, mw)
        sx, sy = mw / self.size, mh / self.size
        # the part of the prototype grid that covers the frame (not the letterbox padding)
        x0, y0 = px * sx, py * sy
        x1, y1 = (px + W * r) * sx, (py + H * r) * sy
        for j, k in enumerate(kept):
            m = masks[j]
            bx0, by0, bx1, by1 = boxes[k]
            crop = np.zeros_like(m, bool)
            crop[max(0, int(np.floor(by0 * sy))):max(0, int(np.ceil(by1 * sy))),
                 max(0, int(np.floor(bx0 * sx))):max(0, int(np.ceil(bx1 * sx)))] = True
            m = np.where(crop, m, 0.0).astype(np.float32)
            roi = m[int(round(y0)):max(int(round(y0)) + 1, int(round(y1))), int(round(x0)):max(int(round(x0)) + 1, int(round(x1)))]
            full = cv2.resize(roi, (W, H), interpolation=cv2.INTER_LINEAR) > 0.5
            # crop again at frame resolution: the prototype grid is coarse
            fx0, fy0 = (bx0 - px) / r, (by0 - py) / r
            fx1, fy1 = (bx1 - px) / r, (by1 - py) / r
            box_mask = np.zeros((H, W), bool)
            box_mask[max(0, int(fy0)):max(0, int(np.ceil(fy1))), max(0, int(fx0)):max(0, int(np.ceil(fx1)))] = True
            full &= box_mask
            if full.any():
                out.append(Instance(full, self.class_name(int(cls[k])), float(score[k])))
        return out

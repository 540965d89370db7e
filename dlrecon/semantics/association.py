"""Temporal association: per-frame instances -> object ids that stay the same through the video.

For frame t, the previous frame's id map is warped into frame t by dense optical flow (OpenCV DIS, computed
from t back to t-1, so the warp is a backward lookup). Each new mask is scored against the tracked objects of
the same class in view:

    score = iou_weight * IoU(mask, warped object) + (1 - iou_weight) * appearance similarity

and the best pairs above tau_sim (one-to-one, best first) keep their id. A leftover mask that lies mostly
inside an object already matched (a fragment of it, as an over-segmenting default segmenter produces) joins
it when the same score, with containment instead of IoU, passes tau_sim. Any other leftover is compared by
appearance with the gallery of objects out of view; above tau_reid it gets that id back (re-entry), else a
new id.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import cv2
import numpy as np

from dlrecon.semantics.embedding import similarity


@dataclass
class Track:
    id: int
    cls: str
    embedding: np.ndarray          # [D] unit
    first_frame: int
    last_frame: int
    frames: int = 1


@dataclass
class AssociationParams:
    tau_sim: float = 0.7       # tau_sim: fused score to inherit an id
    iou_weight: float = 0.5    # share of IoU in the fused score
    tau_reid: float = 0.9      # appearance similarity for an object out of view to get its id back
    contain: float = 0.8       # share of a fragment inside a matched object for it to join (with the score test)
    embedding_momentum: float = 0.7  # an object's embedding keeps this share of its past on each update
    long_side: int = 160       # working size of flow and overlaps, pixels


class Associator:
    """Feed frames in order with `step`; read `tracks` afterwards."""

    def __init__(self, params: AssociationParams = AssociationParams()):
        self.p = params
        self.tracks: dict[int, Track] = {}
        self.next_id = 1
        self._prev_gray: Optional[np.ndarray] = None
        self._prev_ids: Optional[np.ndarray] = None
        self._dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)

    def _small(self, shape: tuple[int, int]) -> tuple[int, int]:
        H, W = shape
        s = min(1.0, self.p.long_side / max(H, W))
        return max(1, round(W * s)), max(1, round(H * s))

    def warp_previous(self, gray: np.ndarray) -> Optional[np.ndarray]:
        """The previous id map warped into the current frame, int64 [h, w] at the working size, or None."""
        if self._prev_ids is None:
            return None
        flow = self._dis.calc(gray, self._prev_gray, None)  # current -> previous
        h, w = gray.shape
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        warped = cv2.remap(self._prev_ids.astype(np.float32), gx + flow[..., 0], gy + flow[..., 1],
                           cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return warped.astype(np.int64)

    def _new_track(self, index: int, cls: str, emb: np.ndarray) -> int:
        tid = self.next_id
        self.next_id += 1
        self.tracks[tid] = Track(tid, cls, emb.copy(), index, index, 0)
        return tid

    def step(self, index: int, rgb: np.ndarray, labels: np.ndarray, classes: list[str],
             embeddings: np.ndarray) -> np.ndarray:
        """Assign ids to frame `index`'s instances.

        rgb uint8 [H, W, 3]; labels uint16 [H, W] (k = instance k-1, 0 = none); classes [N]; embeddings [N, D].
        Returns lut int64 [N + 1]: object id of each local label (lut[0] = 0).
        """
        n = len(classes)
        size = self._small(labels.shape)
        gray = cv2.cvtColor(cv2.resize(rgb, size, interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)
        local = cv2.resize(labels, size, interpolation=cv2.INTER_NEAREST).astype(np.int64)
        pred = self.warp_previous(gray)
        lut = np.zeros(n + 1, np.int64)
        matched_new = np.zeros(n + 1, bool)

        in_view: list[int] = []
        if pred is not None and n:
            in_view = [int(i) for i in np.unique(pred) if i > 0 and int(i) in self.tracks]
        if in_view:
            col = np.zeros(int(pred.max()) + 1, np.int64)
            col[in_view] = np.arange(1, len(in_view) + 1)
            m = len(in_view) + 1
            joint = np.bincount(local.ravel() * m + col[pred].ravel(), minlength=(n + 1) * m).reshape(n + 1, m)
            inter = joint[1:, 1:].astype(np.float64)                  # [n, M]
            area_new = joint[1:].sum(1, keepdims=True).astype(np.float64)
            area_old = joint[:, 1:].sum(0, keepdims=True).astype(np.float64)
            iou = inter / np.maximum(area_new + area_old - inter, 1)
            contain = inter / np.maximum(area_new, 1)
            track_emb = np.stack([self.tracks[t].embedding for t in in_view])
            sim = similarity(embeddings, track_emb)
            same = np.array([[c == self.tracks[t].cls for t in in_view] for c in classes], bool)
            w = self.p.iou_weight
            score = np.where(same, w * iou + (1 - w) * sim, -1.0)
            used = set()
            for flat in np.argsort(-score, axis=None):
                k, j = divmod(int(flat), len(in_view))
                if score[k, j] < self.p.tau_sim:
                    break
                if matched_new[k + 1] or j in used:
                    continue
                lut[k + 1] = in_view[j]
                matched_new[k + 1] = True
                used.add(j)
            frag = np.where(same & (contain >= self.p.contain), w * contain + (1 - w) * sim, -1.0)
            for k in range(n):
                if not matched_new[k + 1]:
                    j = int(frag[k].argmax())
                    if frag[k, j] >= self.p.tau_sim:
                        lut[k + 1] = in_view[j]
                        matched_new[k + 1] = True

        gallery = [t for t in self.tracks if t not in set(in_view)]
        taken = set(int(v) for v in lut[1:] if v)
        if gallery and not matched_new[1:].all():
            g_emb = np.stack([self.tracks[t].embedding for t in gallery])
            g_sim = similarity(embeddings, g_emb)
            for k in np.argsort(-g_sim.max(1)):
                if matched_new[k + 1]:
                    continue
                ok = [j for j in np.argsort(-g_sim[k]) if gallery[j] not in taken
                      and self.tracks[gallery[j]].cls == classes[k] and g_sim[k, j] >= self.p.tau_reid]
                if ok:
                    lut[k + 1] = gallery[ok[0]]
                    matched_new[k + 1] = True
                    taken.add(gallery[ok[0]])
        for k in range(n):
            if not matched_new[k + 1]:
                lut[k + 1] = self._new_track(index, classes[k], embeddings[k])

        # update the objects seen: embedding from their largest piece
        areas = np.bincount(local.ravel(), minlength=n + 1)
        best_piece: dict[int, int] = {}
        for k in range(n):
            tid = int(lut[k + 1])
            if tid not in best_piece or areas[k + 1] > areas[best_piece[tid] + 1]:
                best_piece[tid] = k
        mom = self.p.embedding_momentum
        for tid, k in best_piece.items():
            t = self.tracks[tid]
            if t.frames > 0:
                e = mom * t.embedding + (1 - mom) * embeddings[k]
                t.embedding = e / max(np.linalg.norm(e), 1e-12)
            t.last_frame = index
            t.frames += 1
        self._prev_gray = gray
        self._prev_ids = lut[local]
        return lut

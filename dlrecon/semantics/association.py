"""Temporal association: per-frame instances -> object ids that stay the same through the video.

For frame t, the previous frame's id map is warped into frame t by dense optical flow (OpenCV DIS, computed
from t back to t-1, so the warp is a backward lookup). Each new mask is scored against the tracked objects of
the same class in view:

    score = iou_weight * IoU(mask, warped object) + (1 - iou_weight) * appearance similarity

and the best pairs above tau_sim (one-to-one, best first) keep their id. An over-segmenting default segmenter
cuts objects into parts that split and re-join from frame to frame (a walker's legs and torso), so two more
rules follow, with the same score test but a share of containment in place of IoU:
- merge: a leftover mask that covers most of an in-view object left unmatched (the parts of the previous
  frame grew together) takes the id of the one it covers most; geometry weighs more (`part_iou_weight`),
  since the grown mask's colours differ from any one part's;
- fragment: a leftover mask that lies mostly inside one in-view object (a part that split off) joins it;
  appearance weighs as in the first test (`fragment_iou_weight`), or a box merged into its shelf for one
  frame would stay the shelf's for good.
Any other leftover is compared by appearance with the gallery of objects out of view; above tau_reid it gets
that id back (re-entry), else a new id.

Parts that the segmenter shows as one region in `group_after` frames (one mask covering most of each) are one
object from then on: their ids are grouped under the oldest one (`root`), an object's appearance is the best
match over its parts', and `aliases()` gives the renaming for the frames labelled before the grouping.
When the segmenter says which share of each mask moves against the camera (the graph segmenter's motion cue),
two more grouping rules use it, since a walker's torso, legs and head keep apart in colour frame after frame:
two small objects that both move, share a boundary and move alike (mean flows within `comoving_flow`) in
`motion_group_after` frames are grouped, and two that both moved in the frame before are grouped after
`moving_group_after` frames of the covering rule above.
Parts at rest (`overlap_only` classes: the change cue's parts, dlrecon/semantics/change.py) keep an id only where
they overlap it and still look as it first did (`still_sim`), and never come back by appearance alone: a floor
patch that changed looks like any other, and the floor where a box will be put down is one with the box on it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from dlrecon.flow.dis import DisFlow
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
    contain: float = 0.65      # share of a part inside an object for it to join (fragment rule)
    cover: float = 0.7         # share of an object inside a mask for the mask to take its id (merge rule)
    part_iou_weight: float = 0.8  # share of the containment in the fused score of the merge rule
    fragment_iou_weight: float = 0.5  # ... and of the fragment rule (appearance counts more: see above)
    group_after: int = 2       # frames in which one mask covers two objects before they are grouped as one
    group_cover: float = 0.8   # share of each object that mask must cover
    group_max_area: float = 0.1  # only objects smaller than this share of the image are grouped (parts, not walls)
    motion_group_after: int = 3  # frames in which two adjacent objects are both seen moving before they are one object
    moving_group_after: int = 1  # ... when both were seen moving in the frame before
    comoving_flow: float = 1.0  # ... and whose mean flows differ by less than this, pixels at long_side (not two walkers)
    moving_share: float = 0.5  # share of a mask's pixels the segmenter saw moving for the mask to count as moving
    embedding_momentum: float = 0.7  # an object's embedding keeps this share of its past on each update
    long_side: int = 160       # working size of flow and overlaps, pixels
    flow_preset: str = "medium"  # DIS preset of the warp (dlrecon.flow.dis)
    overlap_only: tuple[str, ...] = ()  # classes of parts at rest (change.CHANGED): they keep an id only where they
    # overlap its warped object, never by appearance alone (a floor patch that changed looks like any other) ...
    still_sim: float = 0.7     # ... and look like it (the floor where a box will be put down, then the box on it)


class Associator:
    """Feed frames in order with `step`; read `tracks` afterwards."""

    def __init__(self, params: AssociationParams = AssociationParams()):
        self.p = params
        self.tracks: dict[int, Track] = {}
        self.next_id = 1
        self._prev_gray: Optional[np.ndarray] = None
        self._prev_ids: Optional[np.ndarray] = None
        self._parent: dict[int, int] = {}            # part id -> the id it was grouped under
        self._members: dict[int, list[int]] = {}     # root id -> its part ids (itself first)
        self._comerged: dict[tuple[int, int], int] = {}
        self._comoving: dict[tuple[int, int], int] = {}
        self._moving: set[int] = set()               # objects seen moving in the previous frame
        self._last_flow: Optional[np.ndarray] = None  # this frame's flow to the previous one, at the working size
        self._flow = DisFlow(self.p.flow_preset)

    def root(self, tid: int) -> int:
        """The object id that part `tid` belongs to (itself unless grouped)."""
        while tid in self._parent:
            tid = self._parent[tid]
        return tid

    def aliases(self) -> dict[int, int]:
        """{part id: object id} for every id grouped under another one."""
        return {t: self.root(t) for t in self._parent}

    def renaming(self) -> np.ndarray:
        """int64 [next_id]: the object id of every id handed out so far (0 -> 0), to rename earlier frames."""
        lut = np.arange(self.next_id, dtype=np.int64)
        for part, obj in self.aliases().items():
            lut[part] = obj
        return lut

    def _group(self, a: int, b: int) -> None:
        ra, rb = self.root(a), self.root(b)
        if ra == rb:
            return
        keep, gone = min(ra, rb), max(ra, rb)  # the older id stays
        self._parent[gone] = keep
        self._members.setdefault(keep, [keep]).extend(self._members.pop(gone, [gone]))

    def _note_merges(self, covered: np.ndarray, same: np.ndarray, in_view: list[int], small: np.ndarray) -> None:
        """Count the frames in which one mask covers two small objects (small: bool [M]); group them after
        `group_after`."""
        for k in range(covered.shape[0]):
            js = np.nonzero(same[k] & small & (covered[k] >= self.p.group_cover))[0]
            for x in range(len(js)):
                for y in range(x + 1, len(js)):
                    pair = (min(in_view[js[x]], in_view[js[y]]), max(in_view[js[x]], in_view[js[y]]))
                    self._comerged[pair] = c = self._comerged.get(pair, 0) + 1
                    moving = pair[0] in self._moving and pair[1] in self._moving
                    if c >= (self.p.moving_group_after if moving else self.p.group_after):
                        self._group(*pair)

    def _note_comoving(self, ids: np.ndarray, moving_obj: set[int]) -> None:
        """Count the frames in which two objects that both move share a boundary in the id map ids int [h, w]
        and move alike (mean flow to the previous frame within `comoving_flow`); group them after
        `motion_group_after` (a walker's torso and legs, which colour keeps apart)."""
        if len(moving_obj) < 2:
            return
        mean_flow = None
        if self._last_flow is not None:
            flat = ids.ravel()
            count = np.maximum(np.bincount(flat), 1)
            mean_flow = np.stack([np.bincount(flat, self._last_flow[..., c].ravel()) / count for c in range(2)], 1)
        pairs = set()
        for a, b in ((ids[:, :-1], ids[:, 1:]), (ids[:-1], ids[1:])):
            diff = a != b
            for x, y in set(zip(a[diff].tolist(), b[diff].tolist())):
                if x in moving_obj and y in moving_obj:
                    if mean_flow is None or np.linalg.norm(mean_flow[x] - mean_flow[y]) < self.p.comoving_flow:
                        pairs.add((min(x, y), max(x, y)))
        for pair in pairs:
            self._comoving[pair] = c = self._comoving.get(pair, 0) + 1
            if c >= self.p.motion_group_after:
                self._group(*pair)

    def _small(self, shape: tuple[int, int]) -> tuple[int, int]:
        H, W = shape
        s = min(1.0, self.p.long_side / max(H, W))
        return max(1, round(W * s)), max(1, round(H * s))

    def warp_previous(self, gray: np.ndarray) -> Optional[np.ndarray]:
        """The previous id map warped into the current frame, int64 [h, w] at the working size, or None."""
        if self._prev_ids is None:
            return None
        flow = self._flow(gray, self._prev_gray)  # current -> previous
        self._last_flow = flow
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
             embeddings: np.ndarray, moving: Optional[list[float]] = None) -> np.ndarray:
        """Assign ids to frame `index`'s instances.

        rgb uint8 [H, W, 3]; labels uint16 [H, W] (k = instance k-1, 0 = none); classes [N]; embeddings [N, D];
        moving [N] (optional) the share of each instance's pixels the segmenter saw moving.
        Returns lut int64 [N + 1]: object id of each local label (lut[0] = 0).
        """
        n = len(classes)
        gray, local = self._working_images(rgb, labels)
        pred = self.warp_previous(gray)
        lut = np.zeros(n + 1, np.int64)
        matched = np.zeros(n + 1, bool)
        in_view = self._in_view(pred, n)
        if in_view:   # the objects in view: best matches, then the merge and fragment rules
            cand = self._candidates(local, pred, in_view, classes, embeddings)
            used = self._match(cand, lut, matched)
            covered = self._merge(cand, used, lut, matched)
            self._note_merges(covered, cand.same, in_view, cand.area_old[0] < self.p.group_max_area * local.size)
            self._fragments(cand, lut, matched)
        self._reidentify(in_view, classes, embeddings, lut, matched)
        for k in range(n):
            if not matched[k + 1]:
                lut[k + 1] = self._new_track(index, classes[k], embeddings[k])
        part_of = lut.copy()                                        # the part each mask updates
        lut[1:] = [self.root(int(t)) for t in lut[1:]]
        if moving is not None and n:
            self._group_moving(lut, local, moving)
        self._update_parts(index, local, part_of, embeddings)
        self._prev_gray = gray
        self._prev_ids = lut[local]
        return lut

    # ----- the phases of `step`
    def _working_images(self, rgb: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The frame's grey image uint8 [h, w] and its labels int64 [h, w] at the working size."""
        size = self._small(labels.shape)
        gray = cv2.cvtColor(cv2.resize(rgb, size, interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)
        local = cv2.resize(labels, size, interpolation=cv2.INTER_NEAREST).astype(np.int64)
        return gray, local

    def _in_view(self, pred: Optional[np.ndarray], n: int) -> list[int]:
        """The tracked ids the warped previous id map shows (none without new masks or a previous frame)."""
        if pred is None or not n:
            return []
        return [int(i) for i in np.unique(pred) if i > 0 and int(i) in self.tracks]

    def _candidates(self, local: np.ndarray, pred: np.ndarray, in_view: list[int], classes: list[str],
                    embeddings: np.ndarray) -> "_Candidates":
        """Overlaps, appearance and class agreement of the n new masks (local [h, w]) with the M objects in
        view of the warped id map pred [h, w]."""
        n = len(classes)
        col = np.zeros(int(pred.max()) + 1, np.int64)
        col[in_view] = np.arange(1, len(in_view) + 1)
        m = len(in_view) + 1
        joint = np.bincount(local.ravel() * m + col[pred].ravel(), minlength=(n + 1) * m).reshape(n + 1, m)
        inter = joint[1:, 1:].astype(np.float64)                  # [n, M]
        area_new = joint[1:].sum(1, keepdims=True).astype(np.float64)
        area_old = joint[:, 1:].sum(0, keepdims=True).astype(np.float64)
        parts = [self._members.get(t, [t]) for t in in_view]
        owner = np.repeat(np.arange(len(in_view)), [len(m) for m in parts])
        flat_parts = np.asarray([q for m in parts for q in m], np.int64)
        part_sim = similarity(embeddings, np.stack([self.tracks[q].embedding for q in flat_parts]))
        sim = np.zeros((n, len(in_view)), part_sim.dtype)
        best_part = np.tile(np.asarray(in_view, np.int64), (n, 1))
        for c in range(part_sim.shape[1]):                      # an object looks like its best-matching part
            better = part_sim[:, c] > sim[:, owner[c]]
            sim[better, owner[c]] = part_sim[better, c]
            best_part[better, owner[c]] = flat_parts[c]
        same = np.array([[c == self.tracks[t].cls for t in in_view] for c in classes], bool)
        still = np.array([c in self.p.overlap_only for c in classes], bool)
        same[still] &= (inter[still] > 0) & (sim[still] >= self.p.still_sim)
        return _Candidates(in_view, inter, area_new, area_old, sim, best_part, same)

    def _match(self, cand: "_Candidates", lut: np.ndarray, matched: np.ndarray) -> set[int]:
        """The first test: best pairs of fused score (IoU and appearance) above tau_sim, one to one, best first.
        Writes lut and matched [n + 1]; returns the objects (columns) taken."""
        iou = cand.inter / np.maximum(cand.area_new + cand.area_old - cand.inter, 1)
        w = self.p.iou_weight
        score = np.where(cand.same, w * iou + (1 - w) * cand.sim, -1.0)
        used = set()
        for flat in np.argsort(-score, axis=None):
            k, j = divmod(int(flat), len(cand.in_view))
            if score[k, j] < self.p.tau_sim:
                break
            if matched[k + 1] or j in used:
                continue
            lut[k + 1] = cand.best_part[k, j]
            matched[k + 1] = True
            used.add(j)
        return used

    def _merge(self, cand: "_Candidates", used: set[int], lut: np.ndarray, matched: np.ndarray) -> np.ndarray:
        """The merge rule: a leftover mask, largest first, that covers most of an object left unmatched takes
        the id of the one it covers most. Returns the share of each object inside each mask [n, M]."""
        wp = self.p.part_iou_weight
        covered = cand.inter / np.maximum(cand.area_old, 1)       # share of each object inside each mask
        merge = np.where(cand.same & (covered >= self.p.cover), wp * covered + (1 - wp) * cand.sim, -1.0)
        merge[:, sorted(used)] = -1.0
        for k in np.argsort(-cand.area_new[:, 0]):               # largest masks first
            if matched[k + 1]:
                continue
            ok = np.nonzero(merge[k] >= self.p.tau_sim)[0]
            if len(ok):
                j = int(ok[np.argmax(cand.inter[k, ok])])
                lut[k + 1] = cand.best_part[k, j]
                matched[k + 1] = True
                used.add(j)
                merge[:, j] = -1.0
        return covered

    def _fragments(self, cand: "_Candidates", lut: np.ndarray, matched: np.ndarray) -> None:
        """The fragment rule: a leftover mask that lies mostly inside one object joins it."""
        contain = cand.inter / np.maximum(cand.area_new, 1)
        wf = self.p.fragment_iou_weight
        frag = np.where(cand.same & (contain >= self.p.contain), wf * contain + (1 - wf) * cand.sim, -1.0)
        for k in range(len(frag)):
            if not matched[k + 1]:
                j = int(frag[k].argmax())
                if frag[k, j] >= self.p.tau_sim:
                    lut[k + 1] = cand.best_part[k, j]
                    matched[k + 1] = True

    def _reidentify(self, in_view: list[int], classes: list[str], embeddings: np.ndarray, lut: np.ndarray,
                    matched: np.ndarray) -> None:
        """Re-entry: a leftover mask whose appearance matches an object out of view above tau_reid (same
        class, best first, each object once) gets that id back."""
        gallery = [t for t in self.tracks if self.root(t) not in set(in_view)]
        taken = set(int(v) for v in lut[1:] if v)
        if not gallery or matched[1:].all():
            return
        g_emb = np.stack([self.tracks[t].embedding for t in gallery])
        g_sim = similarity(embeddings, g_emb)
        for k in np.argsort(-g_sim.max(1)):
            if matched[k + 1]:
                continue
            if classes[k] in self.p.overlap_only:
                continue
            ok = [j for j in np.argsort(-g_sim[k]) if gallery[j] not in taken
                  and self.tracks[gallery[j]].cls == classes[k] and g_sim[k, j] >= self.p.tau_reid]
            if ok:
                lut[k + 1] = gallery[ok[0]]
                matched[k + 1] = True
                taken.add(gallery[ok[0]])

    def _group_moving(self, lut: np.ndarray, local: np.ndarray, moving: list[float]) -> None:
        """The motion cue: the small objects seen moving this frame are noted, adjacent ones that move alike
        counted (`_note_comoving`), and lut [n + 1] renamed to the groups' roots (in place)."""
        n = len(lut) - 1
        ids = lut[local]
        area = np.bincount(ids.ravel(), minlength=int(lut.max()) + 1)
        small = self.p.group_max_area * ids.size
        self._moving = {int(lut[k + 1]) for k in range(n)
                        if moving[k] > self.p.moving_share and area[lut[k + 1]] < small}
        self._note_comoving(ids, self._moving)
        lut[1:] = [self.root(int(t)) for t in lut[1:]]

    def _update_parts(self, index: int, local: np.ndarray, part_of: np.ndarray, embeddings: np.ndarray) -> None:
        """The parts seen in frame `index` (part_of [n + 1]: the part each mask updates): embedding moved
        towards that of their largest piece (`embedding_momentum`), last frame and frame count."""
        n = len(part_of) - 1
        areas = np.bincount(local.ravel(), minlength=n + 1)
        best_piece: dict[int, int] = {}
        for k in range(n):
            tid = int(part_of[k + 1])
            if tid not in best_piece or areas[k + 1] > areas[best_piece[tid] + 1]:
                best_piece[tid] = k
        mom = self.p.embedding_momentum
        for tid, k in best_piece.items():
            t = self.tracks[tid]
            if t.frames > 0 and t.cls not in self.p.overlap_only:  # a part at rest keeps its first look (still_sim)
                e = mom * t.embedding + (1 - mom) * embeddings[k]
                t.embedding = e / max(np.linalg.norm(e), 1e-12)
            t.last_frame = index
            t.frames += 1


@dataclass
class _Candidates:
    """One frame's n new masks against the M tracked objects in view (`Associator._candidates`)."""

    in_view: list[int]          # [M] object ids
    inter: np.ndarray           # [n, M] pixels in common (working size)
    area_new: np.ndarray        # [n, 1] pixels of each mask
    area_old: np.ndarray        # [1, M] pixels of each warped object
    sim: np.ndarray             # [n, M] appearance similarity to each object's best-matching part
    best_part: np.ndarray       # [n, M] int64: that part's id (the id a match hands on)
    same: np.ndarray            # [n, M] bool: same class

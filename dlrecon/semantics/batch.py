"""Precompute over a whole ingest folder: per-frame segmentation (+ depth, + embeddings) in worker processes,
then sequential association into ids stable over time; writes the `precompute/` artifact of docs/ARTIFACTS.md.
"""

from __future__ import annotations

import contextlib
import contextvars
import importlib.machinery
import logging
import multiprocessing as mp
import os
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator, Optional, Sequence

import cv2
import numpy as np

from dlrecon.allocator import keep_freed_memory
from dlrecon.config import PrecomputeConfig
from dlrecon.depth.providers import make_depth, resolve_depth_kind
from dlrecon.errors import DlreconError
from dlrecon.io.artifacts import PrecomputeArtifact, frame_name
from dlrecon.io.exr import write_exr
from dlrecon.io.frames import FrameSet
from dlrecon.semantics.association import AssociationParams, Associator
from dlrecon.semantics.dataset import DatasetSegmenter, class_table
from dlrecon.semantics.embedding import HistogramEmbedder, MobileNetEmbedder, OnnxEmbedder
from dlrecon.semantics.graph import GraphParams, GraphSegmenter
from dlrecon.semantics.instances import Packed, segment_packed
from dlrecon.semantics.preview import preview_strip

log = logging.getLogger("dlrecon")

Progress = Callable[[Iterable, int, str], Iterable]
# Runs the per-frame work elsewhere (a cluster's tasks): given FrameWorker's arguments and the frame indices,
# yields `run_frames` results (FrameResult, or an error tuple) in index order. See `frame_executor`.
FrameExecutor = Callable[[tuple, Sequence[int]], Iterable]
_executor: contextvars.ContextVar[Optional[FrameExecutor]] = contextvars.ContextVar("frame_executor", default=None)


@contextlib.contextmanager
def frame_executor(executor: Optional[FrameExecutor]) -> Iterator[None]:
    """Inside, `segment_frames` hands its frames to `executor` instead of its own process pool (the
    association stays here, in frame order, so the artifact is the same bit for bit)."""
    token = _executor.set(executor)
    try:
        yield
    finally:
        _executor.reset(token)


def make_segmenter(cfg: PrecomputeConfig, frames: FrameSet, threads: int = 1, depth_kind: str = "none",
                   read_rgb: Optional[Callable[[int], np.ndarray]] = None):
    """The configured segmenter: a callable (rgb, depth, index) -> list[Instance]. `read_rgb(index)` reads the
    frames the motion cue looks ahead to (default `frames.rgb`)."""
    read_rgb = read_rgb or frames.rgb
    if cfg.segmenter == "dataset":
        return DatasetSegmenter(frames)
    if cfg.segmenter == "onnx":
        from dlrecon.semantics.yolo import YoloSegmenter
        return YoloSegmenter(cfg.segmenter_model, cfg.class_names, cfg.score_threshold, cfg.nms_iou, threads=threads)
    params = GraphParams(k=cfg.graph_k, merge_threshold=cfg.graph_merge, min_area=cfg.graph_min_area,
                         max_share=cfg.max_share)
    motion = cfg.motion
    if motion == "auto":  # the rigid cue needs depth; the homography cue, measured, cost more ids than it gave
        motion = "rigid" if depth_kind != "none" else "off"  # (docs/BENCH_PRECOMPUTE.md, issue 21)
    if motion == "rigid" and depth_kind == "none":
        raise DlreconError("precompute.motion=rigid needs depth: set precompute.depth (or precompute.motion=homography)")
    next_frame = None
    if motion != "off" and frames.count > 1:
        gap = 1 if motion == "rigid" else min(cfg.motion_gap, frames.count - 1)

        def next_frame(index: int) -> Optional[np.ndarray]:
            j = index + gap if index + gap < frames.count else index - gap  # the last frames look back
            if j < 0:
                return None
            try:
                return read_rgb(j)
            except (cv2.error, OSError, DlreconError):  # an unreadable frame is reported by its own task
                return None
    graph = GraphSegmenter(params, next_frame, frames.intrinsics.K if motion == "rigid" else None)
    if cfg.segmenter == "person":
        from dlrecon.semantics.person import PersonSegmenter
        return PersonSegmenter(graph)
    if cfg.person == "auto":
        from dlrecon.semantics.person import person_channel
        return person_channel(graph)
    return graph


def make_embedder(cfg: PrecomputeConfig, threads: int = 1):
    """The configured embedder: a callable (rgb, labels, count) -> [count, D] unit rows."""
    if cfg.embedder == "onnx":
        return OnnxEmbedder(cfg.embedder_model, threads=threads)
    if cfg.embedder == "mobilenet":
        return MobileNetEmbedder(threads=threads)
    return HistogramEmbedder()


@dataclass
class FrameResult:
    index: int
    packed: Packed
    embeddings: np.ndarray
    seconds: float
    rgb: np.ndarray  # the decoded frame, so that the association need not read it again


class FrameWorker:
    """Everything per frame: depth (written as EXR), segmentation, embeddings. Built once per process.

    Workers take runs of consecutive frames (see `segment_frames`): the frames the motion cue read ahead are
    the next ones' own frames, so the last `motion_gap` + 1 decoded frames are kept."""

    def __init__(self, ingest: Path, cfg: PrecomputeConfig, depth_kind: str, depth_dir: Optional[Path]):
        cv2.setNumThreads(1)
        keep_freed_memory()  # frame-sized temporaries reuse freed memory (dlrecon.allocator)
        self.frames = FrameSet(ingest)
        self._decoded: dict[int, np.ndarray] = {}
        self.keep = 1 + max(1, cfg.motion_gap)  # this frame and the ones the motion cue read ahead
        self.segment = make_segmenter(cfg, self.frames, depth_kind=depth_kind, read_rgb=self.rgb)
        self.embed = make_embedder(cfg)
        self.depth = make_depth(depth_kind, self.frames, cfg.depth_model)
        self.depth_dir = depth_dir

    def rgb(self, index: int) -> np.ndarray:
        img = self._decoded.get(index)
        if img is None:
            img = self.frames.rgb(index)
            if len(self._decoded) >= self.keep:
                self._decoded.pop(min(self._decoded))
            self._decoded[index] = img
        return img

    def __call__(self, index: int) -> FrameResult:
        t = time.perf_counter()
        rgb = self.rgb(index)
        depth = self.depth(index, rgb) if self.depth is not None else None
        if depth is not None and self.depth_dir is not None:
            write_exr(self.depth_dir / frame_name(index, "exr"), {"Z": depth})
        packed = segment_packed(self.segment, rgb, depth, index)
        emb = self.embed(rgb, packed.labels, len(packed))
        return FrameResult(index, packed, emb, time.perf_counter() - t, rgb)


_worker: Optional[FrameWorker] = None
_worker_args: Optional[tuple] = None


def _init_worker(*args) -> None:
    global _worker, _worker_args
    _worker = FrameWorker(*args)
    _worker_args = args


def _run_one(index: int):
    try:
        return _worker(index)
    except DlreconError as exc:
        return ("error", index, str(exc))
    except Exception as exc:  # reported with the frame index, never dropped
        return ("error", index, f"{type(exc).__name__}: {exc} ({traceback.format_exc(limit=-1).strip().splitlines()[-2].strip()})")


def run_frames(args: tuple, indices: Sequence[int]) -> list:
    """What a FrameExecutor's task runs: `_run_one` over consecutive `indices`, with a FrameWorker built
    from `args` once per process."""
    if _worker is None or _worker_args != args:
        _init_worker(*args)
    return [_run_one(i) for i in indices]


def auto_workers(requested: int, count: int, per_worker_mb: float) -> int:
    """Worker processes: the request, or (0) as many as cores and available memory allow, at most `count`."""
    if requested > 0:
        return max(1, min(requested, count))
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    avail_mb = 4096.0
    try:
        with open("/proc/meminfo") as f:
            info = {ln.split(":")[0]: ln.split()[1] for ln in f}
        avail_mb = int(info["MemAvailable"]) / 1024
    except (OSError, KeyError, ValueError):
        pass
    by_memory = int(0.5 * avail_mb // per_worker_mb)
    return max(1, min(cores, by_memory, count))


def segment_frames(ingest: Path, cfg: PrecomputeConfig, depth_kind: str, depth_dir: Optional[Path],
                   workers: int, progress: Progress) -> Iterable[FrameResult]:
    """Per-frame results in frame order, computed by `workers` processes (1: in this process)."""
    frames = FrameSet(ingest)
    indices = range(frames.count)
    args = (Path(ingest), cfg, depth_kind, depth_dir)

    def check(r):
        if isinstance(r, tuple):
            raise DlreconError(f"precompute: frame {r[1]} failed: {r[2]}")
        return r

    executor = _executor.get()
    if executor is not None:
        for r in progress(executor(args, indices), frames.count, "precompute"):
            yield check(r)
        return
    if workers <= 1:
        _init_worker(*args)
        for i in progress(indices, frames.count, "precompute"):
            yield check(_run_one(i))
        return
    # never fork: a fork taken while OpenCV's or OpenMP's thread pools are alive deadlocks the child
    ctx = mp.get_context("forkserver") if "forkserver" in mp.get_all_start_methods() else mp.get_context("spawn")
    if ctx.get_start_method() == "forkserver":
        # the server imports this module once and every worker forked from it starts with it loaded
        # (`_main_not_imported` keeps the caller's __main__ out of both)
        ctx.set_forkserver_preload([__name__])
    # runs of consecutive frames per task (each worker decodes a frame once, see FrameWorker), small enough
    # that every worker gets several
    chunk = max(1, min(8, frames.count // (4 * workers)))
    with _main_not_imported():
        pool = ctx.Pool(workers, initializer=_init_worker, initargs=args)
    with pool:
        for r in progress(pool.imap(_run_one, indices, chunksize=chunk), frames.count, "precompute"):
            yield check(r)


@contextlib.contextmanager
def _main_not_imported():
    """Worker processes started inside do not import the caller's __main__ module.

    A forkserver or spawn child imports the parent's main module (as __mp_main__) so that functions defined
    there can be unpickled. The workers need only this module; the `dlrecon` command's main module imports
    every stage, torch included: 5 s per worker before its first frame. A main module whose spec is named
    "__main__" is skipped, as for `python -c`."""
    main = sys.modules.get("__main__")
    if main is None:
        yield
        return
    had, spec = hasattr(main, "__spec__"), getattr(main, "__spec__", None)
    main.__spec__ = importlib.machinery.ModuleSpec("__main__", None)
    try:
        yield
    finally:
        if had:
            main.__spec__ = spec
        else:
            del main.__spec__


def _id_counts(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ids present in an id map and their pixel counts."""
    counts = np.bincount(ids.ravel())
    uniq = np.flatnonzero(counts)
    return uniq, counts[uniq]


def _count(table: dict[int, dict], i: int, uniq: np.ndarray, counts: np.ndarray, cls_of: Callable[[int], str]) -> None:
    """Add frame i's ids and pixel counts to the per-object table of objects.json (first/last frame, frames seen,
    pixels)."""
    for oid, c in zip(uniq.tolist(), counts.tolist()):
        if oid == 0:
            continue
        entry = table.get(oid)
        if entry is None:
            entry = table[oid] = {"class": cls_of(oid), "first_frame": i, "last_frame": i, "frames": 0, "pixels": 0}
        entry["last_frame"] = i
        entry["frames"] += 1
        entry["pixels"] += c


def run_precompute(ingest: Path, out: Path, cfg: PrecomputeConfig,
                   progress: Progress = lambda it, total, desc: it) -> dict:
    """Write labels/, objects.json, depth/ (when a provider ran) and preview.png into `out`; return a summary."""
    frames = FrameSet(ingest)
    depth_kind = resolve_depth_kind(cfg.depth, frames)
    keep_freed_memory()  # the association here churns through frame-sized arrays too
    # build once here: a bad model path or broken file fails at once, before any worker starts
    make_segmenter(cfg, frames, depth_kind=depth_kind)
    make_embedder(cfg)
    make_depth(depth_kind, frames, cfg.depth_model)
    uses_model = "onnx" in (cfg.segmenter, cfg.embedder, depth_kind) or cfg.embedder == "mobilenet"
    workers = auto_workers(cfg.workers, frames.count, 1500.0 if uses_model else 400.0)

    art = PrecomputeArtifact(out)
    art.make_folders(depth=depth_kind != "none")
    depth_dir = art.depth_path(0).parent if depth_kind != "none" else None
    dataset_ids = cfg.segmenter == "dataset"
    assoc = Associator(AssociationParams(tau_sim=cfg.tau_sim, iou_weight=cfg.iou_weight, tau_reid=cfg.tau_reid,
                                         group_after=cfg.group_after, motion_group_after=cfg.motion_group_after))
    classes_of = class_table(frames) if dataset_ids else {}
    table: dict[int, dict] = {}
    seen: list[tuple[np.ndarray, np.ndarray]] = []  # per frame: ids and pixel counts
    seg_s, assoc_s = [], []
    for res in segment_frames(ingest, cfg, depth_kind, depth_dir, workers, progress):
        t = time.perf_counter()
        i = res.index
        if dataset_ids:  # the dataset's ids are already stable: used as they are
            ids = DatasetSegmenter(frames).ids(i)
        else:
            lut = assoc.step(i, res.rgb, res.packed.labels, res.packed.classes, res.embeddings, res.packed.moving)
            if lut.max() > np.iinfo(np.uint16).max:
                raise DlreconError("precompute: more than 65535 objects; raise precompute.graph_merge")
            ids = lut.astype(np.uint16)[res.packed.labels]
        art.write_labels(i, ids)
        seen.append(_id_counts(ids))
        _count(table, i, *seen[-1], lambda oid: classes_of.get(oid, "unknown") if dataset_ids else assoc.tracks[oid].cls)
        assoc_s.append(time.perf_counter() - t)
        seg_s.append(res.seconds)
    aliases = {} if dataset_ids else assoc.aliases()
    if aliases:  # parts grouped into one object after some frames were written: rename them there too
        lut = assoc.renaming().astype(np.uint16)
        table = {}
        for i, (uniq, counts) in enumerate(seen):
            renamed = lut[uniq]
            if (renamed != uniq).any():  # only frames that hold a renamed id are read and written again
                art.write_labels(i, lut[art.labels(i)])
            uniq, where = np.unique(renamed, return_inverse=True)
            _count(table, i, uniq, np.bincount(where, counts).astype(np.int64), lambda oid: assoc.tracks[oid].cls)
    objects = {str(k): table[k] for k in sorted(table)}
    art.write_objects(objects)
    preview_strip(frames, art, out / art.PREVIEW)
    return {"frames": frames.count, "objects": len(objects), "segmenter": cfg.segmenter, "embedder": cfg.embedder,
            "depth": depth_kind, "workers": workers, "grouped_parts": len(aliases),
            "segment_ms_per_frame": round(1000 * float(np.mean(seg_s)), 1) if seg_s else 0.0,
            "associate_ms_per_frame": round(1000 * float(np.mean(assoc_s)), 1) if assoc_s else 0.0}

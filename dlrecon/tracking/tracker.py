"""Tracking a frame sequence: keyframes, pixel-level probability, sliding-window and global dense BA, filling.

Frames arrive in order. Each is matched by DIS flow (`flow_preset`) against the last keyframe; a frame whose
median flow over the pixels the last keyframe's P_k calls static exceeds the threshold (or that comes
`keyframe_max_gap` frames later) becomes a keyframe, linked to its previous `graph_previous` keyframes by
flow at `edge_flow_preset` (full-resolution DIS: the BA's accuracy follows the flow's). A new keyframe gets
P_k from its flow to the previous keyframe (fundamental matrix, Sampson error, chi-square, object
aggregation over confidently matched pixels), an initial pose (motion-only BA against every keyframe it is
linked to, from a no-motion and a constant-velocity start, wide Cauchy loss first) and initial inverse depths
(triangulation, or the metric depth prior), then a local window BA runs; with `reprojection_cue`, the newest
window members' P_k are then refreshed from the larger of their Sampson error and their flow's residual
against the rigid prediction of the BA depths and poses (which sees motion along the epipolar lines). The
BA weight of a pixel is flow confidence x (1 - P)^`weight_power`, with P grown by `prob_dilation` pixels
(flow smears a mover's motion onto its surroundings); a keyframe that P leaves almost without weight keeps
its stillest `min_weight_share` of cells (`guarded_weight`). At the end: proximity edges between close keyframes,
a global BA, and motion-only BA for every non-keyframe against the keyframes before and after it, on flows made
again for it at `fill_preset` both ways (forward-backward confidence): the tracking pass's one-way `flow_preset`
links left the non-keyframes with more error than the keyframes (docs/BENCH_TRACK.md, helper trk).

Real video (issue 20): the tracking resolution keeps about `pixels` pixels whatever the aspect ratio
(`tracking_size`); a keyframe pair whose DIS flow fails its forward-backward check over much of the image is
flowed again from ORB matches (`dlrecon.flow.seeded`); a new keyframe's pose also starts from the two-view
geometry of its flow to the previous keyframe, so a sudden turn or a large step is re-initialised rather than
absorbed; the chi-square sigma is at least `sigma_mad` x each keyframe's robust Sampson-error spread; with
`use_probability` off, P reaches nothing (BA weights, keyframe choice, the read-ahead's guesses, the filler);
and without given intrinsics the focal length is estimated from the first frames (`_estimate_focal`).

Rolling shutter (issue 20): with `rolling_shutter` > 0 every BA (window and global), the reprojection cue and the
non-keyframes' fits model a sensor that reads its rows top first over that share of the frame interval, by
correcting the flow targets to first order at the current state (`dlrecon.tracking.rolling`; `rs_passes`
passes per solve); with `rs_estimate` the readout is chosen among `rs_candidates` by the summed robust cost of
the first `rs_windows` full window BAs, each run once per candidate from the same state, and refined between
the candidates by a parabola (`rolling.choose_readout`).

Threads: DIS flows run on `flow_threads` workers (OpenCV releases the GIL). Once a frame is a keyframe,
the flows from it to the next frames start at once, and when those say which frame will likely be the
next keyframe, that frame's edge and pending flows start too, all while the keyframe's BA runs on the main
thread (`dlrecon.tracking.readahead`); the main loop takes what it needs from them and decides everything
itself, so the result is the same with any number of workers. The workers' queue runs by priority: a
keyframe's fundamental matrix first, then the flows the main loop needs now, then the read-ahead. The
global BA uses every core (`global_threads`).

The P_k maths (Sampson error, noise sigma, chi-square, object aggregation, the reprojection cue, the BA
weight's dilation and guard) are pure functions in `dlrecon.probability.pixel`; the tracker says when each
runs and on what. The aperture problem (issue 23): with `aperture_ratio` > 0 both of P_k's errors keep only
the part of the flow's residual that keyframe k's texture pins down (its structure tensor: on stripes, the
component across them), so a striped wall whose flow slides along its stripes is not called dynamic.

Poses inside are world-to-camera (the BA's convention); the result is camera-to-world, world = the
first keyframe's camera, in metres when the depth prior was used, else with |t| of the second keyframe = 1.
"""

from __future__ import annotations

import os
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator, Optional

import cv2
import numpy as np
import torch

from dlrecon.config import TrackConfig
from dlrecon.flow.dis import FlowPool, forward_backward_confidence, photometric_confidence, to_gray
from dlrecon.flow.seeded import pair_with_fallback
from dlrecon.geometry import se3
from dlrecon.geometry.camera import Intrinsics
from dlrecon.geometry.epipolar import (
    relative_pose_from_flow,
    triangulate_inverse_depth,
)
from dlrecon.geometry.focal import focal_from_tracks, track_views
from dlrecon.io.frames import working_size
from dlrecon.probability.pixel import (
    LabelGroups,
    aperture_metric,
    aperture_sampson_error,
    block_labels,
    chi2_probability,
    dilate_probability,
    flow_sampson_error,
    guarded_weight,
    keyframe_probability,
    larger_error,
    noise_sigma,
    rigid_error,
    texture_directions,
)
from dlrecon.tracking.ba import (
    Camera,
    DepthPrior,
    MotionProblem,
    ScaleGauge,
    bundle_adjust,
    motion_only,
    rigid_residual,
    robust_cost,
)
from dlrecon.tracking.filler import interpolated_world_to_cam
from dlrecon.tracking.graph import Edge, KeyframeGraph, proximity_pairs
from dlrecon.tracking.grid import Grid
from dlrecon.tracking.keyframes import KeyframeSelector, confident_fraction, flow_magnitude
from dlrecon.tracking.readahead import URGENT, ReadAhead
from dlrecon.tracking.rolling import choose_readout, keyframe_twists, rs_delta

FOCAL_SPAN = 2.5          # the focal estimate searches [guess / span, guess * span] (a 65 deg guess: lenses of 29-116 deg)
FILL_AHEAD = 8           # non-keyframes whose `fill_preset` flows run ahead of the one being fitted (memory stays bounded)
MIN_FILL_WEIGHT = 20.0   # summed weight (about confident grid cells) below which a frame's pose is interpolated


@dataclass
class TrackInputs:
    """What tracking reads, per frame index (images at the ingest resolution W x H)."""

    count: int
    timestamps: np.ndarray                                    # [N] seconds
    intrinsics: Intrinsics                                    # at W x H
    rgb: Callable[[int], np.ndarray]                          # uint8 [H, W, 3]
    labels: Callable[[int], Optional[np.ndarray]] = lambda i: None    # uint16 [H, W] object ids, 0 = none
    depth: Callable[[int], Optional[np.ndarray]] = lambda i: None     # float32 [H, W] metres, 0 = none
    feedback: Callable[[int], Optional[np.ndarray]] = lambda i: None  # P_post [H, W] from the map stage


@dataclass
class TrackResult:
    cam_to_world: np.ndarray                    # [N, 4, 4] float64
    keyframes: list[int]                        # frame indices
    edges: list[list[int]]                      # keyframe ordinal pairs (i, j)
    prob: dict[int, np.ndarray]                 # frame -> P_k float32 [H, W]
    object_prob: dict[int, dict[int, float]]    # frame -> {object id: p_o}
    depth: dict[int, np.ndarray]                # frame -> BA depth float32 [gh, gw] (pose units)
    residuals: list[dict]                       # per-iteration BA log
    metric: bool
    feedback_used: list[int] = field(default_factory=list)   # keyframe frames whose BA weight was P_post
    fill_fallbacks: int = 0                     # non-keyframes whose pose was interpolated
    intrinsics: Optional[Intrinsics] = None     # what tracking used, at the ingest resolution (the estimate, if any)
    focal: dict = field(default_factory=dict)   # focal length: source, guess / estimate (tracking pixels)
    seeded: list[dict] = field(default_factory=list)   # keyframe pairs whose plain flow failed (see `_seeded`)
    restarts: list[int] = field(default_factory=list)  # keyframes whose pose came from the two-view start
    size: Optional[tuple[int, int]] = None      # tracking resolution (width, height)
    sigmas: list[float] = field(default_factory=list)  # per keyframe: the chi-square scale used (ingest pixels)
    rolling: dict = field(default_factory=dict)  # rolling shutter: the readout modelled, and the estimate's costs


def _identity(it: Iterable, total: int, desc: str) -> Iterable:
    return it


def longest_baseline_gauge(poses: torch.Tensor) -> ScaleGauge:
    """The monocular scale gauge of a BA over keyframes 0..K-1 (world-to-camera poses [K, 4, 4], keyframe 0 at
    the origin): the distance of the farthest keyframe from keyframe 0 is held. Holding the first baseline
    instead (what the window BAs do) freezes its error: a start in a crowd whose first translation came out
    at 0.2 of the true length kept it through the global BA, which would have had to rescale every other
    keyframe around it (held-out crowd seed 11: 1.8 cm ATE, 10 cm on the first frames; 0.73 cm with this)."""
    norms = poses[1:, :3, 3].norm(dim=-1)
    far = int(norms.argmax()) + 1
    return ScaleGauge(far, float(norms[far - 1]))


def tracking_size(width: int, height: int, cfg: TrackConfig) -> tuple[int, int]:
    """(width, height) of the tracking resolution: about `cfg.pixels` pixels with the aspect kept (a wide
    frame keeps as many rows as it needs, a 1241x376 frame becomes 503x153, not 320x97), or the long side
    at `cfg.long_side` when that is set; never upscaled."""
    if cfg.long_side > 0:
        return working_size(width, height, cfg.long_side)
    scale = min(1.0, float(np.sqrt(cfg.pixels / (width * height))))
    return max(1, round(width * scale)), max(1, round(height * scale))


class Tracker:
    def __init__(self, cfg: TrackConfig, inputs: TrackInputs,
                 progress: Callable[[Iterable, int, str], Iterable] = _identity):
        self.cfg, self.inputs, self.progress = cfg, inputs, progress
        intr = inputs.intrinsics
        self.W, self.H = intr.width, intr.height
        self.tw, self.th = tracking_size(self.W, self.H, cfg)
        ti = intr.scaled(self.tw, self.th)
        self.focal: dict = {"source": intr.source}
        self.intrinsics = intr
        if intr.source == "fov-guess" and cfg.estimate_focal:
            f = self._estimate_focal(ti)
            if f is not None and cfg.use_focal_estimate:
                ti = Intrinsics(f, f, ti.cx, ti.cy, ti.width, ti.height, "track-estimate")
                s = intr.width / self.tw
                self.intrinsics = Intrinsics(f * s, f * s, intr.cx, intr.cy, intr.width, intr.height, "track-estimate")
        self.K = ti.K
        self.camera = Camera(ti.fx, ti.fy, ti.cx, ti.cy)
        self.grid = Grid(self.tw, self.th, cfg.grid_factor)
        self.rays = self.camera.rays(torch.from_numpy(self.grid.coords))
        self._groups: dict[int, LabelGroups | None] = {}   # frame -> its label groups (newest keyframes)
        self._older: list = []                        # a new keyframe's flows to and from older keyframes
        self.selector = KeyframeSelector(cfg.keyframe_flow, cfg.keyframe_max_gap, cfg.keyframe_min_confident)
        self.graph = KeyframeGraph()
        self.kf_frames: list[int] = []
        self.kf_gray: list[np.ndarray] = []
        # the flows started before the main loop asks for them (the pool with workers is set by `run`)
        self.reads = ReadAhead(cfg, inputs.count, self._gray, self.kf_gray, self.selector, self._guess_share,
                               FlowPool(1))
        self.poses: list[torch.Tensor] = []        # world-to-camera [4, 4] per keyframe
        self.disps: list[torch.Tensor] = []        # inverse depth [P] per keyframe
        self.prob_grid: dict[int, np.ndarray] = {}  # keyframe ordinal -> BA probability on the grid [P]
        self.priors: list[Optional[tuple[np.ndarray, np.ndarray]]] = []  # (1/D~ [P], mask [P]) per keyframe
        self.links: dict[int, list[tuple[int, np.ndarray, np.ndarray]]] = {}  # frame -> [(keyframe, targets, conf)]
        self.pending: list[tuple[int, np.ndarray]] = []  # (frame, grey image) since the last keyframe
        self.sigmas: dict[int, float] = {}            # keyframe ordinal -> chi-square scale of its errors (`noise_sigma`)
        self.sampson: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # keyframe ordinal -> (Sampson error, confidence) [th, tw]
        self.aperture_cells: dict[int, np.ndarray] = {}  # keyframe ordinal -> its texture's flow precision on the grid [P, 3]
        self.result_prob: dict[int, np.ndarray] = {}
        self.result_objects: dict[int, dict[int, float]] = {}
        self.feedback_used: list[int] = []
        self.log: list[dict] = []
        self.seed_log: list[dict] = []               # keyframe pairs whose plain flow failed: was the seeded one used
        self.restarts: list[int] = []                # keyframes whose pose came from the two-view start
        self.readout = cfg.rolling_shutter           # rolling-shutter readout / frame interval the BA models (0: global)
        self.rolling: dict = {}                       # the readout estimate: candidates and their robust costs

    def _estimate_focal(self, ti: Intrinsics) -> Optional[float]:
        """The focal length (tracking pixels) from the first `focal_frames` frames, when ingest only guessed it
        from a field of view: corner tracks over up to `focal_views` views and a bundle adjustment with f free
        (`dlrecon.geometry.focal`). None (keep the guess) when the views do not pin f down: a profile of the cost
        over f flatter than `focal_min_contrast`, or a spread above `focal_max_sigma` (relative). Records guess,
        estimate and both measures in `self.focal`; with `focal_distortion`, also k1 fitted beside f (and its f
        used when k1 is clearly off zero)."""
        grays = [self._gray(t) for t in range(min(self.inputs.count, self.cfg.focal_frames))]
        views, obs = track_views(grays, self.cfg.focal_step * self.tw, self.cfg.focal_views)
        fit = focal_from_tracks(obs, ti.cx, ti.cy, ti.fx, span=FOCAL_SPAN, distortion=self.cfg.focal_distortion)
        self.focal.update(guess=ti.fx, views=len(views), tracks=int(obs.shape[1]))
        if fit is None:
            return None
        focal, rel_sigma = fit.focal, fit.rel_sigma
        self.focal.update(estimate=focal, cost=fit.cost, rel_sigma=rel_sigma, contrast=fit.contrast)
        if fit.k1 is not None:
            # lens distortion left in the frames (no calibration.json to undo it) biases the pinhole f: where the
            # fit with k1 free finds k1 clearly off zero, its f is the estimate (the frames stay distorted)
            lens = bool(abs(fit.k1) >= max(self.cfg.focal_min_k1, 4 * fit.k1_sigma))
            self.focal.update(k1=fit.k1, k1_sigma=fit.k1_sigma, lens_focal=fit.lens_focal, lens_cost=fit.lens_cost,
                              distortion_found=lens)
            if lens:
                focal, rel_sigma = fit.lens_focal, fit.lens_rel_sigma
                self.focal.update(pinhole_estimate=fit.focal, estimate=focal, rel_sigma=rel_sigma)
        ok = (fit.contrast >= self.cfg.focal_min_contrast and rel_sigma <= self.cfg.focal_max_sigma
              and ti.fx / FOCAL_SPAN <= focal <= ti.fx * FOCAL_SPAN)
        self.focal["trusted"] = bool(ok)
        return focal if ok else None

    # ----- per-frame inputs at the tracking resolution
    def _gray(self, frame: int) -> np.ndarray:
        rgb = self.inputs.rgb(frame)
        if (rgb.shape[1], rgb.shape[0]) != (self.tw, self.th):
            rgb = cv2.resize(rgb, (self.tw, self.th), interpolation=cv2.INTER_AREA)
        gray = to_gray(rgb)
        if self.cfg.flow_blur > 0:
            gray = cv2.GaussianBlur(gray, (0, 0), self.cfg.flow_blur)
        return gray

    def _prior(self, frame: int) -> Optional[tuple[np.ndarray, np.ndarray]]:
        if not self.cfg.use_depth:
            return None
        depth = self.inputs.depth(frame)
        if depth is None:
            return None
        depth = cv2.resize(depth.astype(np.float32), (self.tw, self.th), interpolation=cv2.INTER_NEAREST)
        valid = np.isfinite(depth) & (depth > 0)
        inv, frac = self.grid.pool_valid(np.where(valid, 1.0 / np.where(valid, depth, 1.0), 0.0), valid)
        return inv, (frac > 0.5).astype(np.float64)

    @property
    def metric(self) -> bool:
        return bool(self.priors) and all(p is not None for p in self.priors)

    def _weight_of(self) -> dict[int, np.ndarray]:
        ones = np.ones(self.grid.size)
        if not self.cfg.use_probability:
            return {k: ones for k in range(len(self.kf_frames))}
        return {k: guarded_weight(self.prob_grid.get(k, np.zeros(self.grid.size)), self.cfg.weight_power,
                                  self.cfg.min_weight_share)
                for k in range(len(self.kf_frames))}

    # ----- the sequential pass
    @property
    def pool(self) -> FlowPool:
        """The flow workers (`flow_threads` during `run`)."""
        return self.reads.pool

    def run(self) -> TrackResult:
        self.reads.pool = FlowPool(self.cfg.flow_threads or min(4, os.cpu_count() or 1))
        try:
            return self._run()
        finally:
            self.pool.close()

    def _run(self) -> TrackResult:
        for t in self.progress(range(self.inputs.count), self.inputs.count, "track"):
            gray = self.reads.take(t)
            if t == 0:
                self.reads.start(t, gray, 0)
                self._add_keyframe(t, gray, None)
                continue
            last = len(self.kf_frames) - 1
            f, conf = self.reads.flow_from_keyframe(t, self.kf_gray[last])
            self.links[t] = [(last, self.grid.targets(f), self.grid.pool(conf))]
            if self.selector.is_keyframe(t, self.kf_frames[last], flow_magnitude(f, conf * self._static_share(last)),
                                         confident_fraction(conf)):
                self._add_keyframe(t, gray, self._keyframe_flows(last, t, gray, f))
            else:
                self.pending.append((t, gray))
        if len(self.kf_frames) == 1:  # a single keyframe: nothing to adjust, every frame at the origin
            return self._result(np.tile(np.eye(4), (self.inputs.count, 1, 1)), 0)
        self._global_ba()
        poses, fallbacks = self._fill()
        return self._result(poses, fallbacks)

    def _keyframe_flows(self, last: int, frame: int, gray: np.ndarray, f: np.ndarray):
        """Every flow a new keyframe needs, computed together on the workers (or already started by the
        read-ahead's guess): to and from the last keyframe at `edge_flow_preset` (with forward-backward
        confidences), both ways to the `graph_previous` - 1 keyframes before that, and from the new keyframe
        to each frame since the last one (those frames are filled in from both keyframes around them)."""
        tau = self.cfg.fb_tau
        job = self.reads.keyframe_flows(last, frame, gray, self.pending)
        fwd, bwd, self._older, pending = job.fwd, job.bwd, job.older, job.pending
        nxt = len(self.kf_frames)
        for t, fut, g in pending:  # the frames since the last keyframe are filled in from both keyframes around them
            fp = fut.result()
            conf = photometric_confidence(gray, g, fp, self.cfg.photo_tau)
            self.links[t].append((nxt, self.grid.targets(fp), self.grid.pool(conf)))
        self.pending = []
        f = fwd.result() if fwd is not None else f
        b = bwd.result()
        res = pair_with_fallback(lambda a, c: self.pool.flow(self.cfg.edge_flow_preset, a, c), self.kf_gray[last], gray,
                                 tau, self.cfg.seed_below, (f, b))
        if res["seed_share"] is not None:
            self.seed_log.append({"frame": frame, "seeded": res["seeded"], "plain": res["plain_share"],
                                  "seed": res["seed_share"]})
        return res["forward"], res["forward_conf"], res["backward"], res["backward_conf"]

    def _static_share(self, k: int) -> np.ndarray | float:
        """1 - P_k of keyframe k at the tracking resolution [th, tw] (1 before k has a P_k, or without the
        probability): flow on pixels that P_k calls dynamic does not make keyframes, so a walker close to
        the camera does not crowd the graph with short, translation-blind baselines."""
        return self._share_of(self.kf_frames[k])

    def _share_of(self, frame: int) -> np.ndarray | float:
        prob = self.result_prob.get(frame) if self.cfg.use_probability else None
        if prob is None:
            return 1.0
        return 1.0 - cv2.resize(prob, (self.tw, self.th), interpolation=cv2.INTER_AREA)

    def _guess_share(self, frame: int) -> np.ndarray | float | None:
        """`_share_of` for the read-ahead's guesses; None while the keyframe at `frame` awaits its P_k
        (without it a walker's flow would make most guesses wrong)."""
        if self.cfg.use_probability and frame not in self.result_prob:
            return None
        return self._share_of(frame)

    def _add_link(self, a: int, b: int, f: np.ndarray, back: np.ndarray, kind: str) -> float:
        """Edges (a, b) and (b, a) from the flows a -> b and b -> a; returns the mean confidence."""
        tau = self.cfg.fb_tau
        ca = self.grid.pool(forward_backward_confidence(f, back, tau))
        cb = self.grid.pool(forward_backward_confidence(back, f, tau))
        self.graph.add(Edge(a, b, self.grid.targets(f), ca, kind))
        self.graph.add(Edge(b, a, self.grid.targets(back), cb, kind))
        return float(0.5 * (ca.mean() + cb.mean()))

    def _probability(self, k: int, flow: np.ndarray, conf: np.ndarray) -> None:
        """P_k of keyframe k from its flow [h, w, 2] to the previous keyframe; the BA weight map on the grid."""
        self._set_sampson(k, *self._sampson_error(self.kf_frames[k], flow, conf, self._texture(k)))

    def _texture(self, k: int) -> tuple[np.ndarray, np.ndarray] | None:
        """With `aperture_ratio` > 0, keyframe k's `texture_directions` (its grid precision is kept for the
        reprojection cue); None otherwise."""
        if self.cfg.aperture_ratio <= 0:
            return None
        texture = texture_directions(self.kf_gray[k], self.cfg.aperture_window, self.cfg.aperture_ratio)
        self.aperture_cells[k] = self.grid.pool(aperture_metric(*texture))
        return texture

    def _sampson_error(self, frame: int, flow: np.ndarray, conf: np.ndarray,
                       texture: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(per-pixel Sampson error [th, tw] (ingest pixels) of a flow under its robust fundamental matrix, the
        confidence P_k's vote and noise sigma read); with the flow source's `texture`, both aperture-aware
        (`aperture_sampson_error`), else the confidence as given."""
        if texture is None:
            return flow_sampson_error(flow, conf, self.cfg.fundamental_samples, self.cfg.fundamental_threshold, frame,
                                      self.W / self.tw), conf
        return aperture_sampson_error(flow, conf, self.cfg.fundamental_samples, self.cfg.fundamental_threshold, frame,
                                      self.W / self.tw, texture)

    def _set_sampson(self, k: int, err: np.ndarray, conf: np.ndarray) -> None:
        self.sampson[k] = (err, conf)
        self.sigmas[k] = noise_sigma(err, conf, self.cfg.sigma, self.cfg.sigma_mad)
        self._set_probability(k, err, conf)
        self.reads.probability_ready(k)   # the read-ahead's guesses waited for this P_k

    def _set_probability(self, k: int, err: np.ndarray, conf: np.ndarray) -> None:
        """P_k from a per-pixel error [th, tw] (ingest pixels) and the flow confidence [th, tw]; the BA's P on
        the grid from it, or from the map's P_post with `use_feedback`."""
        frame = self.kf_frames[k]
        p_k, per_object = keyframe_probability(err, conf, self.sigmas.get(k, self.cfg.sigma), (self.W, self.H),
                                               self._labels_of(frame), self.cfg.vote_confidence, self.cfg.mixed_share)
        self.result_prob[frame] = p_k
        self.result_objects[frame] = per_object
        used = p_k
        if self.cfg.use_feedback:
            post = self.inputs.feedback(frame)
            if post is not None:
                used = np.clip(post.astype(np.float32), 0.0, 1.0)
                if frame not in self.feedback_used:
                    self.feedback_used.append(frame)
        self.prob_grid[k] = self._pool_full(self._dilated(used))

    def _labels_of(self, frame: int) -> LabelGroups | None:
        """The label groups of a keyframe, kept for the newest `window` keyframes (P_k is set again after
        each of their window BAs); None without labels."""
        if frame not in self._groups:
            labels = block_labels(self.inputs.labels(frame), (self.H, self.W), self.cfg.unlabelled_blocks)
            self._groups[frame] = None if labels is None else LabelGroups(labels)
            for old in sorted(self._groups)[:-self.cfg.window]:
                del self._groups[old]
        return self._groups[frame]

    def _reprojection_probability(self, k: int, members: list[int]) -> None:
        """Refresh P_k once a window BA has given keyframe k depths and poses: the error per pixel is the
        larger of its Sampson error and its rigid-reprojection residual over k's edges into the window
        (the second largest over the edges; each error over its own sigma), so a walker moving along the epipolar lines is caught too. The grid
        residual is spread over its factor x factor cell; P_k is then aggregated per object as before."""
        others = [j for j in members if j != k and (k, j) in self.graph.edges]
        if not others or k not in self.sampson:
            return
        edges = [self.graph.edges[(k, j)] for j in others]
        targets = torch.from_numpy(np.stack([e.target for e in edges]))
        if self.readout > 0:
            targets = targets - self._rs_correction(list(range(len(self.poses))), torch.full((len(others),), k),
                                                    torch.tensor(others), targets)
        cells = self.aperture_cells.get(k)
        err_e, use = rigid_residual(torch.stack(self.poses), torch.stack(self.disps), self.rays, self.camera, k, others,
                                    targets,
                                    torch.from_numpy(np.stack([e.confidence for e in edges])),
                                    metric=None if cells is None else torch.from_numpy(cells),
                                    consensus=self.cfg.reprojection_consensus)
        # [P] in units of its own sigma (the Sampson errors' ingest pixels: tracking -> ingest)
        err, conf = self.sampson[k]
        static = None
        if self.cfg.reprojection_static_mad > 0:   # the cells k's Sampson cue calls static
            static = self.grid.pool(chi2_probability(err, self.sigmas[k])) < self.cfg.reprojection_static_p
        sig = rigid_error(err_e.numpy(), use.numpy(), self.W / self.tw, self.cfg.reprojection_sigma,
                          self.cfg.reprojection_mad, static=static, static_mad=self.cfg.reprojection_static_mad)
        dense = self.grid.spread(sig.astype(np.float32), self.th, self.tw)
        self._set_probability(k, larger_error(err, dense, self.cfg.sigma), conf)

    def _dilated(self, prob: np.ndarray) -> np.ndarray:
        """P [H, W] after `prob_opening`, grown by `prob_dilation` (both radii in tracking pixels) for the BA
        weight (`dilate_probability`)."""
        return dilate_probability(prob, int(round(self.cfg.prob_dilation * self.W / self.tw)),
                                  int(round(self.cfg.prob_opening * self.W / self.tw)))

    def _pool_full(self, field_full: np.ndarray) -> np.ndarray:
        """An ingest-resolution map [H, W] pooled onto the BA grid [P]."""
        small = cv2.resize(field_full.astype(np.float32), (self.tw, self.th), interpolation=cv2.INTER_AREA)
        return self.grid.pool(small)

    def _median_fill(self, d: np.ndarray, ok: np.ndarray, fallback: float) -> np.ndarray:
        fill = float(np.median(d[ok])) if ok.sum() >= 10 else fallback
        return np.where(ok, d, fill)

    def _add_keyframe(self, frame: int, gray: np.ndarray, pair) -> None:
        k = len(self.kf_frames)
        self.kf_frames.append(frame)
        self.kf_gray.append(gray)
        prior = self._prior(frame)
        self.priors.append(prior)
        P = self.grid.size
        if k == 0:
            self.poses.append(torch.eye(4, dtype=torch.float64))
            d0 = self._median_fill(prior[0], prior[1] > 0, 1.0) if prior is not None else np.ones(P)
            self.disps.append(torch.from_numpy(d0))
            return
        f, conf, back, conf_b = pair
        self.graph.add(Edge(k - 1, k, self.grid.targets(f), self.grid.pool(conf)))
        self.graph.add(Edge(k, k - 1, self.grid.targets(back), self.grid.pool(conf_b)))
        for m, fut_f, fut_b in self._older:   # flows started by `_keyframe_flows`
            self._add_link(m, k, fut_f.result(), fut_b.result(), "sequential")
        self._older = []
        # k's fundamental matrix runs on a worker while k's pose is fitted (which reads only older keyframes' P),
        # queued before the next frames' flows to k, which then run during k's BA
        sampson = self.pool.submit(self._sampson_error, frame, back, conf_b, self._texture(k), priority=URGENT)
        self.reads.start(frame, gray, k)
        if k == 1:
            self._probability(0, f, conf)
        self._initialise(k, prior)
        self._set_sampson(k, *sampson.result())
        members = self._window_ba(k)
        if self.cfg.reprojection_cue:  # the newest members have new edges and the most changed depths and poses
            for m in members[-self.cfg.refresh_members:]:
                self._reprojection_probability(m, members)

    def _initialise(self, k: int, prior) -> None:
        """Initial pose and inverse depths of new keyframe k."""
        weight_of = self._weight_of()
        fwd = self.graph.edges[(k - 1, k)]
        bwd = self.graph.edges[(k, k - 1)]
        if k == 1 and self.priors[0] is None:
            # monocular start: essential matrix between keyframes 0 and 1, |t| = 1, triangulated depths
            w = fwd.confidence * weight_of[0]
            rel = relative_pose_from_flow(self.grid.coords, fwd.target, self.K, w, threshold=1.0, seed=0)
            R, t = (rel[0], rel[1]) if rel is not None else (np.eye(3), np.array([1.0, 0.0, 0.0]))
            T1 = np.eye(4)
            T1[:3, :3], T1[:3, 3] = R, t
            rays = self.rays.numpy()
            d0, ok0 = triangulate_inverse_depth(rays, fwd.target, self.K, R, t)
            d1, ok1 = triangulate_inverse_depth(rays, bwd.target, self.K, R.T, -R.T @ t)
            ok0 &= fwd.confidence > 0.5
            ok1 &= bwd.confidence > 0.5
            self.disps[0] = torch.from_numpy(self._median_fill(d0, ok0, 0.1))
            self.poses.append(torch.from_numpy(T1))
            self.disps.append(torch.from_numpy(self._median_fill(d1, ok1, float(self.disps[0].median()))))
            return
        T = self._track_pose(k, weight_of)
        self.poses.append(T)
        if prior is not None:
            self.disps.append(torch.from_numpy(self._median_fill(prior[0], prior[1] > 0, float(self.disps[k - 1].median()))))
            return
        rel = (self.poses[k - 1] @ se3.inverse(T)).numpy()    # camera k-1 from camera k
        d, ok = triangulate_inverse_depth(self.rays.numpy(), bwd.target, self.K, rel[:3, :3], rel[:3, 3])
        ok &= bwd.confidence > 0.5
        self.disps.append(torch.from_numpy(self._median_fill(d, ok, float(self.disps[k - 1].median()))))

    def _pose_starts(self, k: int) -> list[torch.Tensor]:
        """Starting poses (world-to-camera) for new keyframe k: where k - 1 is (no motion), and the motion
        from k - 2 to k - 1 continued over k's frame gap (constant velocity)."""
        starts = [self.poses[k - 1]]
        if k >= 2:
            f0, f1, f2 = self.kf_frames[k - 2], self.kf_frames[k - 1], self.kf_frames[k]
            step = se3.log(self.poses[k - 1] @ se3.inverse(self.poses[k - 2]))   # camera k-2 -> k-1, per gap
            starts.append(se3.exp(step * ((f2 - f1) / max(f1 - f0, 1))) @ self.poses[k - 1])
            # the two-view geometry of the flow k-1 -> k (essential matrix), the translation as long as the
            # constant-velocity one: a start that does not assume the motion went on as before (a sudden
            # turn, a large step), so a failing pair is re-initialised rather than absorbed by the BA
            fwd = self.graph.edges.get((k - 1, k))
            rel = None if fwd is None else relative_pose_from_flow(self.grid.coords, fwd.target, self.K, fwd.confidence,
                                                                   threshold=1.0, seed=k)
            if rel is not None:
                T = np.eye(4)
                length = float((self.poses[k - 1] @ se3.inverse(self.poses[k - 2]))[:3, 3].norm())
                T[:3, :3], T[:3, 3] = rel[0], rel[1] * length * ((f2 - f1) / max(f1 - f0, 1))
                starts.append(torch.from_numpy(T) @ self.poses[k - 1])
        return starts

    def _track_pose(self, k: int, weight_of: dict[int, np.ndarray]) -> torch.Tensor:
        """New keyframe k's pose from the grid points of every earlier keyframe linked to it (depths held).

        Several sources, not only k - 1: between close keyframes a sideways translation and a rotation
        move distant points alike, and a fit against k - 1 alone could settle on rotation only
        (translation near zero: then the depths, then the scale, collapse); the longer baselines to
        k - 2, k - 3 tell the two apart. The Cauchy loss is narrow and the flow large, so each start of
        `_pose_starts` is fitted with a wide loss first, then the working one; the lowest cost wins.
        """
        src = [j for j in range(k) if (j, k) in self.graph.edges]
        edges = [self.graph.edges[(j, k)] for j in src]
        poses, disps = torch.stack([self.poses[j] for j in src]), torch.stack([self.disps[j] for j in src])
        targets = torch.from_numpy(np.stack([e.target for e in edges]))
        weights = torch.from_numpy(np.stack([e.confidence * weight_of[j] for j, e in zip(src, edges)]))
        problem = MotionProblem(poses, disps, self.rays, self.camera, targets, weights)
        best, best_cost, which = None, float("inf"), 0
        for n, start in enumerate(self._pose_starts(k)):
            T, _ = problem.fit(start, iters=5, width=self.cfg.init_width)
            # compared under the wide loss: under the narrow one every pixel off by a step's parallax counts
            # about the same, so the longer baselines could not outvote a collapsed translation
            cost = problem.cost(T, self.cfg.init_width)[0]
            if cost < best_cost:
                best, best_cost, which = T, cost, n
        if which == 2:
            self.restarts.append(self.kf_frames[k])
        T, _ = problem.fit(best, iters=10, width=self.cfg.cauchy_width)
        return T

    # ----- bundle adjustment
    def _solve(self, members: list[int], iters: int, label: str, keyframe: int, score: bool = False) -> float:
        """One BA over `members` (keyframe ordinals), written back; with `score`, returns the robust cost of the
        data term at the final state (the rolling-shutter correction computed there), else nan."""
        ii, jj, targets, weights = self.graph.tensors(members, self._weight_of())
        n = len(members)
        fixed = torch.zeros(n, dtype=torch.bool)
        fixed[0] = True
        gauge = None
        metric = all(self.priors[m] is not None for m in members)
        if not metric:
            if members[0] == 0 and label == "global":
                gauge = longest_baseline_gauge(torch.stack([self.poses[m] for m in members]))
            elif members[0] == 0:
                gauge = ScaleGauge(1, float(self.poses[1][:3, 3].norm()))
            else:
                fixed[1] = True
        prior = None
        if any(self.priors[m] is not None for m in members):
            inv = torch.zeros(n, self.grid.size, dtype=torch.float64)
            mask = torch.zeros_like(inv)
            for a, m in enumerate(members):
                if self.priors[m] is not None:
                    inv[a] = torch.from_numpy(self.priors[m][0])
                    mask[a] = torch.from_numpy(self.priors[m][1])
            prior = DepthPrior(inv, mask, self.cfg.depth_weight)
        rolling = self.readout > 0
        for rs_pass in range(self.cfg.rs_passes if rolling else 1):
            # rolling shutter: the global-shutter BA fits the targets corrected at the current state (`rolling`)
            tg = targets - self._rs_correction(members, ii, jj, targets) if rolling else targets
            res = bundle_adjust(torch.stack([self.poses[m] for m in members]),
                                torch.stack([self.disps[m] for m in members]), self.rays, self.camera, ii, jj, tg,
                                weights, fixed, iters=iters, width=self.cfg.cauchy_width, prior=prior, gauge=gauge)
            for a, m in enumerate(members):
                self.poses[m] = res.poses[a]
                self.disps[m] = res.disps[a]
            for entry in res.log:
                self.log.append({"ba": label, "keyframe": keyframe, "keyframes": n, "edges": len(ii),
                                 **({"rs_pass": rs_pass} if rolling else {}), **entry})
        if not score:
            return float("nan")
        tg = targets - self._rs_correction(members, ii, jj, targets) if rolling else targets
        return robust_cost(torch.stack([self.poses[m] for m in members]), torch.stack([self.disps[m] for m in members]),
                           self.rays, self.camera, ii, jj, tg, weights, self.cfg.cauchy_width)

    def _solve_choosing_readout(self, members: list[int], iters: int, label: str, keyframe: int) -> None:
        """`_solve` once per readout of `rs_candidates`, each from the same state; the robust costs add up over
        the BAs that estimate it (`rs_windows` windows, or the global BA when the sequence had fewer), and the
        state of the lowest sum so far is kept, unless it is less than `rs_min_gain` (relative) below readout 0's:
        then readout 0's. The readout is then that candidate refined by a parabola (`choose_readout`; `self.rolling`)."""
        start = {m: (self.poses[m], self.disps[m]) for m in members}
        n_log = len(self.log)
        costs = self.rolling.setdefault("costs", {float(c): 0.0 for c in self.cfg.rs_candidates})
        states = {}
        for c in costs:
            for m, (T, d) in start.items():
                self.poses[m], self.disps[m] = T, d
            self.readout = c
            costs[c] += self._solve(members, iters, label, keyframe, score=True)
            states[c] = ({m: (self.poses[m], self.disps[m]) for m in members}, self.log[n_log:])
            del self.log[n_log:]
        best, self.readout = choose_readout(costs, self.cfg.rs_min_gain)
        for m, (T, d) in states[best][0].items():   # the best candidate's state; the next BAs solve at the readout
            self.poses[m], self.disps[m] = T, d
        self.log.extend(states[best][1])
        self.rolling["readout"] = self.readout
        self.rolling.setdefault("estimated_at", []).append(keyframe)

    def _rs_correction(self, members: list[int], ii: torch.Tensor, jj: torch.Tensor,
                       targets: torch.Tensor) -> torch.Tensor:
        """pi_RS - pi_GS [E, P, 2] of the edges ii -> jj (indices into `members`) at the current poses and depths,
        the twists from every keyframe's pose (`dlrecon.tracking.rolling`)."""
        poses = torch.stack(self.poses)
        xi = keyframe_twists(poses, self.kf_frames)
        src, dst = torch.tensor(members)[ii], torch.tensor(members)[jj]
        disps = torch.stack([self.disps[int(m)] for m in src])
        return rs_delta(poses[src], poses[dst], xi[src], xi[dst], disps, self.rays, targets, self.camera,
                        self.readout, self.th)

    def _window_ba(self, k: int) -> list[int]:
        members = list(range(max(0, k - self.cfg.window + 1), k + 1))
        if self.cfg.rs_estimate and len(members) == self.cfg.window and \
                len(self.rolling.get("estimated_at", [])) < self.cfg.rs_windows:
            self._solve_choosing_readout(members, self.cfg.window_iters, "window", self.kf_frames[k])
        else:
            self._solve(members, self.cfg.window_iters, "window", self.kf_frames[k])
        return members

    def _global_ba(self) -> None:
        K = len(self.kf_frames)
        if self.cfg.proximity_edges > 0:
            c2w = se3.inverse(torch.stack(self.poses)).numpy()
            pairs = proximity_pairs(c2w, set(self.graph.edges), self.cfg.graph_previous, self.cfg.proximity_radius,
                                    self.cfg.proximity_angle, self.cfg.proximity_edges)
            edge = self.cfg.edge_flow_preset
            flows = [(a, b, self.pool.submit_flow(edge, self.kf_gray[b], self.kf_gray[a]),
                      self.pool.submit_flow(edge, self.kf_gray[a], self.kf_gray[b])) for a, b in pairs]
            for a, b, fut_f, fut_b in flows:
                if self._add_link(b, a, fut_f.result(), fut_b.result(), "proximity") < 0.3:  # the views barely overlap
                    del self.graph.edges[(a, b)], self.graph.edges[(b, a)]
        if self.cfg.global_iters > 0:
            # nothing else runs now: the global BA's large kernels may take every core
            threads = torch.get_num_threads()
            torch.set_num_threads(max(threads, self.cfg.global_threads or os.cpu_count() or 1))
            try:
                if self.cfg.rs_estimate and not self.rolling:   # too few keyframes for a window: estimate here
                    self._solve_choosing_readout(list(range(K)), self.cfg.global_iters, "global", self.kf_frames[-1])
                else:
                    self._solve(list(range(K)), self.cfg.global_iters, "global", self.kf_frames[-1])
            finally:
                torch.set_num_threads(threads)

    # ----- non-keyframes
    def _fill(self) -> tuple[np.ndarray, int]:
        stamps = torch.from_numpy(np.asarray(self.inputs.timestamps, np.float64))
        kf_poses = torch.stack(self.poses)
        kf_twists = keyframe_twists(kf_poses, self.kf_frames) if self.readout > 0 else None
        kf_index = {f: k for k, f in enumerate(self.kf_frames)}
        weight_of = self._weight_of()
        out = np.zeros((self.inputs.count, 4, 4))
        fallbacks = 0
        fresh = self._fill_links([t for t in range(self.inputs.count) if t not in kf_index])   # in frame order
        for t in range(self.inputs.count):
            if t in kf_index:
                out[t] = se3.inverse(self.poses[kf_index[t]]).numpy()
                continue
            init = interpolated_world_to_cam(stamps, self.kf_frames, kf_poses, t)
            # the keyframe before t and, unless t is past the last one, the one after
            links = next(fresh)[1] if self.cfg.fill_preset else self.links[t]
            src = [a for a, _, _ in links]
            w = torch.from_numpy(np.stack([conf * weight_of[a] for a, _, conf in links]))
            T = init
            if float(w.sum()) >= MIN_FILL_WEIGHT:
                targets = torch.from_numpy(np.stack([tg for _, tg, _ in links]))
                src_disps = torch.stack([self.disps[a] for a in src])
                rolling = self.readout > 0
                for _ in range(self.cfg.rs_passes if rolling else 1):
                    tg = targets - self._rs_fill_correction(t, src, src_disps, T, targets, kf_poses, kf_twists) \
                        if rolling else targets
                    fit, rmse = motion_only(kf_poses[src], src_disps, self.rays, self.camera, tg, w, T, iters=8,
                                            width=self.cfg.cauchy_width)
                    # LM only accepts steps that lower the robust cost, so the fit is never worse than its
                    # interpolated start; only a non-finite result falls back
                    if not (np.isfinite(rmse) and torch.isfinite(fit).all()):
                        break
                    T = fit
            if T is init:
                fallbacks += 1
            out[t] = se3.inverse(T).numpy()
        return out, fallbacks

    def _fill_links(self, frames: list[int]) -> Iterator[tuple[int, list[tuple[int, np.ndarray, np.ndarray]]]]:
        """With `fill_preset`, (frame, links) for each non-keyframe in `frames`, in that order, its links made again
        for the fill: flows at that preset both ways between the frame and each keyframe it was linked to, with
        their forward-backward confidence (the tracking pass's links are `flow_preset` flows with a one-way
        photometric confidence); nothing without it. At most `FILL_AHEAD` frames' flows are in flight or held."""
        if not self.cfg.fill_preset:
            return
        preset, tau = self.cfg.fill_preset, self.cfg.fb_tau

        def submit(t: int):
            gray = self._gray(t)
            return t, [(a, self.pool.submit_flow(preset, self.kf_gray[a], gray),
                        self.pool.submit_flow(preset, gray, self.kf_gray[a])) for a, _, _ in self.links[t]]

        queue = deque(submit(t) for t in frames[:FILL_AHEAD])
        rest = iter(frames[FILL_AHEAD:])
        while queue:
            t, flows = queue.popleft()
            nxt = next(rest, None)
            if nxt is not None:
                queue.append(submit(nxt))
            links = []
            for a, fut_f, fut_b in flows:
                f, b = fut_f.result(), fut_b.result()
                links.append((a, self.grid.targets(f), self.grid.pool(forward_backward_confidence(f, b, tau))))
            yield t, links

    def _rs_fill_correction(self, t: int, src: list[int], src_disps: torch.Tensor, T: torch.Tensor,
                            targets: torch.Tensor, poses: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
        """pi_RS - pi_GS [M, P, 2] of non-keyframe t (pose T) seen from keyframes `src` (every keyframe's pose
        `poses` and twist `xi`, `keyframe_twists`): t's twist is the motion between the keyframes around it (the
        last keyframe's own twist past the end)."""
        before = max(k for k, f in enumerate(self.kf_frames) if f <= t)
        if before + 1 < len(self.kf_frames):
            gap = self.kf_frames[before + 1] - self.kf_frames[before]
            xi_t = se3.log(poses[before + 1] @ se3.inverse(poses[before])) / max(gap, 1)
        else:
            xi_t = xi[before]
        M = len(src)
        return rs_delta(poses[src], T.expand(M, 4, 4), xi[src], xi_t.expand(M, 6), src_disps, self.rays, targets,
                        self.camera, self.readout, self.th)

    def _result(self, poses: np.ndarray, fallbacks: int) -> TrackResult:
        gh, gw = self.grid.gh, self.grid.gw
        depth = {f: (1.0 / self.disps[k].clamp(min=1e-9)).numpy().reshape(gh, gw).astype(np.float32)
                 for k, f in enumerate(self.kf_frames)}
        for f in self.kf_frames:  # a lone keyframe has no P_k: call it static
            self.result_prob.setdefault(f, np.zeros((self.H, self.W), np.float32))
        return TrackResult(poses, list(self.kf_frames), self.graph.pairs(), self.result_prob, self.result_objects,
                           depth, self.log, self.metric, self.feedback_used, fallbacks, self.intrinsics, self.focal,
                           self.seed_log, self.restarts, (self.tw, self.th),
                           [self.sigmas.get(k, self.cfg.sigma) for k in range(len(self.kf_frames))],
                           {**self.rolling, "readout": self.readout})

"""The tracker's read-ahead: flows started on the workers before the main loop asks for them.

Once a frame is keyframe k, the flows from it to the next `FLOW_AHEAD` frames start on the workers
(`ReadAhead.start`). As each comes in, and once k has its P_k (`probability_ready`: without it a walker's
flow would make most guesses wrong), the read-ahead guesses "keyframe or not" for it with the tracker's
keyframe rule; the first frame guessed a keyframe, after frames that all said no, gets the flows a new
keyframe needs started too (`start_keyframe_flows`). A new keyframe bumps the generation counter: the
guesses and flows of the older one are void and their waiting tasks cancelled.

Nothing here decides: the main loop takes what it needs (`flow_from_keyframe`, `keyframe_flows`) and
makes every decision itself, and a guess that was wrong only means its flows are dropped. The flows are the
same either way, only their timing changes, so the result is the same with any number of workers.
"""

from __future__ import annotations

import threading
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from dlrecon.config import TrackConfig
from dlrecon.flow.dis import FlowPool, photometric_confidence
from dlrecon.tracking.keyframes import KeyframeSelector, confident_fraction, flow_magnitude

FLOW_AHEAD = 4           # frames whose flow to a new keyframe is started while its BA runs
URGENT, NEEDED, READ_AHEAD = 0, 1, 2   # worker queue priorities: what the main thread waits for next first


@dataclass
class KeyframeFlows:
    """The flows a new keyframe needs, as futures of `FlowPool` (see `ReadAhead.start_keyframe_flows`)."""

    fwd: Optional[Future]                            # last keyframe -> new at `edge_flow_preset` (None: the frame flow serves)
    bwd: Future                                      # new -> last keyframe
    older: list[tuple[int, Future, Future]]          # (keyframe m, m -> new, new -> m) for the keyframes before the last
    pending: list[tuple[int, Future, np.ndarray]]    # (frame, new -> frame, its grey image) since the last keyframe

    def futures(self) -> list[Future]:
        return [f for f in (self.fwd, self.bwd) if f is not None] + \
            [f for _, a, b in self.older for f in (a, b)] + [f for _, f, _ in self.pending]


class ReadAhead:
    """The grey images and the early flows of one tracking pass.

    gray(frame): the grey image of a frame at the tracking resolution; keyframe_gray: the tracker's list
    of its keyframes' grey images (read, never written); static_share(frame): 1 - P_k of the keyframe at
    `frame` at the tracking resolution for the keyframe rule (1.0 without P), or None while that P_k is
    awaited. `pool` is the flow pool the tasks run on (set it before the pass).
    """

    def __init__(self, cfg: TrackConfig, count: int, gray: Callable[[int], np.ndarray],
                 keyframe_gray: list[np.ndarray], selector: KeyframeSelector,
                 static_share: Callable[[int], Optional[np.ndarray | float]], pool: FlowPool):
        self.cfg, self.count, self.selector, self.pool = cfg, count, selector, pool
        self._load, self._keyframe_gray, self._static_share = gray, keyframe_gray, static_share
        self._grays: dict[int, np.ndarray] = {}      # grey images of the frames the flow workers read ahead
        self._ahead: dict[int, Future] = {}           # frame -> (flow, confidence) from the last keyframe, started early
        self._lock = threading.Lock()                 # guards the guesses below
        self._generation = 0                          # bumped by each new keyframe: older guesses are void
        self._decided: dict[int, bool] = {}           # frame -> the guess "keyframe"
        self._guessed: dict[int, KeyframeFlows] = {}  # frame -> the keyframe flows started for it on that guess
        self._flows_ahead: dict[int, tuple[np.ndarray, np.ndarray]] = {}   # read-ahead (flow, confidence) in so far
        self._key: Optional[tuple] = None             # (ordinal, frame, grey image) of the keyframe read ahead from

    # ----- grey images and frame flows
    def gray(self, frame: int) -> np.ndarray:
        """The grey image of `frame`, kept until the main loop has passed the frame (the workers read ahead)."""
        gray = self._grays.get(frame)
        if gray is None:
            gray = self._grays[frame] = self._load(frame)
        return gray

    def take(self, frame: int) -> np.ndarray:
        """The main loop reaches `frame`: its grey image; the images of it and earlier frames are let go."""
        gray = self.gray(frame)
        for old in [f for f in list(self._grays) if f <= frame]:   # workers may add frames meanwhile
            self._grays.pop(old, None)
        return gray

    def frame_flow(self, ref: np.ndarray, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """Flow (`flow_preset`) from a keyframe's grey image to `frame` and its one-way confidence."""
        gray = self.gray(frame)
        f = self.pool.flow(self.cfg.flow_preset, ref, gray)
        return f, photometric_confidence(ref, gray, f, self.cfg.photo_tau)

    def flow_from_keyframe(self, frame: int, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`frame_flow` from the last keyframe (grey `ref`) to `frame`: read ahead, or made now."""
        ahead = self._ahead.pop(frame, None)
        return ahead.result() if ahead is not None else self.frame_flow(ref, frame)

    # ----- reading ahead from a new keyframe
    def start(self, frame: int, gray: np.ndarray, k: int) -> None:
        """Once `frame` is keyframe k (ordinal), the flows from it to the next `FLOW_AHEAD` frames start on
        the workers; whatever was read ahead from the keyframe before is dropped."""
        with self._lock:
            self._generation += 1
            for fut in self._ahead.values():
                fut.cancel()
            for job in self._guessed.values():
                for fut in job.futures():
                    fut.cancel()
            self._guessed, self._decided, self._ahead, self._flows_ahead = {}, {}, {}, {}
            self._key = None
            if self.pool.executor is None:   # no workers: nothing would run ahead, every flow is made when needed
                return
            self._key = (k, frame, gray)
            last = min(self.count, frame + 1 + min(FLOW_AHEAD, self.cfg.keyframe_max_gap))
            self._ahead = {t: self.pool.submit(self._task, self._generation, k, frame, gray, t, priority=READ_AHEAD)
                           for t in range(frame + 1, last)}

    def probability_ready(self, k: int) -> None:
        """Keyframe k has (new) P_k: the guesses that waited for it are made."""
        with self._lock:
            if self._key is not None and self._key[0] == k:
                self._guess(*self._key)

    def _task(self, generation: int, k: int, frame: int, gray: np.ndarray, t: int):
        """A read-ahead flow from keyframe k (at `frame`) to frame t, then the guesses."""
        f, conf = self.frame_flow(gray, t)
        with self._lock:
            if generation == self._generation:
                self._flows_ahead[t] = (f, conf)
                self._guess(k, frame, gray)
        return f, conf

    def _guess(self, k: int, frame: int, gray: np.ndarray) -> None:
        """(under the lock) Guess "keyframe or not" for every read-ahead flow that is in, with the P_k of
        keyframe k (at `frame`) as it is now, then start the next keyframe's flows on the first yes."""
        share = self._static_share(frame)
        if share is None:
            return   # `probability_ready` calls again once P_k is there
        for t, (f, conf) in self._flows_ahead.items():
            if t not in self._decided:
                self._decided[t] = self.selector.is_keyframe(t, frame, flow_magnitude(f, conf * share),
                                                             confident_fraction(conf))
        self._guess_next(k, frame, gray)

    def _guess_next(self, k: int, frame: int, gray: np.ndarray) -> None:
        """(under the lock) The first read-ahead frame whose guess says keyframe, after frames that all
        said no, gets its keyframe flows started (those `keyframe_flows` would start)."""
        for t in range(frame + 1, frame + 1 + FLOW_AHEAD):
            if t not in self._decided:
                return
            if self._decided[t]:
                if t not in self._guessed:
                    self._guessed[t] = self.start_keyframe_flows(k, gray, self.gray(t),
                                                                 [(u, self.gray(u)) for u in range(frame + 1, t)],
                                                                 READ_AHEAD)
                return

    # ----- a new keyframe's flows
    def start_keyframe_flows(self, last: int, ref: np.ndarray, gray: np.ndarray, pending: list,
                             priority: int = NEEDED) -> KeyframeFlows:
        """Submit the flows a new keyframe (grey image `gray`) needs when keyframe `last` (grey `ref`) was
        the last one and `pending` [(frame, grey)] came between: to and from `last` at `edge_flow_preset`
        (the forward one only when that preset is not `flow_preset`), both ways to the `graph_previous` - 1
        keyframes before `last`, and from the new keyframe to each pending frame at `flow_preset`."""
        edge = self.cfg.edge_flow_preset

        def submit(preset, a, b):
            return self.pool.submit_flow(preset, a, b, priority=priority)
        fwd = submit(edge, ref, gray) if edge != self.cfg.flow_preset else None
        bwd = submit(edge, gray, ref)
        older = [m for m in range(last - 1, last - self.cfg.graph_previous, -1) if m >= 0]
        older_flows = [(m, submit(edge, self._keyframe_gray[m], gray), submit(edge, gray, self._keyframe_gray[m]))
                       for m in older]
        pending_flows = [(t, submit(self.cfg.flow_preset, gray, g), g) for t, g in pending]
        return KeyframeFlows(fwd, bwd, older_flows, pending_flows)

    def keyframe_flows(self, last: int, frame: int, gray: np.ndarray, pending: list) -> KeyframeFlows:
        """The flows of new keyframe `frame` (grey `gray`) after keyframe `last` with `pending` [(frame, grey)]
        between: those the guess started, if it guessed this frame with the same pending frames, else
        started now."""
        with self._lock:
            job = self._guessed.pop(frame, None)
            if job is not None and [t for t, _, _ in job.pending] != [t for t, _ in pending]:
                job = None
        if job is None:
            job = self.start_keyframe_flows(last, self._keyframe_gray[last], gray, pending)
        return job

"""Dense optical flow with OpenCV's DIS (weights-free) and forward-backward consistency as confidence."""

from __future__ import annotations

import heapq
import itertools
import threading
from concurrent.futures import Future
from typing import Callable

import cv2
import numpy as np

from dlrecon.errors import DlreconError

PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
           "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM, "fine": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}
# "fine": MEDIUM's patch search carried down to the full resolution (MEDIUM stops at half), with a sparser
# patch grid and fewer descent steps to pay for it; then the variational refinement runs once, at the full
# resolution only, with two fixed-point iterations (DIS would run five at every level). On crowd seeds 1, 3
# and moved_box 1 (54 pairs 3-10 frames apart, static pixels against the generator's true flow) 52% of the
# pixels came within 0.25 px (DIS's own five-at-every-level: 55%, MEDIUM: 46%) at 0.68x the time; the
# track stage's ATE over crowd 1-6 / moved_box 1-3 went from a mean 0.427 cm (max 0.71) to 0.391 (0.66).
FINE = {"finest_scale": 0, "patch_stride": 4, "descent_iterations": 12, "refine_iterations": 2}


def to_gray(rgb: np.ndarray) -> np.ndarray:
    """uint8 [H, W, 3] RGB (or already [H, W]) -> uint8 [H, W]."""
    return rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


_GRIDS: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}


def _pixel_grid(H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """(xs, ys) float32 [H, W] pixel coordinates, made once per image size (read-only)."""
    grid = _GRIDS.get((H, W))
    if grid is None:
        ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
        xs.flags.writeable = ys.flags.writeable = False
        grid = _GRIDS[(H, W)] = (xs, ys)
    return grid


def warp(field: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Sample `field` [H, W, C] at x + flow(x) (bilinear; outside the image -> NaN)."""
    H, W = flow.shape[:2]
    xs, ys = _pixel_grid(H, W)
    mx, my = xs + flow[..., 0], ys + flow[..., 1]
    out = cv2.remap(field.astype(np.float32, copy=False), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=np.nan)
    inside = (mx >= 0) & (mx <= W - 1) & (my >= 0) & (my <= H - 1)
    out = out.reshape(H, W, -1)
    out[~inside] = np.nan
    return out


def forward_backward_confidence(forward: np.ndarray, backward: np.ndarray, tau: float) -> np.ndarray:
    """exp(-|f(x) + b(x + f(x))|^2 / (2 tau^2)) per pixel, [H, W] in [0, 1]; 0 where x + f(x) leaves the image.

    forward, backward: [H, W, 2] pixels (image 1 -> 2 and 2 -> 1); tau in pixels.
    """
    back = warp(backward, forward)
    d = forward + back
    err2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]
    conf = np.exp(err2 * np.float32(-0.5 / (tau * tau)))
    conf[~np.isfinite(conf)] = 0.0
    return conf.astype(np.float32, copy=False)


def photometric_confidence(gray1: np.ndarray, gray2: np.ndarray, flow: np.ndarray, tau: float) -> np.ndarray:
    """exp(-(I1(x) - I2(x + f(x)))^2 / (2 tau^2)) per pixel, [H, W] in [0, 1]; 0 outside image 2.

    The cheap confidence (one flow field) used for frames that are not keyframes; tau in grey levels.
    """
    warped = warp(gray2[..., None], flow)[..., 0]
    diff = gray1.astype(np.float32) - warped
    conf = np.exp(-diff * diff / (2 * tau * tau))
    return np.where(np.isfinite(conf), conf, 0.0).astype(np.float32)


class DisFlow:
    """OpenCV DIS flow at a given preset; `__call__(gray1, gray2)` -> flow [H, W, 2] float32 pixels, 1 -> 2."""

    def __init__(self, preset: str = "medium"):
        if preset not in PRESETS:
            raise DlreconError(f"track.flow_preset: unknown DIS preset '{preset}' (one of {', '.join(PRESETS)})")
        self.dis = cv2.DISOpticalFlow.create(PRESETS[preset])
        self.refine = None
        if preset == "fine":
            self.dis.setFinestScale(FINE["finest_scale"])
            self.dis.setPatchStride(FINE["patch_stride"])
            self.dis.setGradientDescentIterations(FINE["descent_iterations"])
            self.refine = cv2.VariationalRefinement.create()
            for name in ("Alpha", "Delta", "Gamma"):   # the weights DIS itself would use at this preset
                getattr(self.refine, "set" + name)(getattr(self.dis, "getVariationalRefinement" + name)())
            self.refine.setFixedPointIterations(FINE["refine_iterations"])
            self.refine.setSorIterations(5)             # DIS's own inner count
            self.dis.setVariationalRefinementIterations(0)

    def __call__(self, gray1: np.ndarray, gray2: np.ndarray) -> np.ndarray:
        flow = self.dis.calc(gray1, gray2, None)
        return flow if self.refine is None else self.refine.calc(gray1, gray2, flow)

    def pair(self, gray1: np.ndarray, gray2: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(forward [H, W, 2], backward [H, W, 2], forward confidence [H, W]) between two grey images."""
        f = self(gray1, gray2)
        b = self(gray2, gray1)
        return f, b, forward_backward_confidence(f, b, tau)


class FlowPool:
    """DIS flows computed on worker threads (OpenCV releases the GIL while it computes, so on two cores
    two flows, or a flow and the BA's torch work, run at once). Each thread keeps its own DisFlow per
    preset (one DIS object must not run two flows at a time). Tasks wait in a priority queue: a lower
    `priority` runs first, equal ones in the order they came (the tracker puts the work its main thread
    waits for next ahead of flows it reads ahead). With `workers` <= 1 every task runs at once in the
    calling thread; either way the flows are the same."""

    def __init__(self, workers: int):
        self.local = threading.local()
        self.executor = _PriorityExecutor(workers) if workers > 1 else None

    def flow(self, preset: str, gray1: np.ndarray, gray2: np.ndarray) -> np.ndarray:
        """Flow 1 -> 2 [H, W, 2] in the calling thread, with that thread's DIS object for `preset`."""
        cache = self.local.__dict__
        if preset not in cache:
            cache[preset] = DisFlow(preset)
        return cache[preset](gray1, gray2)

    def submit(self, fn: Callable, *args, priority: int = 1) -> Future:
        """fn(*args) on a worker (inside it, `flow` uses the worker's own DIS objects); a finished future
        without workers. An exception is raised by the future's `result()`."""
        if self.executor is None:
            fut: Future = Future()
            try:
                fut.set_result(fn(*args))
            except Exception as exc:  # noqa: BLE001 - handed to the caller through result()
                fut.set_exception(exc)
            return fut
        return self.executor.submit(priority, fn, args)

    def submit_flow(self, preset: str, gray1: np.ndarray, gray2: np.ndarray, priority: int = 1) -> Future:
        return self.submit(self.flow, preset, gray1, gray2, priority=priority)

    def close(self) -> None:
        if self.executor is not None:
            self.executor.shutdown()
            self.executor = None


class _PriorityExecutor:
    """`workers` threads taking (priority, arrival) order from one heap of tasks; a task whose future was
    cancelled before it started is skipped. `shutdown` cancels what has not started and joins the threads."""

    def __init__(self, workers: int):
        self.heap: list = []
        self.count = itertools.count()
        self.cond = threading.Condition()
        self.closed = False
        self.threads = [threading.Thread(target=self._work, name=f"dis-{i}", daemon=True) for i in range(workers)]
        for t in self.threads:
            t.start()

    def submit(self, priority: int, fn: Callable, args: tuple) -> Future:
        fut: Future = Future()
        with self.cond:
            if self.closed:
                raise RuntimeError("the flow pool is closed")
            heapq.heappush(self.heap, (priority, next(self.count), fut, fn, args))
            self.cond.notify()
        return fut

    def _work(self) -> None:
        while True:
            with self.cond:
                while not self.heap and not self.closed:
                    self.cond.wait()
                if not self.heap:
                    return
                _, _, fut, fn, args = heapq.heappop(self.heap)
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(fn(*args))
            except BaseException as exc:  # noqa: BLE001 - handed to the caller through result()
                fut.set_exception(exc)

    def shutdown(self) -> None:
        with self.cond:
            self.closed = True
            for _, _, fut, _, _ in self.heap:
                fut.cancel()
            self.heap.clear()
            self.cond.notify_all()
        for t in self.threads:
            t.join()

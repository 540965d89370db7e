"""The focal length of an uncalibrated camera from the fundamental matrices of a few frame pairs.

With the right calibration K, E = K^T F K is an essential matrix: its two non-zero singular values are
equal (Mendonca and Cipolla's self-calibration criterion). With square pixels and the principal point at
the image centre (what the ingest guess assumes too), K has one unknown, the focal length f, and the
defect (s1 - s2) / s1 of K(f)^T F K(f), summed over pairs, is a one-dimensional cost: searched over a log
grid around the guess, then refined by golden section. Pure translation (F = [e]x for every f) and a
motion about the optical axis say nothing about f; several pairs spread over the first frames, each with
a rotation of its own, are what makes the minimum sharp.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np


def calibration(f: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def essential_defect(F: np.ndarray, f: float, cx: float, cy: float) -> float:
    """(s1 - s2) / s1 of the singular values of K(f)^T F K(f): 0 for a true essential matrix."""
    K = calibration(f, cx, cy)
    s = np.linalg.svd(K.T @ F @ K, compute_uv=False)
    return float((s[0] - s[1]) / max(s[0], 1e-300))


def focal_cost(Fs: Sequence[np.ndarray], weights: Sequence[float], f: float, cx: float, cy: float) -> float:
    return float(sum(w * essential_defect(F, f, cx, cy) for F, w in zip(Fs, weights)) / max(sum(weights), 1e-300))


def focal_from_fundamentals(Fs: Sequence[np.ndarray], cx: float, cy: float, guess: float,
                            weights: Optional[Sequence[float]] = None, span: float = 4.0,
                            steps: int = 121) -> tuple[float, float]:
    """(focal length in pixels, its cost) minimising the summed essential-matrix defect of fundamental
    matrices Fs (pixel coordinates of one camera, principal point cx, cy) over [guess / span, guess * span]."""
    if not Fs:
        raise ValueError("focal_from_fundamentals needs at least one fundamental matrix")
    w = [1.0] * len(Fs) if weights is None else list(weights)
    logs = np.linspace(math.log(guess / span), math.log(guess * span), steps)
    costs = [focal_cost(Fs, w, math.exp(x), cx, cy) for x in logs]
    i = int(np.argmin(costs))
    a, b = logs[max(i - 1, 0)], logs[min(i + 1, steps - 1)]
    g = (math.sqrt(5) - 1) / 2
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = focal_cost(Fs, w, math.exp(c), cx, cy), focal_cost(Fs, w, math.exp(d), cx, cy)
    for _ in range(40):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = focal_cost(Fs, w, math.exp(c), cx, cy)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = focal_cost(Fs, w, math.exp(d), cx, cy)
    x = 0.5 * (a + b)
    return math.exp(x), focal_cost(Fs, w, math.exp(x), cx, cy)

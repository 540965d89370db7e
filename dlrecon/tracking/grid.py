"""The reduced pixel grid of the bundle adjustment: one cell per factor x factor block of the tracking image."""

from __future__ import annotations

import cv2
import numpy as np


class Grid:
    """Cells of `factor` x `factor` pixels over a width x height image (a ragged border is dropped).

    `coords` [P, 2] are the cell centres in image pixels (x, y), P = gh * gw, row-major.
    """

    def __init__(self, width: int, height: int, factor: int):
        self.factor = factor
        self.gw, self.gh = width // factor, height // factor
        if self.gw < 2 or self.gh < 2:
            raise ValueError(f"image {width}x{height} is too small for a BA grid of factor {factor}")
        ys, xs = np.mgrid[0:self.gh, 0:self.gw]
        half = (factor - 1) / 2
        self.coords = np.stack([xs * factor + half, ys * factor + half], -1).reshape(-1, 2).astype(np.float64)

    @property
    def size(self) -> int:
        return self.gh * self.gw

    def pool(self, field: np.ndarray) -> np.ndarray:
        """Mean of each cell of field [H, W] or [H, W, C] -> [P] or [P, C]."""
        f = self.factor
        crop = np.asarray(field, np.float64)[: self.gh * f, : self.gw * f]
        if crop.ndim == 2 or (crop.ndim == 3 and crop.shape[2] <= 4):
            # an integer-factor INTER_AREA resize is the exact block mean, ~15x faster than reshape + mean
            cells = cv2.resize(np.ascontiguousarray(crop), (self.gw, self.gh), interpolation=cv2.INTER_AREA)
        else:
            cells = crop.reshape(self.gh, f, self.gw, f, *crop.shape[2:]).mean((1, 3))
        return cells.reshape(self.size, *crop.shape[2:])

    def pool_valid(self, field: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean over the valid pixels of each cell -> (values [P], fraction of valid pixels [P])."""
        frac = self.pool(valid.astype(np.float64))
        total = self.pool(np.where(valid, field, 0.0))
        return np.where(frac > 0, total / np.maximum(frac, 1e-12), 0.0), frac

    def spread(self, values: np.ndarray, height: int, width: int) -> np.ndarray:
        """Back from the grid to pixels: values [P] written over each cell's
        factor x factor pixels, the ragged border repeating the last cells -> [height, width] (values' dtype)."""
        f = self.factor
        dense = np.repeat(np.repeat(np.asarray(values).reshape(self.gh, self.gw), f, 0), f, 1)
        return np.pad(dense, ((0, height - dense.shape[0]), (0, width - dense.shape[1])), mode="edge")

    def targets(self, flow: np.ndarray) -> np.ndarray:
        """Where each cell centre lands under flow [H, W, 2] (mean flow of the cell), [P, 2] pixels."""
        return self.coords + self.pool(flow)

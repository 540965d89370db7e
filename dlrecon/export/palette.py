"""A fixed colour per object id, the same in every export, preview and report."""

from __future__ import annotations

import numpy as np

# Golden-ratio hue steps give neighbouring ids distinct colours; label 0 (no object) is mid grey.
_GOLDEN = 0.618033988749895
NONE_COLOR = (0.5, 0.5, 0.5)


def _hsv_to_rgb(h: np.ndarray, s: float, v: np.ndarray) -> np.ndarray:
    i = np.floor(h * 6.0).astype(int) % 6
    f = h * 6.0 - np.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = np.stack([np.stack(c, -1) for c in ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))])
    return table[i, np.arange(len(h))]


def label_colors(labels: np.ndarray) -> np.ndarray:
    """Object ids [...] int -> RGB [..., 3] float32 in [0, 1]; id 0 is grey, equal ids equal colours."""
    labels = np.asarray(labels)
    flat = labels.reshape(-1).astype(np.int64)
    hue = (flat * _GOLDEN) % 1.0
    value = np.where(flat % 2 == 0, 0.95, 0.75)  # alternate brightness too, for ids whose hues come close
    rgb = _hsv_to_rgb(hue, 0.75, value)
    rgb[flat == 0] = NONE_COLOR
    return rgb.reshape(labels.shape + (3,)).astype(np.float32)


def label_image(labels: np.ndarray) -> np.ndarray:
    """A label map [H, W] -> uint8 RGB [H, W, 3] picture in the palette."""
    return np.round(label_colors(labels) * 255).astype(np.uint8)

"""The pictures dlrecon writes for people to look at: one palette for object ids, one colour map for
probabilities, one for depth, and one PNG writer, shared by the stages' previews, the exports and the report."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from dlrecon.errors import DlreconError

# PNG settings of every PNG dlrecon writes: zlib level 1 and the "up" filter on every row. Against libpng's
# adaptive filter choice (640x480 frames of a generated scene, OpenCV 5.1): writing 43-48 -> 35-37 ms, reading
# 15 -> 11 ms, files 5% larger; uint16 label maps: writing 10 -> 4 ms, same size. An OpenCV without the filter
# flag keeps its default.
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1] + (
    [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP] if hasattr(cv2, "IMWRITE_PNG_FILTER") else [])

# Golden-ratio hue steps give neighbouring ids distinct colours; label 0 (no object) is mid grey.
_GOLDEN = 0.618033988749895
NONE_COLOR = (0.5, 0.5, 0.5)
PROBABILITY_COLORMAP = cv2.COLORMAP_INFERNO  # probabilities: black = static (0), yellow = dynamic (1)
DEPTH_COLORMAP = cv2.COLORMAP_VIRIDIS        # depth: near bright, far dark, no measurement black


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Float images in [0, 1] (or uint8 / uint16) [H, W] / [H, W, 3] -> the same for integers, rounded."""
    if image.dtype in (np.uint8, np.uint16):
        return image
    return np.round(np.clip(image, 0.0, 1.0) * 255).astype(np.uint8)


def write_png(path: Path, image: np.ndarray) -> None:
    """Write an RGB [H, W, 3] or single-channel [H, W] image losslessly (uint8, uint16, or float in [0, 1])."""
    image = to_uint8(np.asarray(image))
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), image, PNG_PARAMS):
        raise DlreconError(f"cannot write {path}")


def read_rgb(path: Path) -> np.ndarray | None:
    """An image file as RGB uint8 [H, W, 3] (or its single channel [H, W]), None when missing or unreadable."""
    if not Path(path).is_file():
        return None
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else img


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


def probability_picture(prob: np.ndarray) -> np.ndarray:
    """A probability map [H, W] in [0, 1] as a uint8 RGB picture [H, W, 3] (dark = static, bright = dynamic)."""
    gray = np.round(np.clip(np.nan_to_num(prob), 0.0, 1.0) * 255).astype(np.uint8)
    return cv2.applyColorMap(gray, PROBABILITY_COLORMAP)[..., ::-1].copy()


def depth_picture(depth: np.ndarray) -> np.ndarray:
    """A depth map [H, W] (0 = none) as a uint8 RGB picture [H, W, 3] (near bright, none black)."""
    valid = depth > 0
    out = np.zeros(depth.shape + (3,), np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth[valid], [2, 98])
        t = np.clip((depth - lo) / max(hi - lo, 1e-9), 0.0, 1.0)
        gray = np.round(255 * (1.0 - 0.85 * t)).astype(np.uint8)
        out[valid] = cv2.applyColorMap(gray[valid][:, None], DEPTH_COLORMAP)[:, 0, ::-1]
    return out


def titled_columns(width: int, titles: tuple[str, ...]) -> np.ndarray:
    """A white band [24, width, 3] with one centred title per equal-width column."""
    band = np.full((24, width, 3), 255, np.uint8)
    col = width // len(titles)
    for i, text in enumerate(titles):
        scale = 0.45
        (tw, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        while tw > col - 4 and scale > 0.25:
            scale -= 0.05
            (tw, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        cv2.putText(band, text, (i * col + max(2, (col - tw) // 2), 16), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    (0, 0, 0), 1, cv2.LINE_AA)
    return band


def trajectory_picture(cam_to_world: np.ndarray, keyframes, ground_truth: np.ndarray | None = None,
                       title: str = "camera path") -> np.ndarray:
    """Top view (x-z plane of the first camera: x right, z forward) of camera centres [N, 4, 4], keyframes
    marked, with an already aligned ground truth [N, 4, 4] when given, as a uint8 RGB picture."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = cam_to_world[:, :3, 3]
    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    if ground_truth is not None:
        g = ground_truth[:, :3, 3]
        ax.plot(g[:, 0], g[:, 2], "k-", lw=1, label="ground truth (aligned)")
    ax.plot(c[:, 0], c[:, 2], "r-", lw=1, label="estimate")
    kf = np.asarray(keyframes, np.int64)
    if len(kf):
        ax.plot(c[kf, 0], c[kf, 2], "r.", ms=5, label="keyframes")
    ax.plot(c[:1, 0], c[:1, 2], "go", label="start")
    ax.set_xlabel("x")
    ax.set_ylabel("z")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"{title}: top view")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img

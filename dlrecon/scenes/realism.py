"""Camera effects that make a generated scene look like a camera, not a renderer (`--realism 0|1|2`).

Geometric effects act inside the ray caster (dlrecon/scenes/render.py), so depth, labels and
clean plates see exactly the same camera as the frame:
    blur             exposure as a share of the frame interval; the colour rays of a pixel are spread
                     over it (`blur_samples` instants, each with its own sub-pixel offset)
    rolling_shutter  readout time of the sensor as a share of the frame interval, top row first;
                     rendered in `rs_bands` bands of rows, each at its own instant
    distortion       OpenCV's radial-tangential model (k1, k2, p1, p2) on normalised coordinates; every
                     pixel's ray is the undistorted direction of its (distorted) position
Photometric effects act on the rendered image, identically on frame and clean plate:
    vignetting       share of light lost in the image corners (falls off with the squared radius)
    exposure_drift   amplitude, in stops, of a smooth gain drift over time (periods 3-11 s)
    wb_drift         amplitude of the smooth drift of the red and blue gains (white balance)
    noise            read noise in 8-bit units at black, plus shot noise (variance 2 noise^2 x signal);
                     0 keeps the original gaussian noise of 2/255
Video: h264_crf is the x264 quality of video.mp4 (None keeps OpenCV's mp4v, the original).

The ground-truth pose of frame i is the camera at time i / fps: the middle of the exposure of the middle
row. Depth and labels are the centre rays at that instant (per row band with rolling shutter).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from dlrecon.errors import DlreconError


@dataclass(frozen=True)
class CameraEffects:
    blur: float = 0.0                 # exposure / frame interval, 0 = off (a global instantaneous shutter)
    blur_samples: int = 4             # instants the exposure is sampled at (one colour ray each)
    rolling_shutter: float = 0.0      # readout time / frame interval, 0 = off (global shutter)
    rs_bands: int = 16                # row bands rendered at their own instant
    exposure_drift: float = 0.0       # stops
    wb_drift: float = 0.0             # relative gain of red and blue
    vignetting: float = 0.0           # share of light lost in the corners
    distortion: tuple = (0.0, 0.0, 0.0, 0.0)  # k1, k2, p1, p2 (OpenCV model, normalised coordinates)
    noise: float = 0.0                # read noise, 8-bit units; 0 = the original 2/255 gaussian noise
    h264_crf: int | None = None       # x264 constant rate factor of video.mp4; None = mp4v (original)

    @property
    def geometric(self) -> bool:
        """Whether the ray caster must do more than the original single-instant pinhole render."""
        return self.blur > 0 or self.rolling_shutter > 0 or any(self.distortion)

    @property
    def any(self) -> bool:
        """Whether any effect is on (sample and band counts of effects that are off do not count)."""
        return (self.geometric or self.exposure_drift > 0 or self.wb_drift > 0 or self.vignetting > 0
                or self.noise > 0 or self.h264_crf is not None)

    def check(self) -> "CameraEffects":
        if not (0 <= self.blur <= 1 and 0 <= self.rolling_shutter <= 1):
            raise DlreconError("blur and rolling shutter are shares of the frame interval: 0..1")
        if self.blur_samples < 1 or self.rs_bands < 1:
            raise DlreconError("blur samples and rolling-shutter bands must be >= 1")
        if min(self.exposure_drift, self.wb_drift, self.vignetting, self.noise) < 0 or self.vignetting >= 1:
            raise DlreconError("exposure drift, white-balance drift and noise must be >= 0, vignetting in 0..1")
        if len(self.distortion) != 4 or not all(np.isfinite(self.distortion)):
            raise DlreconError("distortion must be four numbers k1,k2,p1,p2")
        if self.h264_crf is not None and not 0 <= self.h264_crf <= 51:
            raise DlreconError("h264 crf must lie in 0..51")
        return self

    def to_dict(self) -> dict:
        d = asdict(self)
        d["distortion"] = list(self.distortion)
        return d


# What each realism level sets (docs: tools/make_scene.py --help and README's generator section).
LEVELS = {
    0: CameraEffects(),
    1: CameraEffects(blur=0.5, blur_samples=4, exposure_drift=0.15, vignetting=0.2, noise=3.0),
    2: CameraEffects(blur=0.8, blur_samples=8, rolling_shutter=0.5, rs_bands=24, exposure_drift=0.35, wb_drift=0.06,
                     vignetting=0.4, distortion=(-0.12, 0.03, 0.0006, -0.0004), noise=5.0, h264_crf=28),
}


def effects_for(level: int, **overrides) -> CameraEffects:
    """The level's effects with some fields replaced (None values are ignored; h264_crf=-1 turns H.264 off)."""
    if level not in LEVELS:
        raise DlreconError(f"realism level must be one of {sorted(LEVELS)}, got {level}")
    fields = {k: v for k, v in overrides.items() if v is not None}
    if fields.get("h264_crf") == -1:
        fields["h264_crf"] = None
    if "distortion" in fields:
        fields["distortion"] = tuple(float(d) for d in fields["distortion"])
    return replace(LEVELS[level], **fields).check()


# ---- lens model (OpenCV's, so that cv2.undistort* undoes it) ----

def distort_normalized(x: np.ndarray, y: np.ndarray, dist) -> tuple[np.ndarray, np.ndarray]:
    """Ideal normalised coordinates (x, y) -> distorted ones, same shapes. dist = (k1, k2, p1, p2)."""
    k1, k2, p1, p2 = dist
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def undistort_normalized(xd: np.ndarray, yd: np.ndarray, dist, iterations: int = 30):
    """Inverse of distort_normalized by fixed-point iteration (converges for lens-like distortion)."""
    k1, k2, p1, p2 = dist
    x, y = np.array(xd, np.float64), np.array(yd, np.float64)
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x, y = (xd - dx) / radial, (yd - dy) / radial
    return x, y


def distort_pixels(uv: np.ndarray, K: np.ndarray, dist) -> np.ndarray:
    """Pinhole pixel positions [N, 2] -> where the distorted camera sees the same rays [N, 2]."""
    x = (uv[:, 0] - K[0, 2]) / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    xd, yd = distort_normalized(x, y, dist)
    return np.stack([xd * K[0, 0] + K[0, 2], yd * K[1, 1] + K[1, 2]], 1)


# ---- photometric effects ----

def _smooth(t: float, seed: int, stream: int) -> float:
    """A smooth pseudo-random signal in [-1, 1] of time t seconds (periods 3-11 s)."""
    rng = np.random.default_rng([seed, 21, stream])
    periods = np.array([11.0, 6.5, 3.0])
    phases = rng.uniform(0, 2 * np.pi, 3)
    w = np.array([1.0, 0.6, 0.3])
    return float((w * np.sin(2 * np.pi * t / periods + phases)).sum() / w.sum())


def photometric_gain(fx: CameraEffects, seed: int, t: float, height: int, width: int, K: np.ndarray) -> np.ndarray:
    """Per-pixel, per-channel gain [H, W, 3] float32 of vignetting, exposure and white balance at time t."""
    gain = np.ones((height, width, 3), np.float32)
    if fx.vignetting > 0:
        v, u = np.mgrid[0:height, 0:width].astype(np.float32)
        r2 = (u - K[0, 2]) ** 2 + (v - K[1, 2]) ** 2
        r2_corner = max(K[0, 2], width - 1 - K[0, 2]) ** 2 + max(K[1, 2], height - 1 - K[1, 2]) ** 2
        gain *= (1.0 - fx.vignetting * r2 / r2_corner)[..., None]
    if fx.exposure_drift > 0:
        gain *= np.float32(2.0 ** (fx.exposure_drift * _smooth(t, seed, 0)))
    if fx.wb_drift > 0:
        wb = np.array([1 + fx.wb_drift * _smooth(t, seed, 1), 1.0, 1 + fx.wb_drift * _smooth(t, seed, 2)], np.float32)
        gain *= wb[None, None]
    return gain


def noise_sigma(fx: CameraEffects, image: np.ndarray) -> np.ndarray | float:
    """Noise standard deviation ([0, 1] units) for an image [H, W, 3] in [0, 1] (read + shot noise)."""
    s = fx.noise / 255.0
    return np.sqrt(s * s * (1.0 + 2.0 * np.clip(image, 0.0, 1.0))).astype(np.float32)

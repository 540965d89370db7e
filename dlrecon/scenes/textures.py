"""Procedural texture images for the generated rooms, and bilinear lookup in metres.

Textures are baked once per scene into float32 RGB images ([Ht, Wt, 3] in [0, 1]) at a
fixed texel size, then sampled per ray hit. Patterns are multi-scale (value noise from
several octaves, tiles, stripes, posters) so that optical flow and feature matching have
something to lock on at 320x240, and every object gets its own base hue so colour
segmentation has a chance (pure checkers would break it).
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass

import cv2
import numpy as np

TEXEL_M = 0.008  # texel size of baked textures, metres (a 320x240 pixel at 2 m covers ~8 mm)


@dataclass
class Texture:
    """A baked RGB image addressed in metres; wraps around (tiles) outside its extent."""

    image: np.ndarray  # [Ht, Wt, 3] float32 RGB in [0, 1]
    texel_m: float = TEXEL_M

    def sample(self, u_m: np.ndarray, v_m: np.ndarray) -> np.ndarray:
        """Bilinear colour at surface coordinates (u right, v down the image), metres -> [M, 3]."""
        h, w = self.image.shape[:2]
        x = u_m.astype(np.float32) / self.texel_m - 0.5
        y = v_m.astype(np.float32) / self.texel_m - 0.5
        x0 = np.floor(x)
        y0 = np.floor(y)
        fx = (x - x0)[:, None]
        fy = (y - y0)[:, None]
        x0 = x0.astype(np.int64) % w
        y0 = y0.astype(np.int64) % h
        x1 = (x0 + 1) % w
        y1 = (y0 + 1) % h
        flat = self.image.reshape(-1, 3)
        c00 = flat[y0 * w + x0]
        c01 = flat[y0 * w + x1]
        c10 = flat[y1 * w + x0]
        c11 = flat[y1 * w + x1]
        top = c00 + (c01 - c00) * fx
        bot = c10 + (c11 - c10) * fx
        return top + (bot - top) * fy


def hue_color(hue: float, sat: float = 0.5, val: float = 0.7) -> np.ndarray:
    """RGB [3] float32 for a hue in [0, 1)."""
    return np.array(colorsys.hsv_to_rgb(hue % 1.0, sat, val), dtype=np.float32)


def value_noise(rng: np.random.Generator, h: int, w: int, cell_px: float) -> np.ndarray:
    """One octave of smooth value noise [h, w] in [0, 1]: a random lattice every cell_px, cubic upsampled."""
    gh = max(2, int(np.ceil(h / cell_px)) + 2)
    gw = max(2, int(np.ceil(w / cell_px)) + 2)
    grid = rng.random((gh, gw), dtype=np.float32)
    big = cv2.resize(grid, (int(gw * cell_px), int(gh * cell_px)), interpolation=cv2.INTER_CUBIC)
    return np.clip(big[:h, :w], 0.0, 1.0)


def fractal_noise(rng: np.random.Generator, h: int, w: int, cells=(96, 32, 12, 4), gain: float = 0.55) -> np.ndarray:
    """Multi-scale value noise [h, w] in [0, 1]; cells are lattice spacings in texels, coarse first."""
    acc = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for cell in cells:
        acc += amp * value_noise(rng, h, w, cell)
        total += amp
        amp *= gain
    acc /= total
    lo, hi = np.percentile(acc, [1, 99])
    return np.clip((acc - lo) / max(hi - lo, 1e-6), 0.0, 1.0)


def _tint(base: np.ndarray, shade: np.ndarray, lo: float = 0.55, hi: float = 1.25) -> np.ndarray:
    """Base colour [3] modulated by a [h, w] shade in [0, 1] -> [h, w, 3]."""
    return np.clip(base[None, None, :] * (lo + (hi - lo) * shade[..., None]), 0.0, 1.0)


def size_px(extent_m: float) -> int:
    return max(16, int(np.ceil(extent_m / TEXEL_M)))


def floor_tiles(rng, w_m: float, h_m: float, hue: float, tile_m: float = 0.45) -> Texture:
    """Tiles with per-tile colour jitter, dark grout and fine marble-like noise."""
    h, w = size_px(h_m), size_px(w_m)
    base = hue_color(hue, 0.35, 0.7)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32) * TEXEL_M
    tx, ty = np.floor(xx / tile_m).astype(int), np.floor(yy / tile_m).astype(int)
    # mostly brightness jitter per tile: strong per-tile hue changes would act like checkers
    bright = rng.random((ty.max() + 1, tx.max() + 1, 1), dtype=np.float32)
    tint = rng.random((ty.max() + 1, tx.max() + 1, 3), dtype=np.float32)
    tile_col = base[None, None] * (0.8 + 0.3 * bright[ty, tx] + 0.1 * tint[ty, tx])
    fine = fractal_noise(rng, h, w, cells=(40, 12, 4, 2))
    veins = np.abs(np.sin((xx + yy) * 9.0 + 6.0 * fractal_noise(rng, h, w, cells=(60, 20)))) ** 0.3
    img = tile_col * (0.65 + 0.25 * fine[..., None] + 0.15 * veins[..., None])
    gx, gy = (xx % tile_m), (yy % tile_m)
    grout = (np.minimum(gx, tile_m - gx) < 0.012) | (np.minimum(gy, tile_m - gy) < 0.012)
    img[grout] = base * 0.3
    return Texture(np.clip(img, 0, 1).astype(np.float32))


def poster_image(rng, h: int, w: int, hue: float) -> np.ndarray:
    """A colourful high-contrast 'print': saturated noise, discs and bars, with a frame. [h, w, 3]."""
    hues = (hue + rng.random(3) * 0.5) % 1.0
    img = np.zeros((h, w, 3), np.float32)
    for k in range(3):
        img += (fractal_noise(rng, h, w, cells=(48, 16, 6, 3))[..., None] ** 2) * hue_color(hues[k], 0.85, 1.0)
    img /= 1.5
    for _ in range(int(rng.integers(4, 9))):
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        radius = int(rng.integers(max(3, min(h, w) // 20), max(4, min(h, w) // 5)))
        col = tuple(float(c) for c in hue_color(rng.random(), 0.9, rng.uniform(0.2, 1.0)))
        cv2.circle(img, centre, radius, col, -1, lineType=cv2.LINE_AA)
    for _ in range(int(rng.integers(3, 7))):
        p0 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        p1 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        col = tuple(float(c) for c in hue_color(rng.random(), 0.8, rng.uniform(0.1, 0.9)))
        cv2.line(img, p0, p1, col, int(rng.integers(2, 8)), lineType=cv2.LINE_AA)
    border = max(3, min(h, w) // 25)
    img[:border], img[-border:], img[:, :border], img[:, -border:] = 0.1, 0.1, 0.1, 0.1
    return np.clip(img, 0, 1)


def wall_paper(rng, w_m: float, h_m: float, hue: float, n_posters: int = 2) -> Texture:
    """Two-tone stripes of varying width over multi-scale noise, plus framed posters."""
    h, w = size_px(h_m), size_px(w_m)
    base = hue_color(hue, 0.4, 0.75)
    alt = hue_color(hue + 0.06, 0.55, 0.55)
    xx = np.arange(w, dtype=np.float32) * TEXEL_M
    stripe = (np.sin(xx * 11.0 + 2.0 * np.sin(xx * 1.7)) > 0.2).astype(np.float32)[None, :]
    noise = fractal_noise(rng, h, w)
    mix = stripe[..., None]
    img = (base * (1 - mix) + alt * mix) * (0.6 + 0.6 * noise[..., None])
    # skirting board along the bottom of the wall (v grows downwards from the ceiling)
    skirt = int(0.12 / TEXEL_M)
    img[-skirt:] = hue_color(hue + 0.5, 0.3, 0.35) * (0.8 + 0.4 * fractal_noise(rng, skirt, w, cells=(30, 8)))[..., None]
    for _ in range(n_posters):
        pw = int(rng.uniform(0.5, 1.1) / TEXEL_M)
        ph = int(rng.uniform(0.4, 0.9) / TEXEL_M)
        x0 = int(rng.integers(0, max(1, w - pw)))
        y0 = int(rng.uniform(0.25, 0.55) * h)
        y0 = min(y0, h - ph - skirt - 1)
        img[y0:y0 + ph, x0:x0 + pw] = poster_image(rng, ph, pw, rng.random())[: h - y0, : w - x0]
    return Texture(np.clip(img, 0, 1).astype(np.float32))


def ceiling_panels(rng, w_m: float, h_m: float, hue: float, panel_m: float = 0.6) -> Texture:
    h, w = size_px(h_m), size_px(w_m)
    base = hue_color(hue, 0.2, 0.85)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32) * TEXEL_M
    noise = fractal_noise(rng, h, w, cells=(64, 16, 5, 2))
    img = _tint(base, noise, 0.6, 1.15)
    gx, gy = xx % panel_m, yy % panel_m
    seam = (np.minimum(gx, panel_m - gx) < 0.015) | (np.minimum(gy, panel_m - gy) < 0.015)
    img[seam] *= 0.45
    return Texture(np.clip(img, 0, 1).astype(np.float32))


def wood(rng, hue: float, size_m: float = 1.6) -> Texture:
    """Grain stripes warped by noise, on a base hue (tables, shelves)."""
    n = size_px(size_m)
    base = hue_color(hue, 0.55, 0.6)
    xx = np.mgrid[0:n, 0:n][1].astype(np.float32) * TEXEL_M
    warp = fractal_noise(rng, n, n, cells=(80, 24))
    grain = 0.5 + 0.5 * np.sin((xx * 40.0 + 8.0 * warp))
    fine = fractal_noise(rng, n, n, cells=(16, 5, 2))
    shade = 0.55 * grain + 0.45 * fine
    return Texture(_tint(base, shade, 0.5, 1.3).astype(np.float32))


def cardboard(rng, hue: float, size_m: float = 0.8) -> Texture:
    """Noisy base colour with a tape band and a few printed marks (boxes)."""
    n = size_px(size_m)
    base = hue_color(hue, 0.6, 0.75)
    img = _tint(base, fractal_noise(rng, n, n, cells=(40, 12, 4, 2)), 0.55, 1.2)
    band = int(0.05 / TEXEL_M)
    mid = n // 2
    img[mid - band // 2: mid + band // 2] = hue_color(hue + 0.5, 0.3, 0.9)
    for _ in range(6):
        c = (int(rng.integers(0, n)), int(rng.integers(0, n)))
        cv2.circle(img, c, int(rng.integers(4, n // 8)), tuple(float(v) for v in hue_color(rng.random(), 0.8, 0.3)), 3)
    return Texture(np.clip(img, 0, 1).astype(np.float32))


def clothing(rng, hue: float, stripes: bool, size_m: float = 1.2) -> Texture:
    """Fabric: fine noise, optional horizontal stripes / plaid (torso, arms), base hue (legs)."""
    n = size_px(size_m)
    base = hue_color(hue, 0.7, 0.7)
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32) * TEXEL_M
    shade = fractal_noise(rng, n, n, cells=(30, 10, 3))
    img = _tint(base, shade, 0.6, 1.2)
    if stripes:
        band = np.sin(yy * 45.0 + 1.5 * np.sin(xx * 6.0)) > 0.3  # wavy horizontal stripes, not checks
        img[band] = img[band] * 0.35 + hue_color(hue + 0.45, 0.6, 0.9) * 0.65
    return Texture(np.clip(img, 0, 1).astype(np.float32))


def skin(rng, hue: float) -> Texture:
    n = size_px(0.8)
    base = hue_color(0.07 + 0.04 * (hue - 0.5), 0.45, 0.8)
    img = _tint(base, fractal_noise(rng, n, n, cells=(20, 6, 2)), 0.75, 1.15)
    hair = int(0.09 / TEXEL_M)  # head uv runs from the crown downwards
    img[:hair] = hue_color(hue, 0.5, 0.25) * (0.6 + 0.8 * fractal_noise(rng, hair, n, cells=(8, 3)))[..., None]
    return Texture(np.clip(img, 0, 1).astype(np.float32))


# ---- texture families of the second world ("hall"): unlike the room's noisy, hue-per-object look ----

def checker(rng, w_m: float, h_m: float, hue: float, cell_m: float = 0.25) -> Texture:
    """High-contrast checkerboard (dark / light of one hue) with faint grime."""
    h, w = size_px(h_m), size_px(w_m)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32) * TEXEL_M
    odd = ((np.floor(xx / cell_m) + np.floor(yy / cell_m)) % 2)[..., None]
    dark, light = hue_color(hue, 0.5, 0.12), hue_color(hue, 0.15, 0.92)
    img = dark * (1 - odd) + light * odd
    img *= (0.95 + 0.1 * fractal_noise(rng, h, w, cells=(60, 12)))[..., None]
    return Texture(np.clip(img, 0, 1).astype(np.float32))


def stripes(rng, w_m: float, h_m: float, hue: float, period_m: float = 0.16, vertical: bool = True) -> Texture:
    """Bold regular stripes of two saturated colours (a repeating pattern: flow's aperture problem)."""
    h, w = size_px(h_m), size_px(w_m)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32) * TEXEL_M
    band = (((xx if vertical else yy) % period_m) < period_m / 2)[..., None].astype(np.float32)
    img = hue_color(hue, 0.8, 0.85) * band + hue_color(hue + 0.5, 0.7, 0.25) * (1 - band)
    img *= (0.97 + 0.06 * fractal_noise(rng, h, w, cells=(40, 8)))[..., None]
    return Texture(np.clip(img, 0, 1).astype(np.float32))


def plain(rng, w_m: float, h_m: float, hue: float, val: float = 0.75) -> Texture:
    """A nearly plain painted surface: +-3 % slow shading and +-1 % fine noise."""
    h, w = size_px(h_m), size_px(w_m)
    slow = fractal_noise(rng, h, w, cells=(200, 90))
    fine = fractal_noise(rng, h, w, cells=(3, 1.5))
    img = hue_color(hue, 0.25, val) * (0.97 + 0.06 * slow + 0.02 * (fine - 0.5))[..., None]
    return Texture(np.clip(img, 0, 1).astype(np.float32))


def photo_noise(rng, w_m: float, h_m: float, hue: float, size_m: float | None = None) -> Texture:
    """Photographic-like clutter: 1/f (pink) noise in colour, tileable (filtered in the Fourier domain)."""
    h, w = (size_px(h_m), size_px(w_m)) if size_m is None else (size_px(size_m), size_px(size_m))
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.fftfreq(w)[None, :]
    amp = 1.0 / np.maximum(np.hypot(fx, fy), 1.0 / max(h, w))
    amp[0, 0] = 0.0
    img = np.empty((h, w, 3), np.float32)
    shared = rng.normal(size=(h, w))
    for c in range(3):  # channels share most of their structure, as in real photographs
        white = 0.8 * shared + 0.6 * rng.normal(size=(h, w))
        field = np.real(np.fft.ifft2(np.fft.fft2(white) * amp))
        lo, hi = np.percentile(field, [1, 99])
        img[..., c] = np.clip((field - lo) / max(hi - lo, 1e-9), 0, 1)
    tint = hue_color(hue, 0.45, 1.0)
    return Texture(np.clip(0.1 + 0.85 * img * tint[None, None], 0, 1).astype(np.float32))


def marble(rng, w_m: float, h_m: float, hue: float) -> Texture:
    """Light stone with dark, turbulent veins."""
    h, w = size_px(h_m), size_px(w_m)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32) * TEXEL_M
    turb = fractal_noise(rng, h, w, cells=(120, 50, 20, 8))
    a = float(rng.uniform(0, np.pi))
    veins = np.abs(np.sin((np.cos(a) * xx + np.sin(a) * yy) * 6.0 + 9.0 * turb)) ** 0.25
    base = hue_color(hue, 0.12, 0.88)
    vein = hue_color(hue + 0.05, 0.35, 0.3)
    mix = (1 - veins)[..., None]
    img = base * (1 - mix) + vein * mix
    img *= (0.92 + 0.1 * fractal_noise(rng, h, w, cells=(30, 6)))[..., None]
    return Texture(np.clip(img, 0, 1).astype(np.float32))

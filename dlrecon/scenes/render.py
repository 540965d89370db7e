"""Ray casting of one view: closest hit, Lambert shading, 2x2 supersampling, sensor noise.

Five rays per pixel: the centre (depth and labels) and four subsamples at +-1/4 pixel
(RGB, averaged). Static and dynamic primitives are traced separately, so the clean plate
(static only) costs one extra shading pass over the pixels the movers cover.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dlrecon.scenes.layout import Scene

SUB_OFFSETS = np.array([[0.0, 0.0], [-0.25, -0.25], [0.25, -0.25], [-0.25, 0.25], [0.25, 0.25]], np.float32)
AMBIENT = 0.35  # share of light that does not depend on the surface normal
DIFFUSE = 0.75
NOISE_SIGMA = 2.0 / 255.0  # gaussian sensor noise on RGB, [0, 1] units


@dataclass
class View:
    """One rendered view. rgb/clean are float32 [H, W, 3] in [0, 1] before noise and quantisation."""

    rgb: np.ndarray  # [H, W, 3] all objects, supersampled
    clean: np.ndarray  # [H, W, 3] static objects only
    depth: np.ndarray  # [H, W] float32 z-depth, metres, centre ray, 0 = no hit
    labels: np.ndarray  # [H, W] uint16 instance id, centre ray
    dynamic_cover: np.ndarray  # [H, W] bool: a mover is hit by any of the five rays of the pixel


def pixel_rays(K: np.ndarray, pose: np.ndarray, width: int, height: int) -> np.ndarray:
    """World ray directions [5, H, W, 3] float32 (camera z = 1, so t is z-depth)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    x = (u[None] + SUB_OFFSETS[:, 0, None, None] - cx) / fx
    y = (v[None] + SUB_OFFSETS[:, 1, None, None] - cy) / fy
    cam = np.stack([x, y, np.ones_like(x)], axis=-1)
    return cam @ pose[:3, :3].T.astype(np.float32)


def _screen_rect(corners, K, pose, width, height):
    """Pixel slice (v0, v1, u0, u1) bounding the projection of 8 corners; whole image if any is behind."""
    if corners is None:
        return 0, height, 0, width
    cam = (corners - pose[:3, 3]) @ pose[:3, :3]
    if np.any(cam[:, 2] < 0.05):
        return 0, height, 0, width
    u = K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]
    v = K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]
    u0, u1 = int(max(0, np.floor(u.min()) - 1)), int(min(width, np.ceil(u.max()) + 2))
    v0, v1 = int(max(0, np.floor(v.min()) - 1)), int(min(height, np.ceil(v.max()) + 2))
    return v0, v1, u0, u1


def trace(prims, origin, dirs, K, pose):
    """Closest hit over prims. dirs [S, H, W, 3] -> t [S, H, W] (inf = miss), index [S, H, W] (-1 = miss)."""
    S, H, W, _ = dirs.shape
    t_best = np.full((S, H, W), np.inf, np.float32)
    idx = np.full((S, H, W), -1, np.int32)
    for k, prim in enumerate(prims):
        v0, v1, u0, u1 = _screen_rect(prim.corners(), K, pose, W, H)
        if v1 <= v0 or u1 <= u0:
            continue
        sub = dirs[:, v0:v1, u0:u1]
        t = prim.hit(origin, sub.reshape(-1, 3)).reshape(sub.shape[:3])
        tb = t_best[:, v0:v1, u0:u1]
        closer = t < tb
        tb[closer] = t[closer]
        idx[:, v0:v1, u0:u1][closer] = k
    return t_best, idx


def shade(prims, origin, dirs, t, idx, light):
    """Colour [M, 3] and ids [M] for flat rays dirs [M, 3] with hits t [M], idx [M] (all idx >= 0)."""
    colour = np.zeros((len(t), 3), np.float32)
    ids = np.zeros(len(t), np.int32)
    order = np.argsort(idx, kind="stable")
    bounds = np.searchsorted(idx[order], np.arange(len(prims) + 1))
    for k, prim in enumerate(prims):
        sel = order[bounds[k]:bounds[k + 1]]
        if sel.size == 0:
            continue
        p = (origin[None] + t[sel, None] * dirs[sel]).astype(np.float32)
        normal, albedo, oid = prim.surface(p, dirs[sel])
        flip = np.einsum("ij,ij->i", normal, dirs[sel]) > 0  # face the camera
        normal[flip] *= -1
        to_light = light[None].astype(np.float32) - p
        to_light /= np.linalg.norm(to_light, axis=1, keepdims=True)
        lambert = np.clip(np.einsum("ij,ij->i", normal, to_light), 0.0, 1.0)
        colour[sel] = albedo * (AMBIENT + DIFFUSE * lambert)[:, None]
        ids[sel] = oid
    return np.clip(colour, 0.0, 1.0), ids


def render_view(scene: Scene, i: int, pose: np.ndarray | None = None) -> View:
    """Render frame i of the scene (at its own camera pose unless `pose`, camera-to-world 4x4, is given)."""
    pose = scene.camera(i) if pose is None else pose
    H, W = scene.height, scene.width
    origin = pose[:3, 3].astype(np.float64)
    dirs = pixel_rays(scene.K, pose, W, H)
    dyn = scene.dynamic_prims(i)
    t_s, i_s = trace(scene.static_prims, origin, dirs, scene.K, pose)
    t_d, i_d = trace(dyn, origin, dirs, scene.K, pose)
    front = t_d < t_s  # a mover is closer than the static scene

    flat_dirs = dirs.reshape(-1, 3)
    hit_s = np.isfinite(t_s).reshape(-1)
    col_s = np.zeros((flat_dirs.shape[0], 3), np.float32)
    ids_s = np.zeros(flat_dirs.shape[0], np.int32)
    sel = np.nonzero(hit_s)[0]
    col_s[sel], ids_s[sel] = shade(scene.static_prims, origin, flat_dirs[sel], t_s.reshape(-1)[sel],
                                   i_s.reshape(-1)[sel], scene.light)
    col = col_s.copy()
    ids = ids_s.copy()
    sel = np.nonzero(front.reshape(-1))[0]
    if sel.size:
        col[sel], ids[sel] = shade(dyn, origin, flat_dirs[sel], t_d.reshape(-1)[sel], i_d.reshape(-1)[sel], scene.light)

    S = dirs.shape[0]
    col = col.reshape(S, H, W, 3)
    col_s = col_s.reshape(S, H, W, 3)
    t = np.where(front, t_d, t_s)[0]
    depth = np.where(np.isfinite(t), t, 0.0).astype(np.float32)
    labels = ids.reshape(S, H, W)[0].astype(np.uint16)
    return View(rgb=col[1:].mean(axis=0), clean=col_s[1:].mean(axis=0), depth=depth, labels=labels,
                dynamic_cover=front.any(axis=0))


def sensor_noise(seed: int, frame: int, height: int, width: int) -> np.ndarray:
    """The frame's gaussian noise field [H, W, 3] float32; the same field goes onto frame and clean plate,
    so both agree exactly wherever no mover is."""
    rng = np.random.default_rng([seed, frame, 7])
    return rng.normal(0.0, NOISE_SIGMA, (height, width, 3)).astype(np.float32)


def to_uint8(image: np.ndarray) -> np.ndarray:
    return np.clip(np.round(image * 255.0), 0, 255).astype(np.uint8)

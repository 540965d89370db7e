"""Ray casting of one view: closest hit, Lambert shading, 2x2 supersampling, sensor noise.

Five rays per pixel: the centre (depth and labels) and four subsamples at +-1/4 pixel
(RGB, averaged). Static and dynamic primitives are traced separately, so the clean plate
(static only) costs one extra shading pass over the pixels the movers cover.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dlrecon.scenes.layout import Scene
from dlrecon.scenes.realism import distort_normalized, undistort_normalized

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


def trace(prims, origin, dirs, K, pose, rect=None):
    """Closest hit over prims. dirs [S, H, W, 3] -> t [S, H, W] (inf = miss), index [S, H, W] (-1 = miss).

    rect: corners -> (v0, v1, u0, u1) slice of dirs that may see the primitive (default: pinhole culling)."""
    S, H, W, _ = dirs.shape
    t_best = np.full((S, H, W), np.inf, np.float32)
    idx = np.full((S, H, W), -1, np.int32)
    for k, prim in enumerate(prims):
        corners = prim.corners()
        v0, v1, u0, u1 = _screen_rect(corners, K, pose, W, H) if rect is None else rect(corners)
        if v1 <= v0 or u1 <= u0:
            continue
        sub = dirs[:, v0:v1, u0:u1]
        t = prim.hit(origin, sub.reshape(-1, 3)).reshape(sub.shape[:3])
        tb = t_best[:, v0:v1, u0:u1]
        closer = t < tb
        tb[closer] = t[closer]
        idx[:, v0:v1, u0:u1][closer] = k
    return t_best, idx


def shade(prims, origin, dirs, t, idx, light, light_rgb=None):
    """Colour [M, 3] and ids [M] for flat rays dirs [M, 3] with hits t [M], idx [M] (all idx >= 0).
    light_rgb [3]: the light's colour (None: white)."""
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
        if light_rgb is not None:
            colour[sel] *= light_rgb[None].astype(np.float32)
        ids[sel] = oid
    return np.clip(colour, 0.0, 1.0), ids


def render_view(scene: Scene, i: int, pose: np.ndarray | None = None, effects=None) -> View:
    """Render frame i of the scene (at its own camera pose unless `pose`, camera-to-world 4x4, is given).

    effects: a realism.CameraEffects; its geometric part (blur, rolling shutter, distortion) is rendered
    here (then `pose` must be None), its photometric part is the writer's."""
    if effects is not None and effects.geometric:
        if pose is not None:
            raise ValueError("a pose override and geometric camera effects exclude each other")
        return render_exposure(scene, i, effects)
    pose = scene.camera(i) if pose is None else pose
    H, W = scene.height, scene.width
    origin = pose[:3, 3].astype(np.float64)
    dirs = pixel_rays(scene.K, pose, W, H)
    col, col_s, t, ids, front = _render_rays(scene, scene.dynamic_prims(i), origin, dirs, pose)
    depth = np.where(np.isfinite(t[0]), t[0], 0.0).astype(np.float32)
    return View(rgb=col[1:].mean(axis=0), clean=col_s[1:].mean(axis=0), depth=depth, labels=ids[0].astype(np.uint16),
                dynamic_cover=front.any(axis=0))


def _render_rays(scene: Scene, dyn: list, origin: np.ndarray, dirs: np.ndarray, pose: np.ndarray, rect=None):
    """Trace and shade rays dirs [S, H, W, 3] from origin: colour and static-only colour [S, H, W, 3],
    z-depth t [S, H, W] (inf = miss), ids [S, H, W], front [S, H, W] (a mover is hit)."""
    S, H, W, _ = dirs.shape
    t_s, i_s = trace(scene.static_prims, origin, dirs, scene.K, pose, rect)
    t_d, i_d = trace(dyn, origin, dirs, scene.K, pose, rect)
    front = t_d < t_s  # a mover is closer than the static scene

    flat_dirs = dirs.reshape(-1, 3)
    hit_s = np.isfinite(t_s).reshape(-1)
    col_s = np.zeros((flat_dirs.shape[0], 3), np.float32)
    ids_s = np.zeros(flat_dirs.shape[0], np.int32)
    sel = np.nonzero(hit_s)[0]
    col_s[sel], ids_s[sel] = shade(scene.static_prims, origin, flat_dirs[sel], t_s.reshape(-1)[sel],
                                   i_s.reshape(-1)[sel], scene.light, scene.light_rgb)
    col = col_s.copy()
    ids = ids_s.copy()
    sel = np.nonzero(front.reshape(-1))[0]
    if sel.size:
        col[sel], ids[sel] = shade(dyn, origin, flat_dirs[sel], t_d.reshape(-1)[sel], i_d.reshape(-1)[sel], scene.light,
                                   scene.light_rgb)
    return (col.reshape(S, H, W, 3), col_s.reshape(S, H, W, 3), np.where(front, t_d, t_s), ids.reshape(S, H, W), front)


_DIRECTIONS: dict = {}  # camera_directions of this process, by camera (the lens inverse is iterative)


def camera_directions(K: np.ndarray, width: int, height: int, offsets: np.ndarray, dist=None) -> np.ndarray:
    """Camera-frame ray directions [S, H, W, 3] (z = 1) of pixel positions offset by offsets [S, 2];
    with dist (k1, k2, p1, p2) the pixels are those of the distorted image. Cached: do not modify."""
    key = (np.asarray(K, np.float64).tobytes(), width, height, np.asarray(offsets, np.float64).tobytes(), dist)
    if key not in _DIRECTIONS:
        if len(_DIRECTIONS) > 4:
            _DIRECTIONS.clear()
        _DIRECTIONS[key] = _camera_directions(K, width, height, offsets, dist)
    return _DIRECTIONS[key]


def _camera_directions(K, width, height, offsets, dist):
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    x = (u[None] + offsets[:, 0, None, None] - K[0, 2]) / K[0, 0]
    y = (v[None] + offsets[:, 1, None, None] - K[1, 2]) / K[1, 1]
    if dist is not None:
        x, y = undistort_normalized(x, y, dist)
    return np.stack([x, y, np.ones_like(x)], axis=-1).astype(np.float32)


_EDGE = np.linspace(0.0, 1.0, 33)


def _lens_rect(corners, K, pose, width, rows, dist, bounds):
    """Slice (v0, v1, u0, u1) of the row band rows = (r0, r1) that may see a primitive with these corners,
    for a distorted camera: the normalised bounding box, clipped to the band's rays' (`bounds`: x0, x1, y0, y1),
    is drawn through the lens along its boundary."""
    r0, r1 = rows
    if corners is None:
        return 0, r1 - r0, 0, width
    cam = (corners - pose[:3, 3]) @ pose[:3, :3]
    if np.any(cam[:, 2] < 0.05):
        return 0, r1 - r0, 0, width
    x, y = cam[:, 0] / cam[:, 2], cam[:, 1] / cam[:, 2]
    x0, x1 = max(x.min(), bounds[0]), min(x.max(), bounds[1])
    y0, y1 = max(y.min(), bounds[2]), min(y.max(), bounds[3])
    if x0 >= x1 or y0 >= y1:
        return 0, 0, 0, 0
    s = _EDGE
    bx = np.concatenate([x0 + (x1 - x0) * s, np.full_like(s, x1), x1 - (x1 - x0) * s, np.full_like(s, x0)])
    by = np.concatenate([np.full_like(s, y0), y0 + (y1 - y0) * s, np.full_like(s, y1), y1 - (y1 - y0) * s])
    if dist is not None:
        bx, by = distort_normalized(bx, by, dist)
    u, v = K[0, 0] * bx + K[0, 2], K[1, 1] * by + K[1, 2]
    u0, u1 = int(max(0, np.floor(u.min()) - 2)), int(min(width, np.ceil(u.max()) + 3))
    v0, v1 = int(max(r0, np.floor(v.min()) - 2)), int(min(r1, np.ceil(v.max()) + 3))
    return v0 - r0, v1 - r0, u0, u1


def render_exposure(scene: Scene, i: int, fx) -> View:
    """Frame i through a camera with motion blur, rolling shutter and lens distortion (realism.CameraEffects).

    Colour: the mean of the colour rays, each at its own instant of the exposure and sub-pixel offset; depth,
    labels: the centre ray at the middle of the exposure of its row band; dynamic_cover: any ray hits a mover."""
    H, W = scene.height, scene.width
    n_col = fx.blur_samples if fx.blur > 0 else 4
    offsets = np.concatenate([SUB_OFFSETS[:1], SUB_OFFSETS[1 + np.arange(n_col) % 4]]).astype(np.float64)
    deltas = np.zeros(n_col + 1)  # frames, relative to the frame's instant
    if fx.blur > 0:
        deltas[1:] = fx.blur * ((np.arange(n_col) + 0.5) / n_col - 0.5)
    dist = tuple(fx.distortion) if any(fx.distortion) else None
    cam = camera_directions(scene.K, W, H, offsets, dist)
    n_bands = min(fx.rs_bands, H) if fx.rolling_shutter > 0 else 1
    edges = np.linspace(0, H, n_bands + 1).round().astype(int)

    rgb = np.zeros((H, W, 3), np.float32)
    clean = np.zeros((H, W, 3), np.float32)
    depth = np.zeros((H, W), np.float32)
    labels = np.zeros((H, W), np.uint16)
    cover = np.zeros((H, W), bool)
    for r0, r1 in zip(edges[:-1], edges[1:]):
        if r1 <= r0:
            continue
        tau = fx.rolling_shutter * (0.5 * (r0 + r1) / H - 0.5)  # frames; the middle row is read at the frame's instant
        band = cam[:, r0:r1]
        bounds = (band[..., 0].min() - 1e-3, band[..., 0].max() + 1e-3, band[..., 1].min() - 1e-3,
                  band[..., 1].max() + 1e-3)
        for delta in np.unique(deltas):
            group = np.nonzero(deltas == delta)[0]
            f = i + tau + delta
            pose = scene.camera_at(f)
            dirs = cam[group, r0:r1] @ pose[:3, :3].T.astype(np.float32)
            rect = lambda c, p=pose, rr=(r0, r1): _lens_rect(c, scene.K, p, W, rr, dist, bounds)  # noqa: E731
            col, col_s, t, ids, front = _render_rays(scene, scene.dynamic_prims_at(f / scene.fps),
                                                     pose[:3, 3].astype(np.float64), dirs, pose, rect)
            colour = group >= 1
            rgb[r0:r1] += col[colour].sum(0)
            clean[r0:r1] += col_s[colour].sum(0)
            cover[r0:r1] |= front.any(0)
            if group[0] == 0:
                depth[r0:r1] = np.where(np.isfinite(t[0]), t[0], 0.0)
                labels[r0:r1] = ids[0].astype(np.uint16)
    return View(rgb=rgb / n_col, clean=clean / n_col, depth=depth, labels=labels, dynamic_cover=cover)


def sensor_noise(seed: int, frame: int, height: int, width: int) -> np.ndarray:
    """The frame's gaussian noise field [H, W, 3] float32; the same field goes onto frame and clean plate,
    so both agree exactly wherever no mover is."""
    rng = np.random.default_rng([seed, frame, 7])
    return rng.normal(0.0, NOISE_SIGMA, (height, width, 3)).astype(np.float32)


def to_uint8(image: np.ndarray) -> np.ndarray:
    return np.clip(np.round(image * 255.0), 0, 255).astype(np.uint8)

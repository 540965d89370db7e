"""3D Gaussian Splatting PLY files: the vertex layout that 3DGS viewers and DCC plug-ins read.

One vertex per Gaussian, binary little-endian float32:
`x y z nx ny nz f_dc_0..2 f_rest_0..44 opacity scale_0..2 rot_0..3`, with the
opacity as a logit, the scales as logs, the rotation as a (w, x, y, z) quaternion
and the colour as a degree-0 spherical-harmonic coefficient
f_dc = (rgb - 0.5) / C0. The higher SH bands (f_rest) are zero: the map is
view-independent. `extras=True` appends `dyn_prob` (float) and `label` (int),
which readers that go by property name ignore; readers that copy fixed-size
records (the SIBR viewer) need the file without them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np
from plyfile import PlyData, PlyElement

from dlrecon.errors import DlreconError
from dlrecon.io.gaussians import GaussianArrays

SH_C0 = 0.28209479177387814  # the degree-0 real spherical harmonic, 1 / (2 sqrt(pi))
N_REST = 45                  # SH degree 3: 15 coefficients x 3 colours

STANDARD = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
            + [f"f_rest_{i}" for i in range(N_REST)]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])
EXTRAS = [("dyn_prob", "<f4"), ("label", "<i4")]


def rgb_to_sh(rgb: np.ndarray) -> np.ndarray:
    """RGB [..., 3] in [0, 1] -> degree-0 SH coefficients [..., 3]."""
    return (np.asarray(rgb, np.float32) - 0.5) / SH_C0


def sh_to_rgb(sh: np.ndarray) -> np.ndarray:
    """Degree-0 SH coefficients [..., 3] -> RGB [..., 3] (not clipped)."""
    return np.asarray(sh, np.float32) * SH_C0 + 0.5


def gaussian_vertices(gmap: GaussianArrays, colors: Optional[np.ndarray] = None, extras: bool = True) -> np.ndarray:
    """The PLY vertex records [N] (a numpy structured array) of a map; `colors` [N, 3] replaces its RGB."""
    rgb = gmap.colors if colors is None else np.asarray(colors, np.float32)
    if rgb.shape != (len(gmap), 3):
        raise ValueError(f"colors must be [{len(gmap)}, 3], got {list(rgb.shape)}")
    dtype = [(name, "<f4") for name in STANDARD] + (EXTRAS if extras else [])
    v = np.zeros(len(gmap), dtype=dtype)
    for i, axis in enumerate("xyz"):
        v[axis] = gmap.means[:, i]
    sh = rgb_to_sh(rgb)
    for i in range(3):
        v[f"f_dc_{i}"] = sh[:, i]
        v[f"scale_{i}"] = gmap.log_scales[:, i]
    for i in range(4):
        v[f"rot_{i}"] = gmap.quats[:, i]
    v["opacity"] = gmap.opacity_logits
    if extras:
        v["dyn_prob"] = gmap.prob
        v["label"] = gmap.label
    return v


def write_gaussian_ply(path: Path, gmap: GaussianArrays, colors: Optional[np.ndarray] = None,
                       extras: bool = True, comments: Sequence[str] = ()) -> None:
    """Write a 3DGS PLY of `gmap` (binary little-endian); see the module docstring for the layout.

    `comments` go into the header as `comment` lines (the file's frame: which axis is up)."""
    element = PlyElement.describe(gaussian_vertices(gmap, colors, extras), "vertex")
    PlyData([element], text=False, byte_order="<", comments=list(comments)).write(str(path))


def read_gaussian_ply(path: Path) -> GaussianArrays:
    """Read a 3DGS PLY back into a map (RGB from f_dc; prob 0 and label 0 when the file has no extras)."""
    path = Path(path)
    try:
        v = PlyData.read(str(path))["vertex"].data
    except (OSError, KeyError, ValueError) as exc:
        raise DlreconError(f"cannot read 3DGS PLY {path}: {exc}") from None
    missing = [n for n in ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "rot_0")
               if n not in v.dtype.names]
    if missing:
        raise DlreconError(f"{path} is not a 3DGS PLY (no {', '.join(missing)})")
    n = len(v)
    stack = lambda names: np.stack([v[k] for k in names], 1).astype(np.float32)  # noqa: E731
    return GaussianArrays(
        means=stack(["x", "y", "z"]),
        log_scales=stack([f"scale_{i}" for i in range(3)]),
        quats=stack([f"rot_{i}" for i in range(4)]),
        opacity_logits=np.asarray(v["opacity"], np.float32),
        colors=sh_to_rgb(stack([f"f_dc_{i}" for i in range(3)])),
        prob=np.asarray(v["dyn_prob"], np.float32) if "dyn_prob" in v.dtype.names else np.zeros(n, np.float32),
        label=np.asarray(v["label"], np.int32) if "label" in v.dtype.names else np.zeros(n, np.int32),
        created_kf=np.zeros(n, np.int32),
    )

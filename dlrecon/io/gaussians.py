"""The Gaussian map file `gaussians.npz` (map/ and refine/ artifacts, docs/ARTIFACTS.md), as numpy arrays.

A plain-numpy view of the map for readers that do not optimise it (export, edit,
report): no torch needed to load, subset or save one.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from dlrecon.errors import DlreconError

# The npz layout of a Gaussian map, declared once: key -> (trailing shape, dtype), in file order. The first five
# are the trainable parameters (dlrecon.gaussians.model.GaussianMap.params), the rest its attributes.
LAYOUT: dict[str, tuple[tuple[int, ...], type]] = {
    "means": ((3,), np.float32),           # world position (metres, or map units)
    "log_scales": ((3,), np.float32),      # log of the standard deviations along the local axes
    "quats": ((4,), np.float32),           # rotation (w, x, y, z), unit
    "opacity_logits": ((), np.float32),    # logit of the opacity
    "colors": ((3,), np.float32),          # RGB in [0, 1]
    "prob": ((), np.float32),              # p_i, dynamic probability in [0, 1]
    "label": ((), np.int32),               # l_i, object id, 0 = none
    "created_kf": ((), np.int32),          # k_i, keyframe ordinal that created the Gaussian
}
TRAINABLE = ("means", "log_scales", "quats", "opacity_logits", "colors")


@dataclass
class GaussianArrays:
    """N Gaussians; every array's first axis is N."""

    means: np.ndarray           # [N, 3] float32 world position (metres, or map units)
    log_scales: np.ndarray      # [N, 3] float32 log of the standard deviations along the local axes
    quats: np.ndarray           # [N, 4] float32 rotation (w, x, y, z), unit
    opacity_logits: np.ndarray  # [N] float32 logit of the opacity
    colors: np.ndarray          # [N, 3] float32 RGB in [0, 1]
    prob: np.ndarray            # [N] float32 dynamic probability p_i in [0, 1]
    label: np.ndarray           # [N] int32 object id, 0 = none
    created_kf: np.ndarray      # [N] int32 keyframe ordinal that created the Gaussian

    DTYPES = {k: dt for k, (_, dt) in LAYOUT.items()}
    SHAPES = {k: shape for k, (shape, _) in LAYOUT.items()}

    def __post_init__(self) -> None:
        n = None
        for f in fields(self):
            arr = np.asarray(getattr(self, f.name), dtype=self.DTYPES[f.name])
            if arr.shape[1:] != self.SHAPES[f.name] or arr.ndim != 1 + len(self.SHAPES[f.name]):
                raise ValueError(f"{f.name}: expected [N{''.join(f', {s}' for s in self.SHAPES[f.name])}], "
                                 f"got {list(arr.shape)}")
            if n is not None and len(arr) != n:
                raise ValueError(f"{f.name}: {len(arr)} rows, expected {n}")
            n = len(arr)
            setattr(self, f.name, arr)

    def __len__(self) -> int:
        return len(self.means)

    @property
    def opacity(self) -> np.ndarray:
        """[N] opacity in (0, 1)."""
        return 1.0 / (1.0 + np.exp(-self.opacity_logits.astype(np.float64)))

    def subset(self, keep: np.ndarray) -> "GaussianArrays":
        """The Gaussians where the boolean mask [N] (or index array) `keep` selects."""
        return GaussianArrays(**{f.name: getattr(self, f.name)[keep] for f in fields(self)})

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def read_gaussians(path: Path) -> GaussianArrays:
    """Read a `gaussians.npz`; a missing file or field is a one-line error."""
    path = Path(path)
    if not path.is_file():
        raise DlreconError(f"Gaussian map not found: {path}")
    try:
        data = np.load(path)
    except (OSError, ValueError) as exc:
        raise DlreconError(f"cannot read Gaussian map {path}: {exc}") from None
    missing = [f.name for f in fields(GaussianArrays) if f.name not in data.files]
    if missing:
        raise DlreconError(f"Gaussian map {path} lacks {', '.join(missing)}")
    try:
        return GaussianArrays(**{f.name: data[f.name] for f in fields(GaussianArrays)})
    except ValueError as exc:
        raise DlreconError(f"Gaussian map {path}: {exc}") from None


def write_gaussians(path: Path, gmap: GaussianArrays | dict, compressed: bool = False) -> None:
    """Write a `gaussians.npz` from GaussianArrays or a key -> array mapping in the LAYOUT."""
    arrays = gmap.arrays() if isinstance(gmap, GaussianArrays) else gmap
    (np.savez_compressed if compressed else np.savez)(Path(path), **{k: arrays[k] for k in LAYOUT})

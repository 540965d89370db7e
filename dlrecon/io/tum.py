"""TUM trajectory files: `timestamp tx ty tz qx qy qz qw` per line, camera-to-world."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from dlrecon.errors import DlreconError


def poses_from_tum_rows(rows: np.ndarray) -> np.ndarray:
    """[N, 7] (tx ty tz qx qy qz qw) -> [N, 4, 4] camera-to-world."""
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    if len(rows):
        poses[:, :3, :3] = Rotation.from_quat(rows[:, 3:7]).as_matrix()  # scipy order is x y z w, as TUM
        poses[:, :3, 3] = rows[:, :3]
    return poses


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory: timestamps [N] seconds and poses [N, 4, 4] camera-to-world."""
    path = Path(path)
    stamps, rows = [], []
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DlreconError(f"trajectory file not found: {path}") from None
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise DlreconError(f"{path.name} line {n}: expected 'timestamp tx ty tz qx qy qz qw'")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise DlreconError(f"{path.name} line {n}: not a number in '{line}'") from None
        q = np.array(values[4:8])
        if not np.isfinite(values).all() or np.linalg.norm(q) < 1e-9:
            raise DlreconError(f"{path.name} line {n}: invalid pose")
        stamps.append(values[0])
        rows.append(values[1:])
    rows_arr = np.array(rows, dtype=np.float64).reshape(-1, 7)
    return np.array(stamps, dtype=np.float64), poses_from_tum_rows(rows_arr)


def write_tum(path: Path, timestamps: np.ndarray, poses: np.ndarray) -> None:
    """Write timestamps [N] and camera-to-world poses [N, 4, 4] as a TUM trajectory."""
    poses = np.asarray(poses, dtype=np.float64)
    assert poses.ndim == 3 and poses.shape[1:] == (4, 4), f"poses: expected [N,4,4], got {poses.shape}"
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat() if len(poses) else np.zeros((0, 4))
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, T, qq in zip(timestamps, poses, q):
        x, y, z = T[:3, 3]
        lines.append(f"{t:.6f} {x:.9f} {y:.9f} {z:.9f} {qq[0]:.9f} {qq[1]:.9f} {qq[2]:.9f} {qq[3]:.9f}")
    Path(path).write_text("\n".join(lines) + "\n")

"""TUM RGB-D formats: trajectories (`timestamp tx ty tz qx qy qz qw`) and file lists (`timestamp path`).

Poses are camera-to-world 4x4; quaternions in files are Hamilton (x, y, z, w), as TUM writes them.
"""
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



def _data_lines(path: Path):
    path = Path(path)
    if not path.is_file():
        raise DlreconError(f"TUM file not found: {path}")
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if line and not line.startswith("#"):
            yield lineno, line.replace(",", " ").split()


def poses_to_tum(poses: np.ndarray) -> np.ndarray:
    """[N, 4, 4] camera-to-world -> [N, 7] (tx ty tz qx qy qz qw)."""
    poses = np.asarray(poses, float)
    assert poses.ndim == 3 and poses.shape[1:] == (4, 4), f"poses must be [N, 4, 4], got {poses.shape}"
    quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
    quat *= np.where(quat[:, 3:4] < 0, -1.0, 1.0)  # one sign convention: w >= 0
    return np.concatenate([poses[:, :3, 3], quat], axis=1)


def tum_to_poses(rows: np.ndarray) -> np.ndarray:
    """[N, 7] (tx ty tz qx qy qz qw) -> [N, 4, 4] camera-to-world."""
    rows = np.asarray(rows, float)
    assert rows.ndim == 2 and rows.shape[1] == 7, f"rows must be [N, 7], got {rows.shape}"
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    if len(rows):
        poses[:, :3, :3] = Rotation.from_quat(rows[:, 3:7]).as_matrix()
        poses[:, :3, 3] = rows[:, :3]
    return poses


def read_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory -> (timestamps [N] seconds, poses [N, 4, 4] camera-to-world)."""
    stamps, rows = [], []
    for lineno, parts in _data_lines(path):
        if len(parts) < 8:
            raise DlreconError(f"{path}:{lineno}: expected 'timestamp tx ty tz qx qy qz qw'")
        stamps.append(float(parts[0]))
        rows.append([float(p) for p in parts[1:8]])
    return np.array(stamps, float), tum_to_poses(np.array(rows, float).reshape(-1, 7))


def write_trajectory(path: Path, timestamps: np.ndarray, poses: np.ndarray, header: str | None = None) -> None:
    """Write a TUM trajectory; timestamps [N] seconds (6 decimals), poses [N, 4, 4] camera-to-world."""
    timestamps = np.asarray(timestamps, float)
    rows = poses_to_tum(poses)
    assert len(timestamps) == len(rows), "timestamps and poses differ in length"
    lines = [f"# {header}"] if header else []
    lines.append("# timestamp tx ty tz qx qy qz qw")
    lines += [f"{t:.6f} " + " ".join(f"{v:.9f}" for v in r) for t, r in zip(timestamps, rows)]
    Path(path).write_text("\n".join(lines) + "\n")


def read_file_list(path: Path) -> list[tuple[float, str]]:
    """Read a TUM file list (rgb.txt, depth.txt) -> [(timestamp seconds, relative path)]."""
    out = []
    for lineno, parts in _data_lines(path):
        if len(parts) < 2:
            raise DlreconError(f"{path}:{lineno}: expected 'timestamp path'")
        out.append((float(parts[0]), parts[1]))
    return out


def write_file_list(path: Path, entries: list[tuple[float, str]], header: str) -> None:
    """Write a TUM file list; header is the comment naming the content (e.g. 'color images')."""
    lines = [f"# {header}", "# timestamp filename"]
    lines += [f"{t:.6f} {name}" for t, name in entries]
    Path(path).write_text("\n".join(lines) + "\n")

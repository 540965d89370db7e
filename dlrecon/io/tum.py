"""TUM RGB-D formats: trajectories (`timestamp tx ty tz qx qy qz qw`) and file lists (`timestamp path`).

Poses are camera-to-world 4x4; quaternions in files are Hamilton (x, y, z, w), as TUM writes them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dlrecon.errors import DlreconError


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
    from scipy.spatial.transform import Rotation  # 0.75 s to import: only when poses are read or written

    quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
    quat *= np.where(quat[:, 3:4] < 0, -1.0, 1.0)  # one sign convention: w >= 0
    return np.concatenate([poses[:, :3, 3], quat], axis=1)


def tum_to_poses(rows: np.ndarray) -> np.ndarray:
    """[N, 7] (tx ty tz qx qy qz qw) -> [N, 4, 4] camera-to-world."""
    rows = np.asarray(rows, float)
    assert rows.ndim == 2 and rows.shape[1] == 7, f"rows must be [N, 7], got {rows.shape}"
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    if len(rows):
        from scipy.spatial.transform import Rotation

        poses[:, :3, :3] = Rotation.from_quat(rows[:, 3:7]).as_matrix()
        poses[:, :3, 3] = rows[:, :3]
    return poses


def read_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory -> (timestamps [N] seconds, poses [N, 4, 4] camera-to-world)."""
    stamps, rows = [], []
    for lineno, parts in _data_lines(path):
        if len(parts) < 8:
            raise DlreconError(f"{path}:{lineno}: expected 'timestamp tx ty tz qx qy qz qw'")
        try:
            values = [float(p) for p in parts[:8]]
        except ValueError:
            raise DlreconError(f"{path}:{lineno}: not a number in '{' '.join(parts)}'") from None
        if not np.isfinite(values).all() or np.linalg.norm(values[4:8]) < 1e-9:
            raise DlreconError(f"{path}:{lineno}: invalid pose")
        stamps.append(values[0])
        rows.append(values[1:8])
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


def associate(stamps_a: np.ndarray, stamps_b: np.ndarray, max_diff: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """TUM's rule: all pairs closer than max_diff seconds, taken greedily by smallest difference,
    each stamp used at most once. Returns index arrays (ia, ib), sorted by ia."""
    a = np.asarray(stamps_a, float)
    b = np.asarray(stamps_b, float)
    order_b = np.argsort(b)
    bs = b[order_b]
    cand = []
    for i, t in enumerate(a):  # only neighbours inside the window can match
        lo, hi = np.searchsorted(bs, [t - max_diff, t + max_diff], side="left")
        for k in range(max(lo - 1, 0), min(hi + 1, len(bs))):
            d = abs(bs[k] - t)
            if d < max_diff:
                cand.append((d, i, int(order_b[k])))
    cand.sort()
    used_a, used_b, pairs = set(), set(), []
    for _, i, j in cand:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    pairs.sort()
    ia = np.array([p[0] for p in pairs], int)
    ib = np.array([p[1] for p in pairs], int)
    return ia, ib


def read_file_list(path: Path) -> list[tuple[float, str]]:
    """Read a TUM file list (rgb.txt, depth.txt) -> [(timestamp seconds, relative path)]."""
    out = []
    for lineno, parts in _data_lines(path):
        if len(parts) < 2:
            raise DlreconError(f"{path}:{lineno}: expected 'timestamp path'")
        try:
            stamp = float(parts[0])
        except ValueError:
            raise DlreconError(f"{path}:{lineno}: timestamp '{parts[0]}' is not a number") from None
        out.append((stamp, parts[1]))
    return out


def write_file_list(path: Path, entries: list[tuple[float, str]], header: str) -> None:
    """Write a TUM file list; header is the comment naming the content (e.g. 'color images')."""
    lines = [f"# {header}", "# timestamp filename"]
    lines += [f"{t:.6f} {name}" for t, name in entries]
    Path(path).write_text("\n".join(lines) + "\n")

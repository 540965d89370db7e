"""Fixtures that make small inputs: a video, an image folder, a TUM-layout RGB-D folder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def textured_frame(i: int, width: int = 320, height: int = 240) -> np.ndarray:
    """A deterministic RGB frame that changes with i (a moving disc on a gradient)."""
    yy, xx = np.mgrid[0:height, 0:width]
    img = np.stack([(xx * 255 // width), (yy * 255 // height), np.full_like(xx, (i * 7) % 256)], -1).astype(np.uint8)
    cv2.circle(img, (int(20 + 5 * i) % width, height // 2), 18, (255, 40, 40), -1)
    return img


def write_video(path: Path, n: int, width: int = 320, height: int = 240, fps: float = 15.0) -> Path:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    for i in range(n):
        w.write(cv2.cvtColor(textured_frame(i, width, height), cv2.COLOR_RGB2BGR))
    w.release()
    return path


def write_tum_folder(root: Path, n: int = 6, width: int = 64, height: int = 48, with_depth=True, with_gt=True,
                     calibration=True) -> Path:
    """A TUM-layout folder: rgb/ and depth/ PNGs, list files, ground truth and calibration.json."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines, depth_lines, gt_lines = ["# rgb"], ["# depth"], ["# timestamp tx ty tz qx qy qz qw"]
    for i in range(n):
        t = 1.0 + i / 10
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), cv2.cvtColor(textured_frame(i, width, height), cv2.COLOR_RGB2BGR))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        if with_depth:
            depth = (np.full((height, width), 1.0 + 0.1 * i) * 5000).astype(np.uint16)
            depth[0, 0] = 0
            td = t + 0.005  # depth is stamped a little later, as in TUM
            cv2.imwrite(str(root / "depth" / f"{td:.6f}.png"), depth)
            depth_lines.append(f"{td:.6f} depth/{td:.6f}.png")
        gt_lines.append(f"{t + 0.001:.6f} {0.1 * i} 0.0 0.0 0.0 0.0 0.0 1.0")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    if with_depth:
        (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    if with_gt:
        (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    if calibration:
        (root / "calibration.json").write_text(json.dumps(
            {"fx": 60.0, "fy": 61.0, "cx": 31.5, "cy": 23.5, "width": width, "height": height, "depth_factor": 5000}))
    return root


@pytest.fixture
def video(tmp_path) -> Path:
    return write_video(tmp_path / "clip.mp4", 12)


@pytest.fixture
def tum_folder(tmp_path) -> Path:
    return write_tum_folder(tmp_path / "scene")


def run_cli(*args, check=None, timeout=120, **kw) -> subprocess.CompletedProcess:
    """Run `dlrecon ARGS` in a subprocess, as a user would."""
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    proc = subprocess.run([sys.executable, "-m", "pipelines.cli", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=timeout, cwd=kw.pop("cwd", REPO), **kw)
    if check is not None:
        assert proc.returncode == check, f"exit {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    return proc


@pytest.fixture
def cli():
    return run_cli

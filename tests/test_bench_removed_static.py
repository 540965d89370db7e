"""tools/bench_ablation.py counts how many of the objects a run removed are static in the scene's ground truth."""

import json
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import bench_ablation  # noqa: E402


def test_removed_static_counts_objects_mostly_off_the_movers(tmp_path):
    run, scene = tmp_path / "run", tmp_path / "scene"
    (run / "map").mkdir(parents=True)
    (run / "precompute" / "labels").mkdir(parents=True)
    (scene / "labels").mkdir(parents=True)
    (scene / "objects.json").write_text(json.dumps({"5": {"motion": "moved"}, "6": {"motion": "static"}}))
    (scene / "rgb.txt").write_text("# t file\n0.0 rgb/000000.png\n1.0 rgb/000001.png\n")
    (run / "map" / "dynamic_objects.json").write_text(json.dumps([{"id": 3}, {"id": 4}, {"id": 9}]))
    gt = np.zeros((8, 8), np.uint16)
    gt[:, :4] = 5  # the moved box: the left half, both frames
    for i in range(2):
        ours = np.zeros((8, 8), np.uint16)
        ours[:, :3] = 3  # on the box: dynamic
        ours[:, 4:] = 4  # off it: static
        ours[0, 3] = 9 if i == 0 else 0  # one pixel on the box: dynamic
        cv2.imwrite(str(run / "precompute" / "labels" / f"{i:06d}.png"), ours)
        cv2.imwrite(str(scene / "labels" / f"{i:06d}.png"), gt)
    assert bench_ablation.removed_static(run, scene) == 1
    (run / "map" / "dynamic_objects.json").write_text("[]")
    assert bench_ablation.removed_static(run, scene) == 0

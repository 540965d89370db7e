"""tools/bench_ablation.py splits the moved objects' clean-plate PSNR by phase: at rest where it started, carried,
at rest where it ended."""

import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import bench_ablation  # noqa: E402


def _scene(tmp_path: Path) -> Path:
    scene = tmp_path / "scene"
    (scene / "labels").mkdir(parents=True)
    (scene / "clean").mkdir()
    here, there = [[0, 0, 0], [1, 1, 1]], [[2, 0, 0], [3, 1, 1]]
    boxes = [here, here, [[1, 0, 0], [2, 1, 1]], there, there]  # at rest, at rest, carried, at rest, at rest
    walker = {"motion": "moving", "frames": [{"aabb": [[i, 0, 0], [i + 1, 1, 1]]} for i in range(5)]}
    (scene / "dynamic_poses.json").write_text(json.dumps({"objects": {
        "7": {"motion": "moved", "frames": [{"aabb": b} for b in boxes]}, "8": walker}}))
    (scene / "rgb.txt").write_text("# t file\n" + "".join(f"{i}.0 rgb/{i:06d}.png\n" for i in range(5)))
    for i in range(5):
        labels = np.zeros((4, 6), np.uint16)
        labels[:2, :2] = 7  # the box: 4 pixels
        labels[2:, 4:] = 8  # the walker: not a moved object
        cv2.imwrite(str(scene / "labels" / f"{i:06d}.png"), labels)
        cv2.imwrite(str(scene / "clean" / f"{i:06d}.png"), np.full((4, 6, 3), 100, np.uint8))
    return scene


def test_moved_phases_follow_the_objects_volume(tmp_path):
    scene = _scene(tmp_path)
    assert bench_ablation.moved_phases(scene) == {7: ["start", "start", "carried", "end", "end"]}


def test_phase_psnrs_score_the_moved_objects_pixels_of_each_phase(tmp_path):
    scene = _scene(tmp_path)
    renders = {}
    for i, err in enumerate([51, 51, 0, 0, 0]):  # wrong by 0.2 on the box where it started, right elsewhere
        r = np.full((4, 6, 3), 100, np.uint8)
        r[:2, :2] += err
        r[2:, 4:] = 0  # the walker's pixels are not scored here
        renders[i] = r
    renders[4][:2, :2] = 125  # at the end, one frame of two wrong by 25/255
    out = bench_ablation.phase_psnrs(renders, scene)
    assert math.isclose(out["clean_psnr_moved_start_db"], -10 * math.log10(0.2 ** 2), rel_tol=1e-9)
    assert out["clean_psnr_moved_carried_db"] == -10 * math.log10(1e-12)  # a perfect render, floored
    assert math.isclose(out["clean_psnr_moved_end_db"], -10 * math.log10((25 / 255) ** 2 / 2), rel_tol=1e-9)
    # a scene without moved objects: no figures
    (scene / "dynamic_poses.json").write_text(json.dumps({"objects": {}}))
    assert all(math.isnan(v) for v in bench_ablation.phase_psnrs(renders, scene).values())

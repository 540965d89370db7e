"""The precompute stage end to end: dataset labels reproduced exactly, the default path on a generated scene,
artifacts through the CLI, and a failing frame reported by index."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from conftest import run_cli, write_tum_folder

from dlrecon.config import PrecomputeConfig
from dlrecon.errors import DlreconError
from dlrecon.io.exr import read_exr_channel
from dlrecon.semantics.batch import run_precompute


def _add_labels(root, n, width, height):
    (root / "labels").mkdir()
    names = sorted(p.name for p in (root / "rgb").iterdir())
    truth = []
    for i, name in enumerate(names):
        lab = np.full((height, width), 3, np.uint16)
        lab[5:20, 4 + 3 * i:20 + 3 * i] = 7
        lab[30:, :10] = 0
        cv2.imwrite(str(root / "labels" / name), lab)
        truth.append(lab)
    (root / "objects.json").write_text(json.dumps({"3": {"class": "wall"}, "7": {"class": "person", "motion": "moving"}}))
    return truth


def test_dataset_labels_are_reproduced_exactly_through_the_cli(tmp_path):
    root = write_tum_folder(tmp_path / "scene", n=5)
    truth = _add_labels(root, 5, 64, 48)
    run = tmp_path / "run"
    run_cli("process", root, "-o", run, "--until", "precompute", "-q", "--set", "precompute.segmenter=dataset", check=0)
    out = run / "precompute"
    for i, lab in enumerate(truth):
        got = cv2.imread(str(out / "labels" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert got.dtype == np.uint16 and np.array_equal(got, lab)
    objects = json.loads((out / "objects.json").read_text())
    assert set(objects) == {"3", "7"}
    assert objects["7"] == {"class": "person", "first_frame": 0, "last_frame": 4, "frames": 5, "pixels": 5 * 15 * 16}
    assert objects["3"]["class"] == "wall"
    # depth=auto took the sensor depth: the EXR holds the ingest depth in metres
    z = read_exr_channel(out / "depth" / "000002.exr", "Z")
    assert np.allclose(z, np.load(run / "ingest" / "depth" / "000002.npy"))
    assert (out / "preview.png").is_file()


def test_default_segmenter_runs_end_to_end_on_a_plain_video(tmp_path, video):
    run = tmp_path / "run"
    run_cli("process", video, "-o", run, "--until", "precompute", "-q", "--set", "precompute.workers=2", check=0)
    out = run / "precompute"
    labels = sorted((out / "labels").iterdir())
    assert len(labels) == 12 and not (out / "depth").exists()  # no depth input, no depth model: none
    maps = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in labels]
    assert all(m.dtype == np.uint16 for m in maps)
    # the moving disc (conftest.textured_frame) is an object, never the background (id 0, precompute.max_share)
    yy, xx = np.mgrid[0:240, 0:320]
    on_disc = [(m[(xx - (20 + 5 * i)) ** 2 + (yy - 120) ** 2 < 14 ** 2] > 0).mean() for i, m in enumerate(maps)]
    assert sum(v > 0.9 for v in on_disc) >= 10, on_disc
    objects = json.loads((out / "objects.json").read_text())
    assert all(v["class"] == "unknown" and v["first_frame"] <= v["last_frame"] for v in objects.values())
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["summary"]["workers"] == 2 and manifest["summary"]["depth"] == "none"
    status = run_cli("status", run, check=0).stdout
    assert "precompute" in status and "done" in status


def test_model_errors_name_the_option_on_the_command_line(tmp_path, video):
    run = tmp_path / "run"
    proc = run_cli("process", video, "-o", run, "--until", "precompute", "-q",
                   "--set", "precompute.segmenter=onnx", "--set", f"precompute.segmenter_model={tmp_path}/x.onnx")
    assert proc.returncode != 0
    assert f"precompute.segmenter_model: file not found: {tmp_path}/x.onnx" in proc.stderr
    assert "Traceback" not in proc.stderr
    proc = run_cli("run", "precompute", run, "--set", "precompute.segmenter=dataset")
    assert proc.returncode != 0 and "no labels/ folder" in proc.stderr
    proc = run_cli("run", "precompute", run, "--set", "precompute.segmenter=graph", "--set", "precompute.motion=rigid")  # no depth
    assert proc.returncode != 0 and "precompute.motion=rigid needs depth" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_failing_frame_is_reported_with_its_index(tmp_path, video):
    run = tmp_path / "run"
    run_cli("process", video, "-o", run, "--until", "ingest", "-q", check=0)
    (run / "ingest" / "frames" / "000005.png").write_bytes(b"garbage")
    with pytest.raises(DlreconError, match="frame 5 failed"):
        run_precompute(run / "ingest", tmp_path / "out", PrecomputeConfig(workers=2))


@pytest.fixture(scope="module")
def walk_scene(tmp_path_factory):
    from dlrecon.scenes import write_scene
    root = tmp_path_factory.mktemp("walk") / "scene"
    write_scene(root, "walk", 320, 240, 40, 15.0, 7, workers=2)
    return root


@pytest.mark.slow
def test_a_walking_person_keeps_one_id_with_the_default_segmenter(tmp_path, walk_scene):
    run = tmp_path / "run"
    run_cli("process", walk_scene, "-o", run, "--until", "precompute", "-q", check=0, timeout=300)
    objects = json.loads((walk_scene / "objects.json").read_text())
    person = [int(k) for k, v in objects.items() if v["class"] == "person"]
    assert person
    for pid in person:
        dominant = []
        for i in range(40):
            gt = cv2.imread(str(sorted((run / "ingest" / "labels").iterdir())[i]), cv2.IMREAD_UNCHANGED) == pid
            if gt.sum() < 200:
                continue
            pred = cv2.imread(str(run / "precompute" / "labels" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
            ids, counts = np.unique(pred[gt], return_counts=True)
            dominant.append(int(ids[counts.argmax()]))
        # the default segmenter cuts a walker into parts (head, torso, legs) that colour keeps apart; parts that
        # the motion cue (rigid, with the scene's depth) sees moving side by side are grouped into one object, so
        # the person's most common id is the same in every frame of this 40-frame scene. Measured: 1 id in all 40
        # frames; without the moving-parts rules 2 ids (13 frames, then 27). Not yet over 100 frames: on walk
        # seeds 0-3 the main id holds in 64% of the frames, on held-out seeds 13-15 in 35-58%
        # (tools/bench_precompute.py --frames 100)
        assert len(dominant) >= 30 and len(set(dominant)) == 1, str(dominant)


MAIN_SCRIPT = '''
import os
import sys
from pathlib import Path

if __name__ == "__mp_main__":  # a worker importing this script, as spawn and forkserver children do
    with open(os.environ["DLRECON_TEST_MARK"], "a") as f:
        f.write("imported by a worker\\n")

from dlrecon.config import PrecomputeConfig
from dlrecon.semantics.batch import run_precompute

if __name__ == "__main__":
    run_precompute(Path(sys.argv[1]), Path(sys.argv[2]), PrecomputeConfig(workers=2))
'''


def test_precompute_workers_do_not_import_the_callers_main_module(tmp_path, video):
    """The workers need only the batch module: the `dlrecon` command's main module would import every stage
    (torch included) in each worker before its first frame."""
    import os
    import subprocess
    import sys

    from conftest import REPO
    run = tmp_path / "run"
    run_cli("process", video, "-o", run, "--until", "ingest", "-q", check=0)
    script = tmp_path / "main_script.py"
    script.write_text(MAIN_SCRIPT)
    mark = tmp_path / "mark.txt"
    env = dict(os.environ, PYTHONPATH=str(REPO), DLRECON_TEST_MARK=str(mark))
    proc = subprocess.run([sys.executable, str(script), str(run / "ingest"), str(tmp_path / "out")], env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert len(list((tmp_path / "out" / "labels").iterdir())) == 12
    assert not mark.exists(), mark.read_text()

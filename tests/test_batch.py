"""`dlrecon batch`: inputs, run folders equal to `dlrecon process`'s, a broken input, a killed worker, resume,
and the precompute frames as Ray tasks.

`dlrecon process` is deterministic run to run except for export/report.html, which records the run folder's
path and each stage's wall time, peak memory and date: that one file is compared with those fields masked
(every other manifest-listed file by sha256)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from dlrecon.config import PrecomputeConfig
from dlrecon.scenes import write_scene
from dlrecon.semantics.batch import frame_executor, run_precompute
from pipelines.batch import collect_inputs, run_names
from pipelines.cli import main
from pipelines.runner import file_checksum

REPO = Path(__file__).resolve().parents[1]
STAGES = ("ingest", "precompute", "track", "map", "refine", "export")
# tiny and quick, the same for the reference runs and the batch (what is compared is batch vs process)
FAST = ["--set", "map.final_iters=10", "--set", "export.formats=[ply,semantic-ply,objects,exr,colmap,tum]"]

try:
    import ray  # noqa: F401
    HAVE_RAY = True
except ImportError:
    HAVE_RAY = False
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason="Ray is not installed (the cluster extra: pip install -e '.[cluster]')")


def cli(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO), RAY_DEDUP_LOGS="0")
    return subprocess.run([sys.executable, "-m", "pipelines.cli", *args], capture_output=True, text=True,
                          env=env, timeout=timeout)


def manifest_files(run: Path) -> dict[str, str]:
    """stage/file -> sha256 of every file the stages' manifests list."""
    out = {}
    for s in STAGES:
        m = json.loads((run / s / "manifest.json").read_text())
        assert m["status"] == "complete"
        for f, info in m["files"].items():
            out[f"{s}/{f}"] = info["sha256"]
    return out


def masked_report(run: Path) -> str:
    """export/report.html without what differs between two identical runs: the run folder's path and name,
    the stages' wall times, peak memory and creation dates."""
    text = (run / "export" / "report.html").read_text()
    text = text.replace(str(run.parent), "RUNS")
    text = re.sub(r'<td class="n">[0-9.]+</td>', "<td>N</td>", text)
    return re.sub(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d[+\-Z0-9:]*", "DATE", text)


def assert_same_run(run: Path, ref: Path) -> None:
    a, b = manifest_files(run), manifest_files(ref)
    assert sorted(a) == sorted(b)
    differ = [f for f in a if a[f] != b[f]]
    assert differ in ([], ["export/report.html"]), f"{run.name}: files differ from dlrecon process's: {differ}"
    assert masked_report(run) == masked_report(ref)


# ----- inputs (no Ray needed)
def test_inputs_from_list_files_and_folders(tmp_path):
    videos = tmp_path / "videos"
    videos.mkdir()
    for n in ("b.mp4", "a.MOV", "notes.md"):
        (videos / n).write_bytes(b"x")
    imgs = tmp_path / "shots" / "day1"
    imgs.mkdir(parents=True)
    (imgs / "0001.png").write_bytes(b"x")
    tum = tmp_path / "shots" / "tum"
    tum.mkdir()
    (tum / "rgb.txt").write_text("")
    other = tmp_path / "elsewhere"
    other.mkdir()
    (other / "b.mp4").write_bytes(b"x")
    listing = tmp_path / "list.txt"
    listing.write_text(f"# my captures\nvideos/b.mp4\n\n{other / 'b.mp4'}  # same name, other folder\nmissing.mp4\n")
    got = collect_inputs([videos, tmp_path / "shots", listing, imgs])
    assert got == [(videos / "a.MOV").resolve(), (videos / "b.mp4").resolve(), imgs.resolve(), tum.resolve(),
                   (other / "b.mp4").resolve(), (tmp_path / "missing.mp4").resolve()]
    assert run_names(got) == ["a", "b", "day1", "tum", "b-2", "missing"]


def test_bad_options_are_one_line_errors(tmp_path, capsys):
    for extra, says in ((["--set", "map.no_such_key=1"], "no_such_key"), (["--frame-tasks"], "--engine ray"),
                        (["--workers", "0"], "--workers")):
        assert main(["batch", str(tmp_path), "-o", str(tmp_path / "out"), *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("dlrecon: error:") and says in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "out").exists()  # refused before anything was written


# ----- whole runs
@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Three tiny generated scenes, a broken video, and `dlrecon process`'s run folder of each scene."""
    root = tmp_path_factory.mktemp("batch")
    inputs = []
    for seed, preset in ((1, "moved_box"), (2, "walk"), (3, "moved_box")):
        p = root / "scenes" / f"s{seed}"
        write_scene(p, preset, 96, 72, 10, 15.0, seed, workers=1)
        inputs.append(p)
    broken = root / "scenes" / "broken.mp4"
    broken.write_bytes(os.urandom(4096))
    for p in inputs:  # in this process: one torch import for the three
        assert main(["process", str(p), "-o", str(root / "ref" / p.name), "-q", *FAST]) == 0
    return root, inputs, broken


@pytest.fixture(scope="module")
def ray_batch(scenes):
    """`dlrecon batch --engine ray --workers 2` over the three scenes and the broken video; the worker that
    runs s2 is killed (SIGKILL) in the middle of its map stage."""
    root, inputs, broken = scenes
    out = root / "out"
    killed: list[int] = []

    def kill_mid_map():
        deadline = time.time() + 600
        while time.time() < deadline and not killed:
            # the runner's temporary stage folder: .tmp-map-PID (or .dlrecon-tmp-map-PID)
            for tmp in (out / "s2").glob(".*tmp-map-*") if (out / "s2").is_dir() else []:
                pid = int(tmp.name.rsplit("-", 1)[1])
                try:
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                except ProcessLookupError:
                    pass
                break
            time.sleep(0.05)

    watcher = threading.Thread(target=kill_mid_map, daemon=True)
    watcher.start()
    r = cli("batch", *map(str, inputs), str(broken), "-o", str(out), "--engine", "ray", "--workers", "2", *FAST)
    watcher.join(1)
    return out, r, killed


@needs_ray
@pytest.mark.slow
def test_ray_batch_runs_equal_dlrecon_process(scenes, ray_batch):
    root, inputs, _ = scenes
    out, r, _ = ray_batch
    summary = json.loads((out / "batch.json").read_text())
    assert summary["engine"] == "ray" and summary["workers"] == 2
    rows = {row["name"]: row for row in summary["inputs"]}
    for p in inputs:
        assert rows[p.name]["status"] == "done", rows[p.name]
        assert rows[p.name]["frames"] == 10 and rows[p.name]["ate_rmse_m"] >= 0
        assert_same_run(out / p.name, root / "ref" / p.name)
    html = (out / "batch.html").read_text()
    assert 'href="s1/report.html"' in html and "broken" in html


@needs_ray
@pytest.mark.slow
def test_broken_input_gives_its_error_line_and_the_rest_finish(ray_batch):
    out, r, _ = ray_batch
    assert r.returncode == 1, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("dlrecon: broken:")]
    assert len(lines) == 1 and "is not a video that OpenCV can read" in lines[0], r.stdout
    assert "3 done, 0 skipped, 1 failed" in r.stdout
    assert "Traceback" not in r.stdout + r.stderr
    row = next(x for x in json.loads((out / "batch.json").read_text())["inputs"] if x["name"] == "broken")
    assert row["status"] == "failed" and "OpenCV" in row["error"]


@needs_ray
@pytest.mark.slow
def test_killed_worker_is_retried_and_the_run_is_the_same(scenes, ray_batch):
    root, _, _ = scenes
    out, r, killed = ray_batch
    assert killed, "the watcher never saw s2's map stage running"
    row = next(x for x in json.loads((out / "batch.json").read_text())["inputs"] if x["name"] == "s2")
    assert row["status"] == "done" and row["attempts"] == 2 and row["pid"] != killed[0]
    assert not list((out / "s2").glob(".*tmp-*"))  # the retry cleaned the killed attempt's half-written stage
    assert_same_run(out / "s2", root / "ref" / "s2")


@needs_ray
@pytest.mark.slow
def test_second_batch_skips_complete_inputs(scenes, ray_batch):
    """Resume, here through the local engine: complete runs are skipped, no worker started for them."""
    root, inputs, broken = scenes
    out, _, _ = ray_batch
    before = {p.name: manifest_files(out / p.name) for p in inputs}
    r = cli("batch", *map(str, inputs), "-o", str(out), "--engine", "local", "--workers", "2", *FAST)
    assert r.returncode == 0 and "0 done, 3 skipped, 0 failed" in r.stdout, r.stdout + r.stderr
    assert {p.name: manifest_files(out / p.name) for p in inputs} == before
    rows = {x["name"]: x for x in json.loads((out / "batch.json").read_text())["inputs"]}
    assert rows["s1"]["status"] == "skipped" and rows["s1"]["ate_rmse_m"] >= 0 and "pid" not in rows["s1"]


@needs_ray
@pytest.mark.slow
def test_precompute_frames_as_ray_tasks_are_bit_identical(scenes, tmp_path):
    """The precompute stage's frames on a local 2-CPU Ray cluster, in runs of 3: the same files, bit for bit,
    as the local stage's pool (the reference run, precompute.workers=0: two processes here)."""
    import ray

    from dlrecon.cluster import ray_frame_executor

    root, _, _ = scenes
    ref = root / "ref" / "s2"
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": str(REPO)}})
    try:
        executor = ray_frame_executor(chunk=3)
        with frame_executor(executor):
            summary = run_precompute(ref / "ingest", tmp_path / "pre", PrecomputeConfig())
    finally:
        ray.shutdown()
    assert executor.tasks == 4 and summary["frames"] == 10
    want = json.loads((ref / "precompute" / "manifest.json").read_text())["files"]
    got = {f.relative_to(tmp_path / "pre").as_posix(): f for f in (tmp_path / "pre").rglob("*") if f.is_file()}
    assert sorted(got) == sorted(want)
    for name, f in got.items():
        assert file_checksum(f) == want[name]["sha256"], name


@needs_ray
@pytest.mark.slow
def test_copy_back_makes_runs_on_the_node_and_resumes_from_what_came_back(scenes, tmp_path):
    """--copy-back (nodes that do not see OUT): the run is made in a node-local folder and copied into
    OUT; a second batch sends the incomplete run along and resumes it (ingest is not run again)."""
    import ray

    root, inputs, _ = scenes
    out = tmp_path / "out"
    ref = root / "ref" / "s1"
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": str(REPO)}})
    try:
        args = ["batch", str(inputs[0]), "-o", str(out), "--engine", "ray", "--copy-back", "-q", *FAST]
        assert main([*args, "--until", "ingest"]) == 0
        first = json.loads((out / "s1" / "ingest" / "manifest.json").read_text())
        assert main([*args, "--until", "precompute"]) == 0
    finally:
        ray.shutdown()
    row = json.loads((out / "batch.json").read_text())["inputs"][0]
    assert row["status"] == "done" and row["host"]
    assert json.loads((out / "s1" / "ingest" / "manifest.json").read_text())["id"] == first["id"]
    for stage in ("ingest", "precompute"):
        a = json.loads((out / "s1" / stage / "manifest.json").read_text())["files"]
        b = json.loads((ref / stage / "manifest.json").read_text())["files"]
        # the same files with the same contents (the manifest also records each file's mtime, which differs)
        assert {k: v["sha256"] for k, v in a.items()} == {k: v["sha256"] for k, v in b.items()}, stage
    assert sorted(p.name for p in out.iterdir()) == [".batch", "batch.html", "batch.json", "s1"]
    assert not (out / "s1" / ".lock").exists() and not (out / "s1" / ".dlrecon-lock").exists()  # the node's lock stays there


def _niceness(job: dict) -> dict:
    import os
    return {"nice": os.nice(0), "omp": os.environ.get("OMP_NUM_THREADS")}


@needs_ray
def test_a_local_ray_instance_runs_its_tasks_at_normal_priority():
    """Ray's default worker niceness (15) would let any busy process starve an input; the local engine's
    workers run at the caller's priority, and so must Ray's, with the task's thread count in the environment."""
    import sys

    import ray
    from ray import cloudpickle

    from dlrecon.cluster import RayEngine, Resources
    if ray.is_initialized():
        ray.shutdown()
    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers do not see tests/ on their path
    with RayEngine(workers=1, resources=Resources(cpus=1)) as engine:
        (index, result, error), = list(engine.map(_niceness, [{}]))
    assert error is None and result == {"nice": os.nice(0), "omp": "1"}

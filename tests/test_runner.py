"""Run folders: manifests, resume, staleness, atomic stage writes, the lock, and user errors."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from conftest import REPO, write_video

from dlrecon.config import Config, apply_overrides
from pipelines.runner import RunFolder, Stage


def test_process_writes_a_complete_manifest_and_resumes(tmp_path, video, cli):
    run = tmp_path / "run"
    first = cli("process", video, "-o", run, check=0, timeout=300)   # the whole chain: 120 s ran out on a loaded machine
    assert "ingest" in first.stderr
    m = json.loads((run / "ingest" / "manifest.json").read_text())
    for key in ("stage", "dlrecon_version", "config", "config_hash", "inputs", "files", "wall_time_s",
                "peak_rss_mb", "status", "id"):
        assert key in m
    assert m["status"] == "complete" and m["config"]["ingest"]["long_side"] == 640
    assert m["inputs"]["source"]["path"] == str(video.resolve())
    assert len([f for f in m["files"] if f.startswith("frames/")]) == 12
    assert all(len(info["sha256"]) == 64 for info in m["files"].values())
    assert m["peak_rss_mb"] > 10

    again = cli("process", video, "-o", run, check=0)
    assert "up to date, skipped" in again.stderr
    assert json.loads((run / "ingest" / "manifest.json").read_text())["id"] == m["id"]

    status = cli("status", run, check=0).stdout  # the whole chain ran on the clip
    for stage in ("ingest", "precompute", "track", "map", "refine", "export"):
        assert any(line.split()[:2] == [stage, "done"] for line in status.splitlines()), status
    assert (run / "report.html").is_file()

    changed = cli("process", video, "-o", run, "--set", "ingest.long_side=160", "--until", "ingest", check=0)
    assert "stale (config changed)" in changed.stderr
    m2 = json.loads((run / "ingest" / "manifest.json").read_text())
    assert m2["id"] != m["id"] and m2["summary"]["width"] == 160
    assert yaml_value(run, "ingest", "long_side") == 160  # the run folder remembers the config

    status = cli("status", run, check=0).stdout  # a changed ingest makes every later stage stale
    assert [line.split()[1] for line in status.splitlines()[2:8]] == ["done"] + ["stale"] * 5, status

    rerun = cli("run", "ingest", run, check=0)  # identical output: the id comes from content, so it stays
    assert json.loads((run / "ingest" / "manifest.json").read_text())["id"] == m2["id"]
    assert "done" in rerun.stderr


def yaml_value(run, section, key):
    import yaml
    return yaml.safe_load((run / "config.yaml").read_text())[section][key]


def test_deleted_artifact_file_makes_the_stage_stale(tmp_path, video, cli):
    run = tmp_path / "run"
    cli("process", video, "-o", run, "--until", "ingest", check=0)
    (run / "ingest" / "frames" / "000003.png").unlink()
    assert "stale" in cli("status", run, check=0).stdout
    out = cli("process", video, "-o", run, "--until", "ingest", check=0)
    assert "re-running" in out.stderr and (run / "ingest" / "frames" / "000003.png").exists()


def _chain(calls):
    """A three-stage chain defined by the test (the runner's mechanics, independent of the real stages)."""
    def make(name):
        def run(ctx):
            calls.append(name)
            for src in ctx.inputs.values():
                assert (src / "value.txt").exists()
            (ctx.out / "value.txt").write_text(f"{name} {ctx.config.map.gamma}")
            return {"ok": True}
        return run
    return [Stage("ingest", (), ("ingest",), make("ingest")),
            Stage("track", ("ingest",), ("track",), make("track")),
            Stage("map", ("track",), ("map",), make("map"))]


def test_staleness_follows_config_sections_and_the_chain(tmp_path, video):
    calls = []
    folder = RunFolder(tmp_path / "run", _chain(calls))
    folder.create()
    folder.set_source(video)
    config = Config()
    with folder.lock():
        for stage in folder.stages:
            folder.run_stage(stage, config)
    assert [s.state for s in folder.states(config)] == ["done"] * 3

    changed = apply_overrides(Config(), ["track.sigma=2.0"])
    states = folder.states(changed)
    assert [s.state for s in states] == ["done", "stale", "stale"]
    assert states[1].reason == "config changed" and states[2].reason == "input track is stale"

    only_map = apply_overrides(Config(), ["map.gamma=0.9"])
    assert [s.state for s in folder.states(only_map)] == ["done", "done", "stale"]

    with folder.lock():  # re-running a stage with the same output keeps the later ones valid (content ids)
        folder.run_stage(folder.by_name["ingest"], config)
    assert [s.state for s in folder.states(config)] == ["done"] * 3

    with folder.lock():  # ... and a different output makes them stale
        folder.run_stage(folder.by_name["ingest"], apply_overrides(Config(), ["map.gamma=0.9"]))
    states = folder.states(config)
    assert [s.state for s in states] == ["done", "stale", "stale"]
    assert states[1].reason == "input changed"


def test_a_failing_stage_leaves_nothing_trusted(tmp_path, video):
    def boom(ctx):
        (ctx.out / "half.txt").write_text("half")
        raise RuntimeError("stage crashed")
    folder = RunFolder(tmp_path / "run", [Stage("ingest", (), ("ingest",), boom)])
    folder.create()
    folder.set_source(video)
    with folder.lock(), pytest.raises(RuntimeError):
        folder.run_stage(folder.stages[0], Config())
    assert not (tmp_path / "run" / "ingest").exists()
    assert not list((tmp_path / "run").glob(".dlrecon-tmp-*"))
    assert folder.states(Config())[0].state == "missing"


def test_killed_stage_leaves_no_trusted_artifact_and_rerun_matches(tmp_path, cli):
    video = write_video(tmp_path / "long.mp4", 240, 640, 480)
    run = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-m", "pipelines.cli", "-q", "process", str(video), "-o", str(run)],
                            env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    killed = False
    while time.time() < deadline and proc.poll() is None:
        tmps = list(run.glob(".dlrecon-tmp-ingest-*/frames/*.png")) if run.exists() else []
        if len(tmps) >= 5:
            proc.send_signal(signal.SIGKILL)
            killed = True
            break
        time.sleep(0.01)
    proc.wait()
    assert killed, "ingest finished before it could be killed; make the clip longer"
    assert not (run / "ingest" / "manifest.json").exists()
    assert "missing" in cli("status", run, check=0).stdout

    cli("process", video, "-o", run, "--until", "ingest", check=0)
    assert not list(run.glob(".dlrecon-tmp-*"))
    clean = tmp_path / "clean"
    cli("process", video, "-o", clean, "--until", "ingest", check=0)
    files = lambda r: {k: v["sha256"] for k, v in json.loads((r / "ingest" / "manifest.json").read_text())["files"].items()}
    assert files(run) == files(clean)


def test_a_second_writer_is_refused(tmp_path, video, cli):
    run = tmp_path / "run"
    cli("process", video, "-o", run, "--until", "ingest", check=0)
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; sys.path.insert(0, sys.argv[1]);"
        "from pipelines.runner import RunFolder; from pipelines.stages import STAGES;"
        "f = RunFolder(sys.argv[2], STAGES);\n"
        "with f.lock():\n    print('locked', flush=True); time.sleep(30)"), str(REPO), str(run)],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        out = cli("process", video, "-o", run, "--force")
        assert out.returncode == 2
        assert f"in use by another dlrecon process (pid {holder.pid})" in out.stderr
    finally:
        holder.kill()
        holder.wait()
    cli("process", video, "-o", run, "--until", "ingest", check=0)


def _one_line_error(proc, fragment):
    assert proc.returncode == 2, proc.stderr
    lines = [l for l in proc.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("dlrecon: error:"), proc.stderr
    assert fragment in lines[0]
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("args, fragment", [
    (["process", "{tmp}/missing.mp4", "-o", "{tmp}/run"], "input not found"),
    (["process", "{tmp}/notes.mp4", "-o", "{tmp}/run"], "is not a video"),
    (["process", "{video}", "-o", "{tmp}/run", "--set", "map.gama=1"], "unknown config key 'map.gama'"),
    (["process", "{video}", "-o", "{tmp}/run", "--set", "map.gamma=fast"], "expected a number"),
    (["process", "{video}", "-o", "{tmp}/afile/run"], "cannot write output folder"),
    (["process", "{video}", "-o", "{tmp}/run", "--intrinsics", "1,2"], "four numbers"),
    (["process", "{tmp}/scene", "-o", "{tmp}/run"], "points outside the dataset folder"),
    (["status", "{tmp}/nowhere"], "run folder not found"),
    (["run", "ingest", "{tmp}"], "not a dlrecon run folder"),
    (["process"], "required"),
    (["frobnicate"], "invalid choice"),
])
def test_user_errors_are_one_line_and_leave_nothing_trusted(tmp_path, video, cli, args, fragment):
    (tmp_path / "notes.mp4").write_text("not a video")
    (tmp_path / "afile").write_text("a file, not a folder")
    (tmp_path / "scene").mkdir()
    (tmp_path / "scene" / "rgb.txt").write_text("1.0 ../notes.mp4\n")
    args = [a.format(tmp=tmp_path, video=video) for a in args]
    _one_line_error(cli(*args), fragment)
    assert not (tmp_path / "run" / "ingest" / "manifest.json").exists()
    assert not list(tmp_path.glob("run/.dlrecon-tmp-*"))

"""Issue 19: a hostile user's inputs and faults, each through the CLI (exit code, one-line message, disk).

docs/RELIABILITY.md lists every case here with what it gets."""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import REPO, run_cli, write_tum_folder, write_video


def one_line_error(proc, fragment: str) -> str:
    assert proc.returncode == 2, f"exit {proc.returncode}\n{proc.stderr}"
    lines = [l for l in proc.stderr.splitlines() if l.strip() and l.startswith("dlrecon: error:")]
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    assert fragment in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def tiny(tmp_path) -> Path:
    return write_video(tmp_path / "one.mp4", 6, 160, 120)


FAST = ["--set", "export.formats=ply,tum"]  # the chain's exports without the mesh, to keep the runs short


@pytest.fixture(scope="module")
def full_run(tmp_path_factory) -> Path:
    """A whole chain on a 6-frame 64x48 RGB-D scene with ground truth (metric track)."""
    root = tmp_path_factory.mktemp("full")
    scene = write_tum_folder(root / "scene", n=6)
    run_cli("-q", "process", scene, "-o", root / "run", *FAST, check=0, timeout=600)
    return root / "run"


def snapshot(folder: Path) -> dict:
    """Every file under folder with its sha256 (what must not change; the lock file holds the last pid)."""
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != ".dlrecon-lock"}


def cli_with_faults(under: Path, errno_name: str, *args, ops: str = "all", tmp: Path) -> subprocess.CompletedProcess:
    """dlrecon ARGS where every write under `under` fails with errno (tests/write_faults.py as sitecustomize)."""
    hook = tmp / "hook"
    hook.mkdir(exist_ok=True)
    shutil.copyfile(REPO / "tests" / "write_faults.py", hook / "sitecustomize.py")
    env = dict(os.environ, PYTHONPATH=f"{hook}:{REPO}", PYTHONUNBUFFERED="1", DLRECON_FAIL_UNDER=str(under),
               DLRECON_FAIL_ERRNO=errno_name, DLRECON_FAIL_OPS=ops)
    return subprocess.run([sys.executable, "-m", "pipelines.cli", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=300, cwd=REPO)


def test_1_a_folder_that_is_not_a_run_is_refused_and_nothing_of_the_users_is_lost(tmp_path, tiny, cli):
    u = tmp_path / "u"
    (u / "export").mkdir(parents=True)
    (u / ".tmp-notes").mkdir()
    (u / ".old-draft").mkdir()
    (u / "export" / "important.txt").write_text("x")
    (u / ".tmp-notes" / "keep.txt").write_text("k")
    (u / ".old-draft" / "d.txt").write_text("d")
    before = sorted(p.relative_to(u).as_posix() for p in u.rglob("*"))

    one_line_error(cli("process", tiny, "-o", u, "--until", "ingest"), "is not empty and is not a dlrecon run")
    assert sorted(p.relative_to(u).as_posix() for p in u.rglob("*")) == before
    # --force-into still refuses an entry named like the run's own (it would be replaced)
    one_line_error(cli("process", tiny, "-o", u, "--until", "ingest", "--force-into"), "already holds 'export'")
    assert sorted(p.relative_to(u).as_posix() for p in u.rglob("*")) == before

    (u / "export").rename(u / "my-export")
    cli("process", tiny, "-o", u, "--until", "ingest", "--force-into", check=0)
    assert (u / "my-export" / "important.txt").read_text() == "x"
    assert (u / ".tmp-notes" / "keep.txt").read_text() == "k"
    assert (u / ".old-draft" / "d.txt").read_text() == "d"
    assert (u / "ingest" / "manifest.json").is_file()

    # now a run folder: a resume cleans only its own recorded leftovers, never a look-alike of the user's
    (u / ".dlrecon-tmp-ingest-99999").mkdir()
    (u / ".dlrecon-tmp-ingest-99999" / "mine.txt").write_text("m")
    cli("process", tiny, "-o", u, "--until", "ingest", "--force", check=0)
    assert (u / ".dlrecon-tmp-ingest-99999" / "mine.txt").read_text() == "m"
    assert (u / ".tmp-notes" / "keep.txt").read_text() == "k"
    assert json.loads((u / "run.json").read_text())["scratch"] == []
    # a stage folder without a dlrecon manifest is never replaced
    (u / "precompute").mkdir()
    (u / "precompute" / "notes.txt").write_text("n")
    one_line_error(cli("process", tiny, "-o", u, "--until", "precompute"), "is not a dlrecon artifact")
    assert (u / "precompute" / "notes.txt").read_text() == "n"
    assert not list(u.glob(".dlrecon-tmp-precompute-*"))


def test_2_a_run_folder_inside_its_input_folder_resumes(tmp_path, cli):
    scene = write_tum_folder(tmp_path / "scene", n=4)
    cli("process", scene, "-o", scene / "run", "--until", "ingest", check=0)
    again = cli("process", scene, "-o", scene / "run", "--until", "ingest", check=0)
    assert "ingest: up to date, skipped" in again.stderr
    assert cli("status", scene / "run", check=0).stdout.splitlines()[2].split()[:2] == ["ingest", "done"]
    (scene / "rgb.txt").write_text((scene / "rgb.txt").read_text() + "# a note\n")  # the input itself still counts
    assert "stale (input changed)" in cli("process", scene, "-o", scene / "run", "--until", "ingest", check=0).stderr


def _manifest(run: Path, stage: str) -> dict:
    return json.loads((run / stage / "manifest.json").read_text())


def test_7_a_changed_artifact_is_not_trusted(tmp_path, tiny, cli):
    run = tmp_path / "run"
    cli("process", tiny, "-o", run, "--until", "ingest", check=0)
    f = run / "ingest" / "intrinsics.json"
    good = f.read_bytes()
    os.utime(f)  # a touch alone is no change: the hash decides
    assert cli("status", run, check=0).stdout.splitlines()[2].split()[:2] == ["ingest", "done"]
    bad = good.replace(b"1", b"2", 1) if b"1" in good else good.replace(b"0", b"9", 1)
    assert len(bad) == len(good) and bad != good
    f.write_bytes(bad)  # same size, other content
    st = cli("status", run, check=0).stdout
    assert "stale" in st.splitlines()[2] and "file intrinsics.json changed" in st
    out = cli("process", tiny, "-o", run, "--until", "ingest", check=0)
    assert "re-running" in out.stderr and f.read_bytes() == good

    m = _manifest(run, "ingest")  # a manifest that lists nothing (or not the stage's outputs) is not complete
    m["files"] = {}
    (run / "ingest" / "manifest.json").write_text(json.dumps(m))
    assert "manifest lists no files" in cli("status", run, check=0).stdout
    m["files"] = {"frames.json": {"size": 1, "mtime_ns": 0, "sha256": "0"}}
    (run / "ingest" / "manifest.json").write_text(json.dumps(m))
    assert "manifest lacks the stage's output intrinsics.json" in cli("status", run, check=0).stdout
    cli("process", tiny, "-o", run, "--until", "ingest", check=0)
    assert set(_manifest(run, "ingest")["files"]) >= {"frames.json", "intrinsics.json"}


def test_9_options_of_a_failed_command_do_not_stick(tmp_path, tiny, cli):
    run = tmp_path / "run"
    one_line_error(cli("process", tiny, "-o", run, "--start", "500"), "keeps no frame")
    assert yaml.safe_load((run / "config.yaml").read_text())["ingest"]["start"] == 0
    cli("process", tiny, "-o", run, "--until", "ingest", check=0)
    assert _manifest(run, "ingest")["summary"]["frames"] == 6
    cli("process", tiny, "-o", run, "--until", "ingest", "--stride", "2", check=0)  # a command that succeeded sticks
    assert yaml.safe_load((run / "config.yaml").read_text())["ingest"]["stride"] == 2
    # the options of stages that --until kept from running are not saved either, and the command says so
    out = cli("process", tiny, "-o", run, "--until", "ingest", "--set", "map.densify_every=7", check=0)
    assert "not saved (their stages did not run, --until ingest): map.densify_every" in out.stderr
    assert yaml.safe_load((run / "config.yaml").read_text())["map"]["densify_every"] != 7
    assert "not saved" not in cli("process", tiny, "-o", run, "--until", "ingest", "--stride", "2", check=0).stderr


@pytest.mark.slow
def test_11_touching_the_input_keeps_later_stages_valid(tmp_path, cli):
    video = write_video(tmp_path / "clip.mp4", 4, 64, 48)
    run = tmp_path / "run"
    cli("process", video, "-o", run, "--until", "precompute", check=0)
    ids = {s: _manifest(run, s)["id"] for s in ("ingest", "precompute")}
    os.utime(video, ns=(1, 10**18))
    out = cli("process", video, "-o", run, "--until", "precompute", check=0)
    assert "ingest: stale (input changed)" in out.stderr
    assert "precompute: up to date, skipped" in out.stderr
    assert {s: _manifest(run, s)["id"] for s in ("ingest", "precompute")} == ids


def test_4_non_finite_numbers_are_refused_where_they_are_read(tmp_path, tiny, cli):
    run = tmp_path / "run"
    one_line_error(cli("process", tiny, "-o", run, "--set", "ingest.fov_deg=nan"), "expected a finite number")
    one_line_error(cli("process", tiny, "-o", run, "--intrinsics", "inf,100,80,60"), "expected a finite number")
    assert not run.exists()  # refused before anything was written
    scene = write_tum_folder(tmp_path / "scene", n=3)
    calib = json.loads((scene / "calibration.json").read_text())
    (scene / "calibration.json").write_text(json.dumps(dict(calib, fx=float("nan"))))  # JSON's NaN
    one_line_error(cli("process", scene, "-o", run, "--until", "ingest"), "fx is nan, expected a finite number")
    assert not (run / "ingest").exists()


def test_5_set_values_are_parsed_by_their_fields_type(tmp_path, tiny, cli):
    run = tmp_path / "run"
    one_line_error(cli("process", tiny, "-o", run, "--set", "track.use_depth=yes"), "expected true or false, got 'yes'")
    cli("process", tiny, "-o", run, "--until", "ingest", "--set", "precompute.motion=off",
        "--set", "map.densify_grad=2e-4", "--set", "ingest.fov_deg=9e1", check=0)
    m = _manifest(run, "ingest")
    assert m["config"]["ingest"]["fov_deg"] == 90.0
    assert abs(m["summary"]["intrinsics"]["fx"] - 80.0) < 1e-6  # 160 px wide at 90 degrees: fx = 80


@pytest.mark.slow
def test_8_eval_aligns_by_the_tracks_own_metric_flag(tmp_path, full_run, cli):
    run = tmp_path / "run"
    shutil.copytree(full_run, run)
    assert '"se3"' in (cli("eval", run, check=0) and (run / "eval.json").read_text())  # metric depth: SE(3)
    cli("-q", "run", "track", run, "--set", "track.use_depth=false", check=0)
    assert "metric" in np.load(run / "track" / "poses.npz") and not bool(np.load(run / "track" / "poses.npz")["metric"])
    out = cli("eval", run, check=0)
    assert json.loads((run / "eval.json").read_text())["alignment"] == "sim3", out.stdout


@pytest.mark.slow
def test_10_read_only_run_folder_full_disk_and_binary_config_are_one_line_errors(tmp_path, full_run, cli):
    before = snapshot(full_run)
    for args in (["run", "export", full_run], ["export", full_run], ["report", full_run],
                 ["edit", full_run, "--remove-label", "1"], ["eval", full_run]):
        one_line_error(cli_with_faults(full_run, "EROFS", *args, tmp=tmp_path), "Read-only file system")
    assert snapshot(full_run) == before
    full = cli_with_faults(full_run / ".dlrecon-tmp-export-", "ENOSPC", "export", full_run, ops="files", tmp=tmp_path)
    one_line_error(full, "No space left on device")
    assert snapshot(full_run) == before  # the old export is still there, nothing half-written stays
    (tmp_path / "bin.yaml").write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe\x00")
    one_line_error(cli("run", "track", full_run, "--config", tmp_path / "bin.yaml"), "is not a text (YAML) file")
    assert snapshot(full_run) == before


def _video_of(path: Path, frames: list) -> Path:
    import cv2
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 15.0, (w, h))
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


@pytest.mark.slow
@pytest.mark.parametrize("kind, fragment", [
    ("black", "the frames have no texture to track"),
    ("static", "the camera does not move"),
    ("one_frame", "too few frames (1;"),
])
def test_3_degenerate_input_stops_at_track_with_the_reason(tmp_path, cli, kind, fragment):
    from conftest import textured_frame
    frames = {"black": [np.zeros((120, 160, 3), np.uint8)] * 8,
              "static": [textured_frame(3, 160, 120)] * 8,
              "one_frame": [textured_frame(3, 160, 120)]}[kind]
    video = _video_of(tmp_path / f"{kind}.mp4", frames)
    run = tmp_path / "run"
    one_line_error(cli("-q", "process", video, "-o", run), fragment)
    assert _manifest(run, "precompute")["status"] == "complete"
    assert not (run / "track").exists() and not (run / "map").exists() and not (run / "export").exists()
    assert not list(run.glob(".dlrecon-tmp-*"))


@pytest.mark.slow
def test_6_invalid_depth_is_no_measurement_and_all_zero_depth_is_no_depth(tmp_path, cli):
    import cv2
    # NaN, inf and negative depth (a float TIFF) reach the run as 0 = no measurement
    scene = write_tum_folder(tmp_path / "nan", n=3)
    lines = (scene / "depth.txt").read_text().splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        stamp, rel = line.split()
        d = cv2.imread(str(scene / rel), cv2.IMREAD_UNCHANGED).astype(np.float32) / 5000
        d[0, :4] = [np.nan, np.inf, -np.inf, -1.0]
        cv2.imwrite(str(scene / rel.replace(".png", ".tiff")), d)
        out.append(f"{stamp} {rel.replace('.png', '.tiff')}")
    (scene / "depth.txt").write_text("\n".join(out) + "\n")
    (scene / "calibration.json").write_text(json.dumps(dict(json.loads((scene / "calibration.json").read_text()),
                                                            depth_factor=1)))
    cli("process", scene, "-o", tmp_path / "run_nan", "--until", "ingest", check=0)
    d = np.load(tmp_path / "run_nan" / "ingest" / "depth" / "000000.npy")
    assert np.isfinite(d).all() and (d[0, :4] == 0).all() and d[0, 4] > 0 and d[1, 1] > 0

    # all-zero depth: treated as absent with a warning; the track is not metric; the chain completes
    scene = write_tum_folder(tmp_path / "zero", n=6)
    for p in (scene / "depth").glob("*.png"):
        cv2.imwrite(str(p), np.zeros((48, 64), np.uint16))
    run = tmp_path / "run_zero"
    res = cli("-q", "process", scene, "-o", run, *FAST, check=0, timeout=600)
    assert "depth is treated as absent" in res.stderr and "Traceback" not in res.stderr
    assert _manifest(run, "precompute")["summary"]["depth"] == "none"
    assert _manifest(run, "track")["summary"]["metric"] is False
    assert not bool(np.load(run / "track" / "poses.npz")["metric"])
    assert _manifest(run, "export")["status"] == "complete"


def _artifacts(run: Path) -> dict:
    """stage/file -> sha256 of every file the stages' manifests list, checked against the files themselves
    (but export/report.html: it records each stage's wall time and date)."""
    out = {}
    for m in sorted(run.glob("*/manifest.json")):
        for name, info in json.loads(m.read_text())["files"].items():
            if f"{m.parent.name}/{name}" == "export/report.html":
                continue
            sha = hashlib.sha256((m.parent / name).read_bytes()).hexdigest()
            assert sha == info["sha256"], f"{m.parent.name}/{name} differs from its manifest"
            out[f"{m.parent.name}/{name}"] = sha
    return out


def _kill_when(proc: subprocess.Popen, run: Path, stage: str, files: int, timeout: float = 600) -> bool:
    """SIGKILL proc's process group once stage's temporary folder holds `files` files (or, for a stage too quick
    to catch, once it is complete); False if proc ended first."""
    def written(folder: Path) -> int:  # the stage may rename its folder into place while this counts
        try:
            return sum(1 for p in folder.rglob("*") if p.is_file())
        except FileNotFoundError:
            return 0

    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        tmps = list(run.glob(f".dlrecon-tmp-{stage}-*")) if run.exists() else []
        if (tmps and written(tmps[0]) >= files) or (run / stage / "manifest.json").exists():
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            return True
        time.sleep(0.005)
    proc.wait()
    return False


@pytest.mark.slow
def test_chaos_kill_9_at_random_points_then_resume_matches_an_uninterrupted_run(tmp_path, full_run):
    """kill -9 inside four of the six stages (seeded: which stages, after how many written files), resuming
    each time; the finished run's artifacts are byte-identical to an uninterrupted run's."""
    rng = random.Random(19)
    scene, run = full_run.parent / "scene", tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "pipelines.cli", "-q", "process", str(scene), "-o", str(run), *FAST]
    stages = ["ingest", "precompute", "track", "map", "refine", "export"]
    points = sorted(rng.sample(range(len(stages)), 4))
    kills = []
    for i in points:
        n = rng.randint(0, 4)
        proc = subprocess.Popen(cmd, env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)  # its own group: the precompute workers die with it
        if _kill_when(proc, run, stages[i], n):
            kills.append((stages[i], n))
    assert len(kills) >= 2, f"the runs ended before they could be killed: {kills}"
    done = run_cli("-q", "process", scene, "-o", run, *FAST, timeout=600)
    assert done.returncode == 0, done.stderr
    assert _artifacts(run) == _artifacts(full_run), kills
    assert not list(run.glob(".dlrecon-tmp-*")) and not list(run.glob(".dlrecon-old-*"))
    assert json.loads((run / "run.json").read_text())["scratch"] == []


def test_6_sparse_holes_are_no_measurement_in_the_depth_prior():
    """1 of 9 depth pixels missing on a grid: the provider keeps them as 0 (no fill, no average) and the BA's
    per-cell inverse depth is the mean over valid pixels only, so the prior is exactly the hole-free one.
    (The issue's 4.85 -> 92 cm came from the track stage's instability at 160x120, docs/RELIABILITY.md.)"""
    from dlrecon.depth.providers import usable_depth
    from dlrecon.tracking.grid import Grid
    yy, xx = np.mgrid[0:48, 0:64]
    depth = (1.0 + 0.01 * xx + 0.02 * yy).astype(np.float32)
    holes = depth.copy()
    holes[1::3, 1::3] = 0.0
    holes[0, 0] = np.nan
    got = usable_depth(holes)
    assert got is not None and (got[1::3, 1::3] == 0).all() and got[0, 0] == 0 and np.isfinite(got).all()
    grid = Grid(64, 48, 8)
    valid = got > 0
    inv, frac = grid.pool_valid(np.where(valid, 1.0 / np.where(valid, got, 1.0), 0.0), valid)
    full, _ = grid.pool_valid(1.0 / depth, np.ones_like(valid))
    assert frac.min() > 0.8
    np.testing.assert_allclose(inv, full, rtol=2e-3)  # the cell means differ only by which pixels are averaged
    assert usable_depth(np.zeros((48, 64), np.float32)) is None


def test_a_closed_output_pipe_ends_quietly(tmp_path):
    """`dlrecon status RUN | head -0`: the reader is gone before the first line; no traceback."""
    scene = write_tum_folder(tmp_path / "scene", n=4, with_depth=False)
    assert run_cli("process", scene, "-o", tmp_path / "run", "--until", "ingest").returncode == 0
    proc = subprocess.Popen([sys.executable, "-m", "pipelines.cli", "status", str(tmp_path / "run")], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.stdout.close()  # before the child has imported anything, let alone printed
    err = proc.stderr.read()
    assert proc.wait(timeout=120) == 141 and "Traceback" not in err, err

"""Issue 19: a hostile user's inputs and faults, each through the CLI (exit code, one-line message, disk).

docs/RELIABILITY.md lists every case here with what it gets."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from conftest import write_video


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

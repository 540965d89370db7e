"""The run folder: stages, manifests, resume, staleness and the write lock.

`RUN/STAGE/manifest.json` says what made a stage's artifact: the dlrecon version,
the config section(s) it used and their hash, the ids of its input manifests (or
the fingerprint of the source video/folder for ingest), every file with size and
checksum, wall time, peak memory and status. A stage writes into
`RUN/.dlrecon-tmp-STAGE-PID/` and is renamed into place only when complete, so a killed
run never leaves an artifact that a resume would trust.

Only what this program made is ever removed: a folder that is not empty and has no
`run.json` is refused (unless `--force-into`), temporary folders carry the
`.dlrecon-` prefix and are recorded in `run.json` before they are created, and a
stage folder is replaced only when it holds a dlrecon manifest of that stage.
"""

from __future__ import annotations

import contextlib
import copy
import datetime as dt
import errno
import fcntl
import fnmatch
import hashlib
import json
import logging
import os
import re
import resource
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Optional

from dlrecon import __version__
from dlrecon.config import Config, load_yaml
from dlrecon.errors import DlreconError
from dlrecon.io.artifacts import EDITS, MANIFEST, RUN_CONFIG, RUN_EVAL, RUN_EVAL_PLOT, RUN_JSON, RUN_REPORT, Artifact

log = logging.getLogger("dlrecon")

SCRATCH_PREFIX = ".dlrecon-"   # every temporary entry this program makes in a run folder starts with this
# what else dlrecon writes at the top of a run folder (besides one folder per stage)
RUN_ENTRIES = (RUN_JSON, RUN_CONFIG, RUN_REPORT, RUN_EVAL, RUN_EVAL_PLOT, EDITS)
_SCRATCH_RE = re.compile(r"^\.dlrecon-(tmp|old)-[A-Za-z0-9_]+-\d+$")


@dataclass
class StageContext:
    """What a stage's run function gets: where to write, what to read, the config."""

    run_dir: Path
    out: Path                      # temporary folder to write into; renamed into RUN/<stage> when complete
    config: Config
    inputs: dict[str, Path]        # stage name -> its artifact folder
    source: Optional[Path] = None  # the input video/folder (ingest only)
    optional: tuple[str, ...] = ()  # stages this one may read when their artifact is complete (feedback)
    used_optional: dict[str, Optional[str]] = field(default_factory=dict)  # what it read: stage -> manifest id

    def read(self, cls: type[Artifact]) -> Artifact:
        """The input artifact of class `cls` (a declared input of the stage)."""
        if cls.STAGE not in self.inputs:
            raise DlreconError(f"stage reads {cls.STAGE}, which is not one of its inputs")
        return cls(self.inputs[cls.STAGE])

    def read_optional(self, cls: type[Artifact]) -> Optional[Artifact]:
        """The optional input `cls` when its artifact is complete, else None; the runner records in this stage's
        manifest which artifact (manifest id) was read."""
        if cls.STAGE not in self.optional:
            raise DlreconError(f"stage reads {cls.STAGE}, which is not one of its optional inputs")
        art = cls.in_run(self.run_dir)
        m = art.manifest()
        if m is None or m.get("status") != "complete":
            return None
        self.used_optional[cls.STAGE] = m.get("id")
        return art


@dataclass(frozen=True)
class Stage:
    name: str
    inputs: tuple[str, ...]            # earlier stages whose folders this one reads
    sections: tuple[str, ...]          # config sections its result depends on
    run: Callable[[StageContext], Optional[dict]]  # returns a summary stored in the manifest
    summary: str = ""
    outputs: tuple[str, ...] = ()      # glob patterns (relative to its folder) that a complete artifact always has
    # stages read when present, whose manifest id is recorded but not checked for staleness: the feedback loop
    # (track reads the map's P_post, then the map is made again from the new track: the map track read is
    # by design never the current one)
    optional: tuple[str, ...] = ()


def declare(writes: type[Artifact], reads: tuple[type[Artifact], ...], sections: tuple[str, ...],
            run: Callable[[StageContext], Optional[dict]], summary: str = "",
            optional: tuple[type[Artifact], ...] = ()) -> Stage:
    """A stage from the artifacts it reads and writes: its name, inputs and required outputs follow from them."""
    return Stage(writes.STAGE, tuple(r.STAGE for r in reads), sections, run, summary, writes.OUTPUTS,
                 tuple(o.STAGE for o in optional))


@dataclass
class StageState:
    name: str
    state: str                 # done | stale | missing
    reason: str = ""
    manifest: Optional[dict] = None


def file_checksum(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def list_files(folder: Path) -> dict[str, dict]:
    """Every file under folder (but the manifest) with size, mtime (ns) and sha256."""
    files = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.name != MANIFEST:
            st = p.stat()
            files[p.relative_to(folder).as_posix()] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns,
                                                       "sha256": file_checksum(p)}
    return files


def file_problem(folder: Path, files: dict, outputs: tuple[str, ...] = ()) -> str:
    """Why the files a manifest lists are not what is on disk ('' when they are).

    Size and mtime are compared first; when either differs from the manifest (or the manifest has no mtime),
    the file's sha256 decides, so a same-size edit is caught and a mere touch is not a change."""
    if not isinstance(files, dict) or not files:
        return "manifest lists no files"
    for pattern in outputs:
        if not any(fnmatch.fnmatchcase(name, pattern) for name in files):
            return f"manifest lacks the stage's output {pattern}"
    for name, info in files.items():
        p = folder / name
        try:
            st = p.stat()
        except OSError:
            return f"file {name} missing"
        if not p.is_file() or not isinstance(info, dict) or st.st_size != info.get("size"):
            return f"file {name} changed"
        if st.st_mtime_ns != info.get("mtime_ns") and file_checksum(p) != info.get("sha256"):
            return f"file {name} changed"
    return ""


def content_id(stage: str, config_hash: str, files: dict) -> str:
    """A manifest's id from what the artifact is: equal stage, config and file contents give an equal id.

    The inputs are left out on purpose: what later stages read is the files, so an input that changed
    (a touched video) but gave byte-identical files keeps every later stage valid."""
    blob = json.dumps({"stage": stage, "config_hash": config_hash,
                       "files": {name: info["sha256"] for name, info in files.items()}}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def source_fingerprint(path: Path, exclude: Optional[Path] = None) -> dict:
    """Identify the input without reading it whole: path, and size and mtime of every file.

    `exclude` (the run folder, when it lies inside the input folder) and everything under it is left out."""
    path = Path(path).resolve()
    if path.is_file():
        st = path.stat()
        return {"path": str(path), "size": st.st_size, "mtime": st.st_mtime_ns}
    skip = Path(exclude).resolve() if exclude is not None else None
    h = hashlib.sha256()
    entries = []
    for root, dirs, names in os.walk(path):
        rootp = Path(root)
        dirs[:] = sorted(d for d in dirs if skip is None or (rootp / d).resolve() != skip)
        for n in names:
            p = rootp / n
            if skip is not None and p.resolve() == skip:
                continue
            entries.append(p)
    for p in sorted(entries, key=lambda q: q.relative_to(path).as_posix()):
        try:
            st = p.stat()
        except OSError:
            continue  # a dangling link
        h.update(f"{p.relative_to(path).as_posix()}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return {"path": str(path), "tree": h.hexdigest()[:16]}


class PeakMemory:
    """Samples this process's resident memory in a thread; children's peak from getrusage."""

    def __init__(self, interval: float = 0.02):
        self.interval = interval
        self.peak = 0
        self._stop = threading.Event()
        self._page = os.sysconf("SC_PAGE_SIZE")

    def _rss(self) -> int:
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * self._page
        except OSError:
            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

    def _loop(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, self._rss())
            self._stop.wait(self.interval)

    def __enter__(self) -> "PeakMemory":
        self.peak = self._rss()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._rss())
        self.children_peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024


class RunFolder:
    """One run folder: a config, a source and one artifact folder per stage."""

    def __init__(self, path: Path, stages: list[Stage]):
        self.path = Path(path)
        self.stages = stages
        self.by_name = {s.name: s for s in stages}

    # ----- creation, config, lock
    def create(self, force_into: bool = False) -> None:
        """Make (or reuse) the run folder. A folder that is not empty and not a dlrecon run is refused."""
        if self.path.exists() and not self.path.is_dir():
            raise DlreconError(f"output folder {self.path} is a file")
        if self.path.is_dir() and not (self.path / RUN_JSON).exists():
            try:
                entries = sorted(p.name for p in self.path.iterdir())
            except OSError as exc:
                raise DlreconError(f"cannot read output folder {self.path}: {exc.strerror or exc}") from None
            if entries and not force_into:
                raise DlreconError(f"output folder {self.path} is not empty and is not a dlrecon run (no {RUN_JSON}): "
                                   f"choose a new or empty folder, or pass --force-into to add a run to it")
            clash = [n for n in entries if n in self.by_name or n in RUN_ENTRIES]
            if clash:
                raise DlreconError(f"output folder {self.path} already holds '{clash[0]}', which dlrecon "
                                   f"would write: move it away or choose another folder")
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            probe = self.path / f"{SCRATCH_PREFIX}write-test-{os.getpid()}"
            fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            os.close(fd)
            probe.unlink()
        except OSError as exc:
            raise DlreconError(f"cannot write output folder {self.path}: {exc.strerror or exc}") from None

    def require(self) -> None:
        if not self.path.is_dir():
            raise DlreconError(f"run folder not found: {self.path}")
        if not (self.path / RUN_JSON).exists():
            raise DlreconError(f"{self.path} is not a dlrecon run folder (no run.json)")

    def load_config(self, config_file: Optional[Path] = None) -> Config:
        """Defaults, then the run's saved config, then a user config file."""
        config = Config()
        saved = self.path / RUN_CONFIG
        if saved.exists():
            load_yaml(saved, config)
        if config_file is not None:
            load_yaml(config_file, config)
        return config

    def save_config(self, config: Config, sections: Optional[tuple[str, ...]] = None) -> None:
        """Write the run's config.yaml; with `sections`, only those sections change (the rest stay as saved).

        The runner saves a stage's sections once that stage has succeeded, so the options of a failed
        command are not carried over to the next one."""
        if sections is not None:
            saved = self.load_config()
            for name in sections:
                setattr(saved, name, copy.deepcopy(getattr(config, name)))
            config = saved
        tmp = self.path / f"{SCRATCH_PREFIX}{RUN_CONFIG}.tmp"
        config.save(tmp)
        tmp.replace(self.path / RUN_CONFIG)

    def _info(self) -> dict:
        f = self.path / RUN_JSON
        if not f.exists():
            return {}
        try:
            info = json.loads(f.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError, OSError):
            raise DlreconError(f"{f} is damaged (not JSON): restore it or start a new run folder") from None
        return info if isinstance(info, dict) else {}

    def _write_info(self, info: dict) -> None:
        tmp = self.path / f"{SCRATCH_PREFIX}run.json.tmp"
        tmp.write_text(json.dumps(info, indent=1))
        tmp.replace(self.path / RUN_JSON)

    def source(self) -> Optional[Path]:
        info = self._info()
        return Path(info["source"]) if "source" in info else None

    def set_source(self, source: Path) -> None:
        info = self._info()
        info.update({"source": str(Path(source).resolve()), "dlrecon_version": __version__})
        info.setdefault("scratch", [])
        self._write_info(info)

    def _scratch(self, name: str, add: bool) -> None:
        """Record (or forget) a temporary entry in run.json: cleanup removes only recorded, prefixed entries."""
        info = self._info()
        names = [n for n in info.get("scratch", []) if n != name]
        info["scratch"] = names + [name] if add else names
        self._write_info(info)

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the run folder's write lock; a second writer fails at once with a clear message."""
        lock_path = self.path / f"{SCRATCH_PREFIX}lock"
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise DlreconError(f"cannot write run folder {self.path}: {exc.strerror or exc}") from None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                if exc.errno not in (errno.EAGAIN, errno.EACCES):
                    raise
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
                raise DlreconError(f"run folder {self.path} is in use by another dlrecon process (pid {holder})") from None
            os.ftruncate(fd, 0)
            os.pwrite(fd, str(os.getpid()).encode(), 0)
            self._clean_leftovers()
            yield
        finally:
            os.close(fd)

    def _clean_leftovers(self) -> None:
        """Remove temporary folders of killed runs (we hold the lock, so they are dead).

        Only entries that run.json records and that carry this program's prefix are touched."""
        info = self._info()
        recorded = info.get("scratch", [])
        if not recorded:
            return
        for name in recorded:
            p = self.path / name
            if _SCRATCH_RE.match(name) and p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
        info["scratch"] = [n for n in recorded if (self.path / n).exists()]
        self._write_info(info)

    # ----- manifests and state
    def manifest(self, name: str) -> Optional[dict]:
        f = self.path / name / MANIFEST
        if not f.exists():
            return None
        try:
            m = json.loads(f.read_text())
        except (ValueError, OSError):  # not JSON, not UTF-8, unreadable: not a manifest to trust
            return None
        return m if isinstance(m, dict) else None

    def expected_inputs(self, stage: Stage) -> dict:
        """What the stage's manifest must record about its inputs to be current."""
        if not stage.inputs:
            source = self.source()
            return {"source": source_fingerprint(source, exclude=self.path) if source is not None and source.exists()
                    else None}
        return {name: (self.manifest(name) or {}).get("id") for name in stage.inputs}

    def states(self, config: Config) -> list[StageState]:
        """done / stale / missing for every stage, in order (a stage on a stale input is stale)."""
        out: dict[str, StageState] = {}
        for stage in self.stages:
            m = self.manifest(stage.name)
            if m is None or m.get("status") != "complete":
                out[stage.name] = StageState(stage.name, "missing", "not run", None)
                continue
            reason = file_problem(self.path / stage.name, m.get("files"), stage.outputs)
            if not reason and m.get("config_hash") != self.config_hash(stage, config):
                reason = "config changed"
            if not reason:
                for name in stage.inputs:
                    if out[name].state != "done":
                        reason = f"input {name} is {out[name].state}"
                        break
            if not reason and m.get("inputs") != self.expected_inputs(stage):
                reason = "input changed"
            out[stage.name] = StageState(stage.name, "stale" if reason else "done", reason, m)
        return [out[s.name] for s in self.stages]

    def state(self, name: str, config: Config) -> StageState:
        return next(s for s in self.states(config) if s.name == name)

    @staticmethod
    def config_hash(stage: Stage, config: Config) -> str:
        return hashlib.sha256("".join(config.section_hash(s) for s in stage.sections).encode()).hexdigest()[:16]

    # ----- running
    def _check_replaceable(self, stage: Stage) -> None:
        """RUN/<stage> may be replaced only when it is this program's artifact of that stage."""
        final = self.path / stage.name
        if not final.exists() and not final.is_symlink():
            return
        prev = self.manifest(stage.name) if final.is_dir() and not final.is_symlink() else None
        if prev is None or prev.get("stage") != stage.name:
            raise DlreconError(f"{final} is not a dlrecon artifact of stage {stage.name} (no manifest): "
                               f"move it away, then run again")

    def run_stage(self, stage: Stage, config: Config) -> dict:
        """Run one stage into a temporary folder, write its manifest, rename it into place."""
        for name in stage.inputs:
            st = self.state(name, config)
            if st.state != "done":
                raise DlreconError(f"stage {stage.name} needs stage {name}, which is {st.state} ({st.reason}): "
                                   f"run 'dlrecon run {name} {self.path}' or 'dlrecon process' first")
        source = self.source()
        if not stage.inputs and (source is None or not source.exists()):
            raise DlreconError(f"the input of run {self.path} is gone: {source}")
        self._check_replaceable(stage)
        tmp = self.path / f"{SCRATCH_PREFIX}tmp-{stage.name}-{os.getpid()}"
        self._scratch(tmp.name, True)
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        ctx = StageContext(self.path, tmp, config, {n: self.path / n for n in stage.inputs}, source, stage.optional)
        start = time.perf_counter()
        try:
            with PeakMemory() as mem:
                summary = stage.run(ctx) or {}
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            self._scratch(tmp.name, False)
            raise
        wall = time.perf_counter() - start
        files = list_files(tmp)
        problem = file_problem(tmp, files, stage.outputs)
        if problem:
            shutil.rmtree(tmp, ignore_errors=True)
            self._scratch(tmp.name, False)
            raise DlreconError(f"stage {stage.name} wrote an incomplete artifact ({problem})")
        manifest = {
            "stage": stage.name,
            "dlrecon_version": __version__,
            "config": {s: config.to_dict()[s] for s in stage.sections},
            "config_hash": self.config_hash(stage, config),
            "inputs": self.expected_inputs(stage),
            "optional_inputs": {name: ctx.used_optional.get(name) for name in stage.optional},
            "files": files,
            "summary": summary,
            "wall_time_s": round(wall, 3),
            "peak_rss_mb": round(mem.peak / 2**20, 1),
            "children_peak_rss_mb": round(mem.children_peak / 2**20, 1),
            "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "status": "complete",
        }
        manifest["id"] = content_id(stage.name, manifest["config_hash"], manifest["files"])
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1))
        final = self.path / stage.name
        old = self.path / f"{SCRATCH_PREFIX}old-{stage.name}-{os.getpid()}"
        if final.exists():
            self._check_replaceable(stage)
            self._scratch(old.name, True)
            final.rename(old)
        tmp.rename(final)
        self._scratch(tmp.name, False)
        if old.exists():
            shutil.rmtree(old, ignore_errors=True)
            self._scratch(old.name, False)
        log.info("%s: done in %.1f s (peak %.0f MB)", stage.name, wall, manifest["peak_rss_mb"])
        return manifest


def folder_size(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


@dataclass
class StatusRow:
    stage: str
    state: str
    reason: str
    wall_time_s: Optional[float] = None
    size_bytes: Optional[int] = None
    extra: dict = field(default_factory=dict)


def status_table(folder: RunFolder, config: Config) -> list[StatusRow]:
    rows = []
    for st in folder.states(config):
        m = st.manifest or {}
        size = folder_size(folder.path / st.name) if (folder.path / st.name).is_dir() else None
        rows.append(StatusRow(st.name, st.state, st.reason, m.get("wall_time_s"), size,
                              feedback_note(folder, m) if m else {}))
    return rows


def feedback_note(folder: RunFolder, manifest: dict) -> dict:
    """Which artifacts of the optional inputs (the feedback loop) a stage read: stage -> a note such as
    'read map 3f2a... (since made again)'. Empty when it read none."""
    notes = {}
    for name, mid in (manifest.get("optional_inputs") or {}).items():
        if mid is None:
            continue
        now = (folder.manifest(name) or {}).get("id")
        notes[name] = f"read {name} {mid}" + ("" if now == mid else " (since made again)" if now else " (now gone)")
    return notes

"""`dlrecon batch`: many inputs, one run folder each (OUT/<name>), on a local process pool or a Ray cluster.

Each input runs through `dlrecon process` itself (pipelines.cli), in a fresh worker process, so its run folder
is what that command writes: the runner's lock, atomic stage writes and resume are the ones a retry meets.
A failing input is recorded with its one-line error; the others go on. The batch writes OUT/batch.json and
OUT/batch.html; while it runs, its notes (a probe file, one line per task attempt) lie in OUT/.batch/ID/,
never in a run folder.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import html
import io
import json
import logging
import os
import shutil
import socket
import tarfile
import tempfile
import time
import uuid
from pathlib import Path
from typing import Optional

from dlrecon.cluster import LocalEngine, RayEngine, Resources
from dlrecon.errors import DlreconError
from dlrecon.io.artifacts import ARTIFACTS, MANIFEST, RUN_JSON, RUN_REPORT, IngestArtifact, TrackArtifact
from dlrecon.io.sources import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS
from pipelines.runner import SCRATCH_PREFIX

log = logging.getLogger("dlrecon")

LIST_EXTENSIONS = {".txt", ".lst", ".list"}
STAGE_NAMES = tuple(ARTIFACTS)  # read from manifests only
BATCH_JSON, BATCH_HTML = "batch.json", "batch.html"  # OUT/: one row per input
BATCH_DIR = ".batch"


# ----- inputs
def _is_source_folder(path: Path) -> bool:
    """A folder that is one input: a TUM-layout folder or a folder of images."""
    if (path / "rgb.txt").exists():
        return True
    return any(p.suffix.lower() in IMAGE_EXTENSIONS for p in path.iterdir() if p.is_file())


def collect_inputs(items: list[Path]) -> list[Path]:
    """Expand the command line's inputs, in order, without duplicates: a video file or a source folder is one
    input; a text file (.txt/.lst) lists inputs one per line ('#' comments; relative to the list's folder);
    any other folder stands for the videos and source folders inside it (one level). A path that does not
    exist stays an input (it fails alone)."""
    out: list[Path] = []

    def add(p: Path, where: str) -> None:
        if not p.exists():  # kept: it fails as one input ("input not found"), the others go on
            log.warning("input not found: %s%s", p, where)
        elif p.is_file() and p.suffix.lower() in LIST_EXTENSIONS:
            for n, line in enumerate(p.read_text().splitlines(), 1):
                line = line.split("#", 1)[0].strip()
                if line:
                    q = Path(line).expanduser()
                    add(q if q.is_absolute() else p.parent / q, f" (listed in {p}, line {n})")
            return
        elif p.is_dir() and not _is_source_folder(p):
            kids = sorted(k for k in p.iterdir() if not k.name.startswith(".") and
                          ((k.is_file() and k.suffix.lower() in VIDEO_EXTENSIONS) or
                           (k.is_dir() and _is_source_folder(k))))
            for k in kids:
                add(k, where)
            if kids:
                return  # else it stays an input and fails alone ("holds no images")
        r = p.resolve()
        if r not in seen:
            seen.add(r)
            out.append(r)

    seen: set[Path] = set()
    for item in items:
        add(Path(item), "")
    if not out:
        raise DlreconError("no inputs")
    return out


def run_names(inputs: list[Path]) -> list[str]:
    """One folder name per input: the file's stem or the folder's name; repeats get -2, -3, ..."""
    names, used = [], set()
    for p in inputs:
        base = (p.name if p.is_dir() else p.stem) or "run"
        name, k = base, 2
        while name in used:
            name, k = f"{base}-{k}", k + 1
        used.add(name)
        names.append(name)
    return names


# ----- one input, in a worker process
def _manifest_ids(run: Path) -> dict:
    """Per stage, what changes when the stage runs again: its manifest's id, creation time and file time
    (an id alone may be a content hash, equal after a re-run that gave the same files)."""
    ids = {}
    for name in STAGE_NAMES:
        f = run / name / MANIFEST
        try:
            m = json.loads(f.read_text())
            ids[name] = (m.get("id"), m.get("created"), f.stat().st_mtime_ns)
        except (OSError, ValueError, AttributeError):
            ids[name] = None
    return ids


def _facts(run: Path) -> dict:
    """Frames, ATE (when the input had ground truth) and the report of a finished run folder."""
    out: dict = {}
    try:
        out["frames"] = IngestArtifact.in_run(run).manifest()["summary"]["frames"]
    except (OSError, ValueError, KeyError, TypeError):
        pass
    if TrackArtifact.in_run(run).poses_file.is_file():
        try:
            from dlrecon.eval.report import evaluate_run

            result = evaluate_run(run, renders={})  # trajectory only; dlrecon eval adds the image metrics
            if "ate_rmse_m" in result:
                out["ate_rmse_m"] = result["ate_rmse_m"]
                out["alignment"] = result["alignment"]
        except Exception as exc:  # noqa: BLE001 - a metric must not fail a finished run
            log.warning("%s: no ATE (%s)", run.name, exc)
    if (run / RUN_REPORT).is_file():
        out["report"] = RUN_REPORT
    return out


def _pack(folder: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=1) as tar:
        for p in sorted(folder.iterdir()):
            if p.name not in (".lock", f"{SCRATCH_PREFIX}lock"):  # the lock file is the node's own
                tar.add(p, arcname=p.name)
    return buf.getvalue()


def _unpack(data: bytes, folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
        tar.extractall(folder, filter="data")


def process_input(job: dict) -> dict:
    """Run `dlrecon process` on one input (a worker process's whole life). Returns status done / skipped /
    failed, the error line, seconds and the run's facts; with job["copy_back"], also the run folder packed."""
    import pipelines.cli as cli
    from dlrecon.progress import set_quiet

    logging.basicConfig(level=logging.WARNING, format=f"dlrecon [{job['name']}]: %(message)s")
    set_quiet(True)
    start = time.perf_counter()
    res = {"name": job["name"], "host": socket.gethostname(), "pid": os.getpid()}
    run = Path(job["run"])
    local = None
    probe = Path(job["probe"])
    if job["copy_back"]:  # the run folder lives on this node for the job's duration and travels back packed
        local = Path(tempfile.mkdtemp(prefix="dlrecon-batch-"))
        run = local / job["name"]
        if job.get("bundle"):
            _unpack(job["bundle"], run)
    elif not probe.exists():
        res.update(status="failed", seconds=0.0,
                   error=f"the batch's output folder {probe.parents[2]} is not visible on node {res['host']}: put "
                         f"it on a filesystem every node mounts at the same path, or pass --copy-back")
        return res
    else:
        with open(probe.parent / f"attempts-{job['name']}.log", "a") as f:  # a retried task leaves two lines
            f.write(f"{res['host']} {os.getpid()} {dt.datetime.now(dt.timezone.utc).isoformat()}\n")
    config_file = None
    try:
        argv = ["process", job["input"], "-o", str(run), "-q", *job["argv"]]
        if job.get("config_text") is not None:
            config_file = Path(tempfile.mkstemp(suffix=".yaml", prefix="dlrecon-batch-")[1])
            config_file.write_text(job["config_text"])
            argv += ["--config", str(config_file)]
        args = cli.build_parser().parse_args(argv)
        before = _manifest_ids(run)
        if job.get("frame_tasks"):
            from dlrecon.cluster import ray_frame_executor
            from dlrecon.semantics.batch import frame_executor

            executor = ray_frame_executor()
            with frame_executor(executor):
                cli.COMMANDS["process"](args)
            res["frame_tasks"] = executor.tasks
        else:
            cli.COMMANDS["process"](args)
        after = _manifest_ids(run)
        res["status"] = "skipped" if before == after and all(after.values()) else "done"
        res.update(_facts(run))
    except DlreconError as exc:
        res.update(status="failed", error=str(exc))
    except Exception as exc:  # noqa: BLE001 - one input's bug must not end the batch: one line, like the CLI
        text = str(exc).strip().splitlines()
        res.update(status="failed", error=f"{type(exc).__name__}: {text[0] if text else ''}")
    finally:
        if config_file is not None:
            config_file.unlink(missing_ok=True)
    res["seconds"] = round(time.perf_counter() - start, 2)
    if local is not None:
        if run.is_dir():
            res["bundle"] = _pack(run)
        shutil.rmtree(local, ignore_errors=True)
    return res


# ----- the batch
def _ingest_overrides(args: argparse.Namespace) -> list[str]:
    """--long-side etc. as config overrides, as `dlrecon process` applies them."""
    out = []
    for opt in ("intrinsics", "long_side", "stride", "start", "end", "max_frames"):
        value = getattr(args, opt, None)
        if value is not None:
            out.append(f"ingest.{opt}=[{value}]" if opt == "intrinsics" else f"ingest.{opt}={value}")
    return out


def is_complete(run: Path, source: Path, args: argparse.Namespace) -> bool:
    """Whether `dlrecon process` would find every stage (up to --until) of this run folder up to date for this
    input and config: then the batch skips it without starting a worker."""
    from dlrecon.config import apply_overrides
    from pipelines.runner import RunFolder
    from pipelines.stages import STAGES

    if args.force or args.feedback or not (run / RUN_JSON).is_file():
        return False
    folder = RunFolder(run, STAGES)
    try:
        if folder.source() != source:
            return False
        config = folder.load_config(args.config)
        apply_overrides(config, _ingest_overrides(args) + list(args.overrides))
        states = folder.states(config)
    except (DlreconError, OSError, ValueError, KeyError):
        return False  # whatever it is, the worker's `dlrecon process` meets it and says so
    names = [s.name for s in states]
    upto = names.index(args.until) + 1 if args.until in names else len(names)
    return all(s.state == "done" for s in states[:upto])


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def _attempts(notes: Path, name: str) -> Optional[int]:
    f = notes / f"attempts-{name}.log"
    return len(f.read_text().splitlines()) if f.is_file() else None


def write_html(summary: dict, path: Path) -> None:
    rows = []
    for r in summary["inputs"]:
        ate = f"{100 * r['ate_rmse_m']:.2f} cm ({r.get('alignment', '')})" if r.get("ate_rmse_m") is not None else "-"
        link = (f'<a href="{html.escape(r["name"])}/{html.escape(r["report"])}">report</a>' if r.get("report") else "-")
        secs = f"{r['seconds']:.1f}" if r.get("seconds") is not None else "-"
        rows.append(f"<tr class=\"{html.escape(r['status'])}\"><td>{html.escape(r['name'])}</td>"
                    f"<td>{html.escape(r['status'])}</td><td class=\"n\">{secs}</td>"
                    f"<td class=\"n\">{r.get('frames', '-')}</td><td class=\"n\">{ate}</td><td>{link}</td>"
                    f"<td class=\"n\">{r.get('attempts') or '-'}</td>"
                    f"<td>{html.escape(r['input'])}</td><td>{html.escape(r.get('error') or '')}</td></tr>")
    counts = ", ".join(f"{v} {k}" for k, v in summary["counts"].items() if v)
    page = ("<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>dlrecon batch</title><style>"
            "body{font-family:sans-serif;margin:1.5em}table{border-collapse:collapse}td,th{border:1px solid #ccc;"
            "padding:3px 8px;text-align:left}td.n{text-align:right}tr.failed td{background:#fdd}"
            "tr.skipped td{color:#666}</style></head><body><h1>dlrecon batch</h1>"
            f"<p>{len(summary['inputs'])} inputs: {html.escape(counts)}; engine {html.escape(summary['engine'])}, "
            f"{summary['workers']} at once, {summary['wall_s']:.1f} s, finished {html.escape(summary['finished'])}</p>"
            "<table><tr><th>run</th><th>status</th><th>seconds</th><th>frames</th><th>ATE RMSE</th><th>report</th>"
            "<th>attempts</th><th>input</th><th>error</th></tr>" + "".join(rows) + "</table></body></html>")
    _write_atomic(path, page)


def _forwarded(args: argparse.Namespace) -> list[str]:
    """The `dlrecon process` options of the batch command, as process's arguments (minus --config)."""
    argv: list[str] = []
    for opt in ("intrinsics", "long_side", "stride", "start", "end", "max_frames", "until", "feedback"):
        v = getattr(args, opt, None)
        if v is not None and not (opt == "feedback" and v == 0):
            argv += [f"--{opt.replace('_', '-')}", str(v)]
    for s in args.overrides:
        argv += ["--set", s]
    if args.force:
        argv.append("--force")
    return argv


def cmd_batch(args: argparse.Namespace) -> int:
    from dlrecon.config import Config, apply_overrides, load_yaml
    from dlrecon.progress import progress

    if args.workers is not None and args.workers < 1:
        raise DlreconError("--workers expects a number >= 1")
    if args.cpus_per_task < 1:
        raise DlreconError("--cpus-per-task expects a number >= 1")
    if args.engine == "local" and (args.address or args.copy_back or args.frame_tasks):
        raise DlreconError("--address, --copy-back and --frame-tasks need --engine ray")
    if args.frame_tasks and args.copy_back:
        raise DlreconError("--frame-tasks needs run folders every node sees (not --copy-back)")
    config_text = None
    config = Config()
    if args.config is not None:  # read here, shipped with each job: a node need not see the file
        if not args.config.is_file():
            raise DlreconError(f"config file not found: {args.config}")
        config_text = args.config.read_text()
        load_yaml(args.config, config)
    apply_overrides(config, list(args.overrides))  # a bad --set fails now, not once per input
    inputs = collect_inputs(args.inputs)
    names = run_names(inputs)
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise DlreconError(f"output folder {out} is a file")
    notes = out / BATCH_DIR / uuid.uuid4().hex[:12]  # this batch's own: another batch into OUT has its own
    notes.mkdir(parents=True)
    out = out.resolve()
    notes = notes.resolve()
    probe = notes / "probe"
    probe.write_text("")
    argv = _forwarded(args)
    jobs, job_of, results = [], [], [None] * len(inputs)
    for i, (name, src) in enumerate(zip(names, inputs)):
        if is_complete(out / name, src, args):
            results[i] = {"name": name, "status": "skipped", "seconds": 0.0, "input": str(src), "run": name,
                          **_facts(out / name)}
            continue
        job = {"name": name, "input": str(src), "run": str(out / name), "argv": argv, "config_text": config_text,
               "copy_back": args.copy_back, "frame_tasks": args.frame_tasks, "probe": str(probe)}
        if args.copy_back and (out / name).is_dir():
            job["bundle"] = _pack(out / name)  # resume there from what is here
        jobs.append(job)
        job_of.append(i)

    resources = Resources(cpus=args.cpus_per_task, gpus=args.gpus_per_task, memory_mb=args.memory_per_task)
    if args.engine == "ray":
        engine = RayEngine(args.address, args.workers or 0, resources, retries=args.retries)
    else:
        engine = LocalEngine(args.workers or max(1, (os.cpu_count() or 1) // args.cpus_per_task), resources)
    start = time.perf_counter()
    skipped = len(inputs) - len(jobs)
    if skipped:
        log.info("batch: %d of %d inputs complete, skipped", skipped, len(inputs))
    with engine if jobs else contextlib.nullcontext(engine):
        workers = engine.capacity() if jobs else 0
        log.info("batch: %d inputs on %s, %d at once", len(jobs), engine.name, workers)
        bar = progress(engine.map(process_input, jobs) if jobs else iter(()), len(jobs), "batch")
        if hasattr(bar, "unit"):
            bar.unit = "input"
        for j, res, error in bar:
            i = job_of[j]
            res = dict(res) if res is not None else {"name": names[i], "status": "failed", "error": error}
            bundle = res.pop("bundle", None)
            if bundle is not None:
                incoming = out / f".incoming-{names[i]}"
                shutil.rmtree(incoming, ignore_errors=True)
                _unpack(bundle, incoming)
                old = out / f".old-{names[i]}"
                if (out / names[i]).exists():
                    (out / names[i]).rename(old)
                incoming.rename(out / names[i])
                shutil.rmtree(old, ignore_errors=True)
            res.update(input=str(inputs[i]), run=names[i], attempts=_attempts(notes, names[i]) or res.get("attempts"))
            results[i] = res
            if res["status"] == "failed":
                log.warning("%s: failed: %s", names[i], res.get("error"))
            else:
                log.info("%s: %s in %.1f s", names[i], res["status"], res.get("seconds") or 0.0)
    shutil.rmtree(notes, ignore_errors=True)
    rows = [r for r in results if r is not None]
    counts = {k: sum(r["status"] == k for r in rows) for k in ("done", "skipped", "failed")}
    summary = {"engine": engine.name, "address": args.address, "workers": workers,
               "cpus_per_task": args.cpus_per_task, "wall_s": round(time.perf_counter() - start, 2),
               "finished": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), "counts": counts,
               "inputs": rows}
    _write_atomic(out / BATCH_JSON, json.dumps(summary, indent=1))
    write_html(summary, out / BATCH_HTML)
    for r in rows:
        if r["status"] == "failed":
            print(f"dlrecon: {r['name']}: {r['error']}", flush=True)
    print(f"{counts['done']} done, {counts['skipped']} skipped, {counts['failed']} failed: {out / 'batch.html'}")
    return 1 if counts["failed"] else 0


def add_parser(sub, common, config_options, input_options) -> None:
    """The `batch` subcommand (pipelines/cli.py calls this)."""
    p = sub.add_parser("batch", help="process many inputs, one run folder each under OUT, locally or on a Ray cluster")
    common(p)
    p.add_argument("inputs", nargs="+", type=Path, metavar="INPUT",
                   help="video file, image/TUM folder, a folder of those, or a .txt file listing them")
    p.add_argument("-o", "--output", type=Path, required=True, help="folder of run folders (OUT/<name>)")
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local: a process pool on this machine; ray: Ray tasks (pip install -e '.[cluster]')")
    p.add_argument("--address", help="join this Ray cluster (auto, HOST:PORT or ray://HOST:PORT); "
                                     "default: start one on this machine")
    p.add_argument("--workers", type=int, help="inputs at once (default: cores / --cpus-per-task, "
                                               "or what the Ray cluster holds)")
    p.add_argument("--cpus-per-task", type=int, default=1, metavar="N",
                   help="cores each input is given (its torch/OpenMP threads; Ray packs tasks by it)")
    p.add_argument("--gpus-per-task", type=float, default=0.0, metavar="N", help="GPUs each input needs (Ray)")
    p.add_argument("--memory-per-task", type=int, default=0, metavar="MB", help="memory each input needs (Ray)")
    p.add_argument("--retries", type=int, default=3, help="times a task whose worker died is run again (Ray)")
    p.add_argument("--frame-tasks", action="store_true",
                   help="also run each input's precompute frames as Ray tasks (same result bit for bit)")
    p.add_argument("--copy-back", action="store_true",
                   help="the nodes do not see OUT: each run is made on its node and copied back (Ray)")
    config_options(p)
    p.add_argument("--force", action="store_true", help="re-run every stage of every input")
    p.add_argument("--until", choices=STAGE_NAMES, help="stop each input after this stage")
    p.add_argument("--feedback", type=int, default=0, metavar="N", help="as for process")
    input_options(p)  # the same for every input, as for process

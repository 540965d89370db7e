"""The `dlrecon` command line: process, run, status, export, edit, report (and the commands later stages add)."""

from __future__ import annotations

import argparse
import errno
import logging
import os
import sys
from pathlib import Path
from typing import Optional

from dlrecon import __version__
from dlrecon.config import EXPORT_FORMATS, PRESETS, Config, apply_overrides, preset_overrides
from dlrecon.errors import DlreconError
from dlrecon.io.artifacts import (
    RUN_CONFIG,
    RUN_EVAL,
    RUN_EVAL_PLOT,
    RUN_REPORT,
    ExportArtifact,
    IngestArtifact,
    TrackArtifact,
)
from dlrecon.progress import setup_logging
from pipelines.runner import RunFolder, status_table
from pipelines.stages import STAGES

log = logging.getLogger("dlrecon")


class Parser(argparse.ArgumentParser):
    """argparse, but a usage mistake is one line, like every other user error."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"dlrecon: error: {message} (see '{self.prog} --help')\n")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help="only warnings and errors, no progress bars")
    p.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="debug messages")


def _input_options(p: argparse.ArgumentParser) -> None:
    """How ingest reads an input (process and batch): intrinsics, working resolution, frame selection."""
    p.add_argument("--intrinsics", help="fx,fy,cx,cy in pixels of the input (else the dataset's or a field-of-view guess)")
    p.add_argument("--long-side", type=int, help="working resolution: longest side in pixels (default 640)")
    p.add_argument("--stride", type=int, help="keep every n-th frame")
    p.add_argument("--start", type=int, help="first frame index")
    p.add_argument("--end", type=int, help="frame index to stop before")
    p.add_argument("--max-frames", type=int, help="at most this many frames")


def _config_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, help="YAML file with config sections (see dlrecon/config.py)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one config value; repeatable")
    p.add_argument("--preset", metavar="NAME", help=f"a named set of overrides, applied before --set ({', '.join(PRESETS)})")


def build_parser() -> Parser:
    parser = Parser(prog="dlrecon", description="Camera path and a clean, labelled 3D Gaussian map from a video of a dynamic scene.")
    parser.add_argument("--version", action="version", version=f"dlrecon {__version__}")
    _common(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True

    p = sub.add_parser("process", help="run every stage on a video, image folder or TUM-layout folder (resumes)")
    _common(p)
    p.add_argument("input", type=Path, help="video file, image folder, or folder with rgb.txt")
    p.add_argument("-o", "--output", type=Path, required=True, help="run folder")
    _config_options(p)
    p.add_argument("--force", action="store_true", help="re-run every stage even if it is up to date")
    p.add_argument("--force-into", action="store_true",
                   help="allow -o to be a folder that is not empty and not a dlrecon run (nothing in it is deleted; "
                        "entries named like the run's own are refused)")
    p.add_argument("--until", choices=[s.name for s in STAGES], help="stop after this stage")
    p.add_argument("--feedback", type=int, default=0, metavar="N",
                   help="after the chain, N times: re-run track on the map's P_post (track.use_feedback=true), "
                        "then map and the stages after it")
    _input_options(p)

    p = sub.add_parser("run", help="re-run one stage of a run folder (later stages become stale)")
    _common(p)
    p.add_argument("stage", choices=[s.name for s in STAGES])
    p.add_argument("run_dir", type=Path, metavar="RUN")
    _config_options(p)

    p = sub.add_parser("eval", help="ATE / PSNR / SSIM / clean-plate PSNR against ground truth; writes RUN/eval.json")
    _common(p)
    p.add_argument("run_dir", type=Path, metavar="RUN")
    p.add_argument("--gt", type=Path, help="ground-truth folder (TUM layout; default: what ingest recorded)")
    p.add_argument("--offset", type=float, help="seconds added to the run's timestamps before association "
                   "(default: 0, or, for a video input against --gt, the shift that puts the first frame on the "
                   "first ground-truth stamp)")

    p = sub.add_parser("status", help="show each stage: done, stale or missing, with time and size")
    _common(p)
    p.add_argument("run_dir", type=Path, metavar="RUN")

    formats = ",".join(EXPORT_FORMATS)
    p = sub.add_parser("export", help="(re)write the exports of a run into RUN/export (see docs/EXPORTS.md)")
    _common(p)
    p.add_argument("run_dir", type=Path, metavar="RUN")
    p.add_argument("--format", dest="formats", metavar="LIST", help=f"comma-separated, from {formats} (default: all)")
    p.add_argument("--up", choices=("y", "z", "opencv"), help="up axis of the PLY / OBJ files: y (default; glTF, "
                   "MeshLab, splat viewers), z (Blender) or opencv (the run's frame, y down); GLB is always +Y up "
                   "(export.up, saved in the run's config)")
    p.add_argument("--gt", type=Path, help="ground-truth folder (groundtruth.txt): stamp the TUM files in its clock "
                   "(sets export.time_offset; a video's frames start at 0 s)")
    _config_options(p)

    p = sub.add_parser("edit", help="a new map version without (or with only) some objects, in RUN/edits/NAME")
    _common(p)
    p.add_argument("run_dir", type=Path, metavar="RUN")
    p.add_argument("--remove-label", type=int, action="append", default=[], metavar="ID", help="remove object ID; repeatable")
    p.add_argument("--remove-class", action="append", default=[], metavar="NAME", help="remove every object of class NAME; repeatable")
    p.add_argument("--keep-label", type=int, action="append", default=[], metavar="ID", help="keep only object ID; repeatable")
    p.add_argument("--name", help="name of the edit folder (default: a timestamp)")
    p.add_argument("--format", dest="formats", metavar="LIST", help=f"exports of the edited map, from {formats} (default: the run's)")

    p = sub.add_parser("report", help="(re)write RUN/report.html")
    _common(p)
    p.add_argument("run_dir", type=Path, metavar="RUN")

    from pipelines.batch import add_parser as add_batch_parser
    add_batch_parser(sub, _common, _config_options, _input_options)
    return parser


def _formats(value: Optional[str]) -> Optional[list[str]]:
    """--format a,b -> [a, b], each checked against the known formats."""
    if value is None:
        return None
    items = [v.strip() for v in value.split(",") if v.strip()]
    bad = [v for v in items if v not in EXPORT_FORMATS]
    if bad or not items:
        raise DlreconError(f"--format: unknown format {', '.join(bad) or '(empty)'} (choose from {', '.join(EXPORT_FORMATS)})")
    return items


def _export_stage(folder: RunFolder):
    if "export" not in folder.by_name:
        raise DlreconError("this build has no export stage (it needs the map stage)")
    return folder.by_name["export"]


def _write_run_report(folder: RunFolder) -> None:
    """RUN/report.html, once the export stage's folder is in place (a stage writes only its own folder)."""
    if folder.manifest("export") is None:
        return
    from dlrecon.export.run_report import write_report

    path = write_report(folder.path, folder.path / RUN_REPORT, ExportArtifact.in_run(folder.path).folder,
                        viewer_points=folder.load_config().export.viewer_points)
    log.info("report: %s", path)


def _ingest_overrides(args: argparse.Namespace) -> list[str]:
    out = []
    for opt, key in (("intrinsics", "intrinsics"), ("long_side", "long_side"), ("stride", "stride"),
                     ("start", "start"), ("end", "end"), ("max_frames", "max_frames")):
        value = getattr(args, opt, None)
        if value is not None:
            out.append(f"ingest.{key}=[{value}]" if opt == "intrinsics" else f"ingest.{key}={value}")
    return out


def _prepare(folder: RunFolder, args: argparse.Namespace, extra: list[str]) -> Config:
    config = folder.load_config(args.config)
    apply_overrides(config, preset_overrides(getattr(args, "preset", None)) + list(extra) + list(args.overrides))
    return config


def _warn_unsaved(args: argparse.Namespace, last: int) -> None:
    """Options are saved with the stage they govern once it has run: say so when --until stopped after
    STAGES[last] and left some unsaved."""
    done = {sec for st in STAGES[: last + 1] for sec in st.sections}
    pending = {sec for st in STAGES[last + 1:] for sec in st.sections} - done
    given = preset_overrides(getattr(args, "preset", None)) + list(args.overrides)
    keys = sorted({o.split("=", 1)[0] for o in given if o.split(".", 1)[0] in pending})
    if keys:
        log.warning("not saved (their stages did not run, --until %s): %s; give them again when those stages run",
                    args.until, ", ".join(keys))


def cmd_process(args: argparse.Namespace) -> int:
    if not args.input.exists():
        raise DlreconError(f"input not found: {args.input}")
    folder = RunFolder(args.output, STAGES)
    config = _prepare(folder, args, _ingest_overrides(args))  # validate before touching the disk
    if args.feedback and not {"track", "map"} <= set(folder.by_name):
        raise DlreconError("--feedback needs the track and map stages")
    if args.feedback < 0:
        raise DlreconError("--feedback expects a number of rounds >= 0")
    folder.create(force_into=args.force_into)
    with folder.lock():
        folder.set_source(args.input)
        if not (folder.path / RUN_CONFIG).exists():
            folder.save_config(Config())  # the defaults; each stage's sections are saved once it has succeeded
        for stage in STAGES:
            st = folder.state(stage.name, config)
            if st.state == "done" and not args.force:
                log.info("%s: up to date, skipped", stage.name)
            else:
                if st.state == "stale":
                    log.info("%s: stale (%s), re-running", stage.name, st.reason)
                folder.run_stage(stage, config)
            folder.save_config(config, stage.sections)
            if stage.name == args.until:
                _warn_unsaved(args, STAGES.index(stage))
                break
        if args.feedback:
            _feedback_rounds(folder, config, args.feedback)
        _write_run_report(folder)
    log.info("run folder: %s", folder.path)
    return 0


def _feedback_rounds(folder: RunFolder, config: Config, rounds: int) -> None:
    """The loop closed across stages: track reads RUN/map/prob_post, map runs again on the new P_k.

    Each round force-re-runs track (with track.use_feedback=true, saved into the run's config),
    map, and every stage after map."""
    names = [s.name for s in folder.stages]
    apply_overrides(config, ["track.use_feedback=true"])
    later = folder.stages[names.index("track"):]
    for r in range(rounds):
        log.info("feedback round %d of %d", r + 1, rounds)
        for stage in later:
            folder.run_stage(stage, config)
            folder.save_config(config, stage.sections)


def cmd_run(args: argparse.Namespace) -> int:
    folder = RunFolder(args.run_dir, STAGES)
    folder.require()
    config = _prepare(folder, args, [])
    stage = folder.by_name[args.stage]
    with folder.lock():
        folder.run_stage(stage, config)
        folder.save_config(config, stage.sections)
        if stage.name == "export":
            _write_run_report(folder)
    later = [s.name for s in STAGES[STAGES.index(stage) + 1:] if folder.manifest(s.name)]
    if later:
        log.info("now stale: %s", ", ".join(later))
    return 0


def _size(n: Optional[int]) -> str:
    if n is None:
        return "-"
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)


def cmd_status(args: argparse.Namespace) -> int:
    folder = RunFolder(args.run_dir, STAGES)
    folder.require()
    config = folder.load_config()
    print(f"run {folder.path}  (input {folder.source()})")
    print(f"{'stage':<12}{'state':<9}{'time':>9}{'size':>11}  note")
    for row in status_table(folder, config):
        t = f"{row.wall_time_s:.1f} s" if row.wall_time_s is not None else "-"
        note = row.reason if row.state != "done" else "; ".join(row.extra.values())  # the feedback a stage read
        print(f"{row.stage:<12}{row.state:<9}{t:>9}{_size(row.size_bytes):>11}  {note}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    import json

    from dlrecon.eval.report import aligned_trajectory, evaluate_run, load_ground_truth, plot_trajectory

    folder = RunFolder(args.run_dir, STAGES)
    folder.require()
    if args.gt is not None and not args.gt.is_dir():
        raise DlreconError(f"ground-truth folder not found: {args.gt}")
    offset = args.offset
    if offset is None and args.gt is not None and IngestArtifact.in_run(folder.path).source_kind() == "video":
        gt_stamps = load_ground_truth(folder.path, args.gt)[0]
        offset = float(gt_stamps[0]) if len(gt_stamps) else 0.0  # video frames are stamped from 0
        log.info("video input: its timestamps are shifted by %.6f s onto the ground truth (override with --offset)", offset)
    offset = offset or 0.0
    result = evaluate_run(folder.path, args.gt, time_offset=offset)
    if not result:
        raise DlreconError(f"nothing to evaluate in {folder.path}: no ground truth, or no track/map results yet")
    tmp = folder.path / f".dlrecon-{RUN_EVAL}.tmp"
    try:
        tmp.write_text(json.dumps(result, indent=1))
        tmp.replace(folder.path / RUN_EVAL)
    finally:
        if tmp.exists():
            tmp.unlink()
    rows = [("ATE RMSE", "ate_rmse_m", "m"), ("ATE S.D.", "ate_std_m", "m"), ("ATE max", "ate_max_m", "m"),
            ("alignment", "alignment", ""), ("PSNR", "psnr_db", "dB"), ("SSIM", "ssim", ""),
            ("clean-plate PSNR", "clean_psnr_db", "dB"), ("clean-plate PSNR, moving px", "clean_psnr_moving_db", "dB")]
    for label, key, unit in rows:
        if key in result:
            v = result[key]
            print(f"{label:<30}{v:>10.4f} {unit}" if isinstance(v, float) else f"{label:<30}{v:>10} {unit}")
    if "ate_rmse_m" in result and TrackArtifact.in_run(folder.path).poses_file.is_file():
        aligned, gt_poses = aligned_trajectory(folder.path, result["alignment"], args.gt, offset)
        png = plot_trajectory(aligned, gt_poses, folder.path / RUN_EVAL_PLOT,
                              title=f"ATE {result['ate_rmse_m'] * 100:.2f} cm ({result['alignment']})")
        print(f"trajectory plot: {png}")
    print(f"metrics: {folder.path / RUN_EVAL}")
    return 0


def _gt_time_offset(folder: RunFolder, gt_dir: Path) -> float:
    """Seconds that put the run's frame stamps into the clock of the ground truth in `gt_dir` (as `eval --gt`)."""
    from dlrecon.io.tum import read_trajectory

    gt_file = gt_dir / "groundtruth.txt"
    if not gt_file.is_file():
        raise DlreconError(f"--gt: {gt_dir} has no groundtruth.txt")
    ingest = IngestArtifact.in_run(folder.path)
    if not (ingest.folder / ingest.META).is_file():
        raise DlreconError(f"--gt: run {folder.path} has no ingest/{ingest.META} yet")
    if ingest.source_kind() != "video":
        return 0.0  # frames of a dataset folder carry its own stamps already
    gt_stamps = read_trajectory(gt_file)[0]
    stamps = ingest.timestamps()
    first = float(stamps[0]) if len(stamps) else 0.0
    return float(gt_stamps[0]) - first if len(gt_stamps) else 0.0


def cmd_export(args: argparse.Namespace) -> int:
    formats = _formats(args.formats)
    folder = RunFolder(args.run_dir, STAGES)
    folder.require()
    extra = [f"export.formats=[{','.join(formats)}]"] if formats else []
    if args.up:
        extra.append(f"export.up={args.up}")
    if args.gt is not None:
        offset = _gt_time_offset(folder, args.gt)
        log.info("export: TUM stamps in the ground truth's clock (frame stamps + %.6f s)", offset)
        extra.append(f"export.time_offset={offset!r}")
    config = _prepare(folder, args, extra)
    with folder.lock():
        stage = _export_stage(folder)
        folder.run_stage(stage, config)
        folder.save_config(config, stage.sections)
        _write_run_report(folder)
    return 0


def cmd_edit(args: argparse.Namespace) -> int:
    from dlrecon.editing import EditRequest
    from pipelines.edit import run_edit

    formats = _formats(args.formats)
    folder = RunFolder(args.run_dir, STAGES)
    folder.require()
    config = folder.load_config()
    request = EditRequest(args.remove_label, args.remove_class, args.keep_label)
    _export_stage(folder)
    with folder.lock():
        out = run_edit(folder, config, request, args.name, formats)
    print(out)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    folder = RunFolder(args.run_dir, STAGES)
    folder.require()
    if folder.manifest("export") is None:
        raise DlreconError(f"run {folder.path} has no export yet: run 'dlrecon export {folder.path}' first")
    with folder.lock():
        _write_run_report(folder)
    print(folder.path / RUN_REPORT)
    return 0


def cmd_batch(args: argparse.Namespace) -> int:
    from pipelines.batch import cmd_batch as run_batch
    return run_batch(args)


COMMANDS = {"process": cmd_process, "run": cmd_run, "status": cmd_status, "export": cmd_export, "edit": cmd_edit,
            "report": cmd_report, "eval": cmd_eval, "batch": cmd_batch}


def main(argv: Optional[list[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    quiet, verbose = getattr(args, "quiet", False), getattr(args, "verbose", False)
    setup_logging(logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO, quiet)
    try:
        return COMMANDS[args.command](args)
    except DlreconError as exc:
        print(f"dlrecon: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dlrecon: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away (`dlrecon eval RUN | head`): stop quietly, as other command-line tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as exc:
        if exc.errno not in _DISK_ERRORS:
            raise
        where = f" {exc.filename}" if exc.filename else ""
        print(f"dlrecon: error: cannot write{where}: {exc.strerror or exc}", file=sys.stderr)
        return 2


# the disk's faults, not dlrecon's: full, over quota, read-only, not permitted, I/O error
_DISK_ERRORS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EIO, errno.EFBIG}


if __name__ == "__main__":
    sys.exit(main())

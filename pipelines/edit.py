"""`dlrecon edit`: a new map version without (or with only) some objects, beside the original, re-exported.

Writes `RUN/edits/NAME/` = `gaussians.npz` (same layout as map/), `edit.json`
(what was asked, what went) and `export/` (the chosen formats of the edited map).
Built in `RUN/edits/.tmp-NAME-PID/` and renamed into place; an existing edit is never replaced.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import os
import re
import shutil
from pathlib import Path
from typing import Optional

from dlrecon.config import Config
from dlrecon.editing import EditRequest, select_gaussians
from dlrecon.errors import DlreconError
from dlrecon.export.bundle import export_run, load_inputs
from dlrecon.io.artifacts import EDITS, EditArtifact
from dlrecon.io.gaussians import write_gaussians
from pipelines.runner import RunFolder

log = logging.getLogger("dlrecon")

NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


def edit_name(request: EditRequest, name: Optional[str]) -> str:
    """The edit folder's name: the user's, else a timestamp."""
    if name is None:
        return dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    if not NAME_PATTERN.match(name) or len(name) > 100:
        raise DlreconError(f"--name {name!r}: use letters, digits, '.', '-' and '_' (not starting with '.' or '-')")
    return name


def run_edit(folder: RunFolder, config: Config, request: EditRequest, name: Optional[str] = None,
             formats: Optional[list[str]] = None) -> Path:
    """Apply `request` to the run's newest map; returns RUN/edits/NAME. Call under the run folder's lock."""
    export_stage = folder.by_name["export"]
    for stage in export_stage.inputs:
        st = folder.state(stage, config)
        if st.state != "done":
            raise DlreconError(f"edit needs stage {stage}, which is {st.state} ({st.reason}): "
                               f"run 'dlrecon process' first")
    inp = load_inputs({n: folder.path / n for n in export_stage.inputs})
    keep, summary = select_gaussians(inp.gmap, inp.objects, request)
    name = edit_name(request, name)
    edits = folder.path / EDITS
    final = edits / name
    if final.exists():
        raise DlreconError(f"edit {final} exists already; choose another --name")
    edits.mkdir(exist_ok=True)
    for old in edits.glob(".tmp-*"):  # leftovers of killed edits (we hold the lock)
        shutil.rmtree(old, ignore_errors=True)
    tmp = edits / f".tmp-{name}-{os.getpid()}"
    tmp.mkdir()
    try:
        inp.gmap = inp.gmap.subset(keep)
        art = EditArtifact(tmp)
        write_gaussians(tmp / art.GAUSSIANS, inp.gmap)
        export_summary = export_run(inp, tmp / art.EXPORT, config.export, formats)
        record = {"request": request.describe(), "source_map": str(inp.map_file), **summary,
                  "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                  "export": export_summary}
        (tmp / art.RECORD).write_text(json.dumps(record, indent=1))
        tmp.rename(final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    removed = ", ".join(f"{i} {o['class']} ({o['gaussians']})" for i, o in summary["removed"].items()) or "nothing"
    log.info("edit: removed %s; %d of %d Gaussians kept -> %s", removed, summary["kept"], summary["before"], final)
    return final

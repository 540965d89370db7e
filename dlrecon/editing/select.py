"""Choose the Gaussians an edit keeps: by object id or class name, from the map's per-Gaussian labels."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dlrecon.errors import DlreconError
from dlrecon.export.objects import object_class
from dlrecon.io.gaussians import GaussianArrays


@dataclass
class EditRequest:
    """What to remove or keep. `keep_labels` keeps only those objects and excludes the remove options."""

    remove_labels: list[int] = field(default_factory=list)
    remove_classes: list[str] = field(default_factory=list)
    keep_labels: list[int] = field(default_factory=list)

    def describe(self) -> str:
        parts = [f"remove-label {v}" for v in self.remove_labels] + [f"remove-class {v}" for v in self.remove_classes]
        parts += [f"keep-label {v}" for v in self.keep_labels]
        return ", ".join(parts)


def _inventory(gmap: GaussianArrays, objects: dict) -> dict[int, tuple[str, int]]:
    """Object id -> (class, Gaussian count) for every object present in the map (id > 0)."""
    ids, counts = np.unique(gmap.label, return_counts=True)
    return {int(i): (object_class(objects, int(i)), int(c)) for i, c in zip(ids, counts) if i > 0}


def select_gaussians(gmap: GaussianArrays, objects: dict, request: EditRequest) -> tuple[np.ndarray, dict]:
    """The keep mask [N] bool of an edit and a summary {"removed": {id: {"class", "gaussians"}}, "kept": int}.

    `objects` is the objects.json table (id -> {"class": ...}). A label or class that no
    Gaussian of the map carries is a DlreconError naming the option.
    """
    if not (request.remove_labels or request.remove_classes or request.keep_labels):
        raise DlreconError("edit needs at least one of --remove-label, --remove-class, --keep-label")
    if request.keep_labels and (request.remove_labels or request.remove_classes):
        raise DlreconError("--keep-label cannot be combined with --remove-label or --remove-class")
    present = _inventory(gmap, objects)
    listing = ", ".join(f"{i} {c}" for i, (c, _) in sorted(present.items())) or "none"
    for opt, values in (("--remove-label", request.remove_labels), ("--keep-label", request.keep_labels)):
        for v in values:
            if v not in present:
                raise DlreconError(f"{opt} {v}: no object {v} in the map (objects: {listing})")
    classes = sorted({c for c, _ in present.values()})
    chosen = set(request.remove_labels)
    for name in request.remove_classes:
        ids = {i for i, (c, _) in present.items() if c.lower() == name.lower()}
        if not ids:
            raise DlreconError(f"--remove-class {name}: no object of class '{name}' in the map "
                               f"(classes: {', '.join(classes) or 'none'})")
        chosen |= ids
    if request.keep_labels:
        keep = np.isin(gmap.label, np.array(request.keep_labels, np.int32))
        chosen = set(present) - set(request.keep_labels)
    else:
        keep = ~np.isin(gmap.label, np.array(sorted(chosen), np.int32))
    removed = {str(i): {"class": present[i][0], "gaussians": present[i][1]} for i in sorted(chosen)}
    removed_none = int(((gmap.label == 0) & ~keep).sum())
    summary = {"removed": removed, "removed_unlabelled": removed_none, "kept": int(keep.sum()),
               "before": len(gmap)}
    return keep, summary

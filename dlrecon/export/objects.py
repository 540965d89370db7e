"""Objects of a labelled map: names for their files, and their Gaussians one object at a time."""

from __future__ import annotations

import re
from typing import Iterator

import numpy as np

from dlrecon.io.gaussians import GaussianArrays


def object_class(objects: dict, label: int) -> str:
    """The class name of object `label` in an objects.json table ({"<id>": {"class": ...}}), else "unknown"."""
    entry = objects.get(str(int(label))) or {}
    return str(entry.get("class") or "unknown")


def object_stem(label: int, cls: str) -> str:
    """The file stem of one object: `0007_chair` (the class reduced to letters, digits, '-' and '_')."""
    safe = re.sub(r"[^A-Za-z0-9_-]+", "-", cls.strip()).strip("-") or "unknown"
    return f"{int(label):04d}_{safe}"


def iter_objects(gmap: GaussianArrays, min_gaussians: int = 1) -> Iterator[tuple[int, np.ndarray]]:
    """(label, boolean mask [N]) for every object id > 0 in the map with at least `min_gaussians` Gaussians."""
    ids, counts = np.unique(gmap.label, return_counts=True)
    for label, count in zip(ids, counts):
        if label > 0 and count >= min_gaussians:
            yield int(label), gmap.label == label

"""Writing the `map/` artifact folder (docs/ARTIFACTS.md) from a `MapResult`."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from dlrecon.io.artifacts import MapArtifact  # noqa: E402
from dlrecon.io.frames import FrameSet  # noqa: E402
from dlrecon.io.pictures import label_image, probability_picture, titled_columns, to_uint8, write_png  # noqa: E402

from .keyframes import MapInputs  # noqa: E402
from .mapper import Mapper, MapResult  # noqa: E402

PREVIEW_KEYFRAMES = 4
PREVIEW_TITLES = ("input frame", "map render", "rendered probability P^", "fused probability P_post",
                  "rendered labels")


def render_working(mapper: Mapper, kf) -> dict[str, np.ndarray]:
    """The final map at a keyframe, at the working resolution: colour, probability, labels."""
    out = mapper.render(kf, intr=mapper.inputs.intrinsics, extras=True, labels=True)
    return {"color": out.color.numpy(), "prob": out.extras[..., 0].numpy(), "label": out.label.numpy(),
            "alpha": out.alpha.numpy()}


def write_map_artifacts(out: Path, result: MapResult, inputs: MapInputs, frames: FrameSet,
                        mapper: Mapper | None = None) -> dict:
    """Write gaussians.npz (the static map), gaussians_dynamic.npz (what left it as dynamic: the confirmed objects, whose rows the report shows, and high-p_i Gaussians), dynamic_objects.json, prob_post/, renders/, previews and loss curves; a summary."""
    out = Path(out)
    art = MapArtifact(out)
    mapper = mapper or result.mapper
    result.gmap.save(art.gaussians_file)
    if result.dynamic:  # what left the static map as dynamic: confirmed objects and high-p_i Gaussians
        art.write_gaussian_rows(art.DYNAMIC, result.dynamic)
    art.write_dynamic_objects([
        {"id": r.id, "class": r.cls, "confirmed_keyframe": r.confirmed_keyframe, "confirmed_frame": r.confirmed_frame,
         "gaussians_removed": r.gaussians_removed, "area_share": r.area_share,
         "colour_lab": None if r.colour_lab is None else [[round(v, 4) for v in part] for part in r.colour_lab]}
        for r in result.removals])
    (out / art.PROB_POST).mkdir()
    for f, post in result.prob_post.items():
        art.write_post(f, post)
    (out / art.RENDERS).mkdir()
    kfs = inputs.keyframes
    pick = set(np.linspace(0, len(kfs) - 1, min(PREVIEW_KEYFRAMES, len(kfs))).round().astype(int).tolist())
    rows = []
    with torch.no_grad():
        for kf in kfs:
            r = render_working(mapper, kf)
            write_png(art.render_path(kf.frame), to_uint8(r["color"]))
            if kf.ordinal in pick:
                rows.append(np.concatenate([frames.rgb(kf.frame), to_uint8(r["color"]), probability_picture(r["prob"]),
                                            probability_picture(result.prob_post[kf.frame]), label_image(r["label"])],
                                           axis=1))
    if rows:
        write_png(out / art.PREVIEW, np.concatenate([titled_columns(rows[0].shape[1], PREVIEW_TITLES)] + rows, axis=0))
    (out / art.LOSSES).write_text(json.dumps(result.losses))
    (out / art.OBJECT_PROBABILITY).write_text(json.dumps(result.object_probs))
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot([x["loss"] for x in result.losses], lw=0.8)
    ax.set_yscale("log")
    ax.set_xlabel("iteration (all windows, then the final pass)")
    ax.set_ylabel("loss")
    fig.tight_layout()
    fig.savefig(out / art.LOSSES_PNG, dpi=80)
    plt.close(fig)
    spk = result.seconds_per_keyframe
    return {
        "gaussians": len(result.gmap),
        "keyframes": len(kfs),
        "dynamic_objects": [r.id for r in result.removals],
        "gaussians_removed": int(sum(r.gaussians_removed for r in result.removals)),
        "gaussians_dynamic_split": int(result.stats.get("dynamic_split", 0)),
        "floaters_removed": int(result.stats.get("floaters_removed", 0)),
        "hidden_removed": int(result.stats.get("hidden_removed", 0)),
        "faint_removed": int(result.stats.get("faint_removed", 0)),
        "seconds_per_keyframe": round(float(np.mean(spk)) if spk else 0.0, 3),
        "final_pass_s": round(result.final_seconds, 2),
        "map_resolution": [inputs.map_intrinsics.width, inputs.map_intrinsics.height],
        "model_mb": round(art.gaussians_file.stat().st_size / 2**20, 3),
    }

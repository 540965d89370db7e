"""Writing the `map/` artifact folder (docs/ARTIFACTS.md) from a `MapResult`."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from dlrecon.io.exr import write_exr  # noqa: E402
from dlrecon.io.frames import FrameSet, frame_name  # noqa: E402

from .keyframes import MapInputs  # noqa: E402
from .mapper import MapResult, Mapper, label_colors  # noqa: E402

PREVIEW_KEYFRAMES = 4


def _png(path: Path, rgb: np.ndarray) -> None:
    img = rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    cv2.imwrite(str(path), img)


def _u8(x: np.ndarray) -> np.ndarray:
    return (np.clip(x, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)


def _heat(p: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(cv2.applyColorMap(_u8(p), cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)


PREVIEW_TITLES = ("input frame", "map render", "rendered probability P^", "fused probability P_post",
                  "rendered labels")


def _titles(width: int, titles: tuple[str, ...]) -> np.ndarray:
    """A white band [24, width, 3] with one centred title per equal-width column."""
    band = np.full((24, width, 3), 255, np.uint8)
    col = width // len(titles)
    for i, text in enumerate(titles):
        scale = 0.45
        (tw, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        while tw > col - 4 and scale > 0.25:
            scale -= 0.05
            (tw, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        cv2.putText(band, text, (i * col + max(2, (col - tw) // 2), 16), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    (0, 0, 0), 1, cv2.LINE_AA)
    return band


def render_working(mapper: Mapper, kf) -> dict[str, np.ndarray]:
    """The final map at a keyframe, at the working resolution: colour, probability, labels."""
    out = mapper.render(kf, intr=mapper.inputs.intrinsics, extras=True, labels=True)
    return {"color": out.color.numpy(), "prob": out.extras[..., 0].numpy(), "label": out.label.numpy(),
            "alpha": out.alpha.numpy()}


def write_map_artifacts(out: Path, result: MapResult, inputs: MapInputs, frames: FrameSet,
                        mapper: Mapper | None = None) -> dict:
    """Write gaussians.npz (the static map), gaussians_dynamic.npz (what left it as dynamic), dynamic_objects.json, prob_post/, renders/, previews and loss curves; a summary."""
    out = Path(out)
    mapper = mapper or result.mapper
    result.gmap.save(out / "gaussians.npz")
    if result.dynamic:  # what left the static map as dynamic: confirmed objects and high-p_i Gaussians
        np.savez_compressed(out / "gaussians_dynamic.npz", **{k: np.concatenate([d[k] for d in result.dynamic])
                                                               for k in result.dynamic[0]})
    (out / "dynamic_objects.json").write_text(json.dumps([
        {"id": r.id, "class": r.cls, "confirmed_keyframe": r.confirmed_keyframe, "confirmed_frame": r.confirmed_frame,
         "gaussians_removed": r.gaussians_removed} for r in result.removals], indent=1))
    removed = [r.gaussians for r in result.removals if r.gaussians is not None]
    if removed:  # the dynamic objects' Gaussians as they were when removed (export shows them in the report)
        np.savez_compressed(out / "removed_gaussians.npz", **{k: np.concatenate([g[k] for g in removed])
                                                              for k in removed[0]})
    (out / "prob_post").mkdir()
    for f, post in result.prob_post.items():
        write_exr(out / "prob_post" / frame_name(f, "exr"), {"P": post})
        _png(out / "prob_post" / frame_name(f, "png"), _heat(post))
    (out / "renders").mkdir()
    kfs = inputs.keyframes
    pick = set(np.linspace(0, len(kfs) - 1, min(PREVIEW_KEYFRAMES, len(kfs))).round().astype(int).tolist())
    rows = []
    with torch.no_grad():
        for kf in kfs:
            r = render_working(mapper, kf)
            _png(out / "renders" / frame_name(kf.frame, "png"), _u8(r["color"]))
            if kf.ordinal in pick:
                rows.append(np.concatenate([frames.rgb(kf.frame), _u8(r["color"]), _heat(r["prob"]),
                                            _heat(result.prob_post[kf.frame]), label_colors(r["label"])], axis=1))
    if rows:
        _png(out / "preview.png", np.concatenate([_titles(rows[0].shape[1], PREVIEW_TITLES)] + rows, axis=0))
    (out / "losses.json").write_text(json.dumps(result.losses))
    (out / "object_probability.json").write_text(json.dumps(result.object_probs))
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot([x["loss"] for x in result.losses], lw=0.8)
    ax.set_yscale("log")
    ax.set_xlabel("iteration (all windows, then the final pass)")
    ax.set_ylabel("loss")
    fig.tight_layout()
    fig.savefig(out / "losses.png", dpi=80)
    plt.close(fig)
    spk = result.seconds_per_keyframe
    return {
        "gaussians": len(result.gmap),
        "keyframes": len(kfs),
        "dynamic_objects": [r.id for r in result.removals],
        "gaussians_removed": int(sum(r.gaussians_removed for r in result.removals)),
        "gaussians_dynamic_split": int(result.stats.get("dynamic_split", 0)),
        "floaters_removed": int(result.stats.get("floaters_removed", 0)),
        "faint_removed": int(result.stats.get("faint_removed", 0)),
        "seconds_per_keyframe": round(float(np.mean(spk)) if spk else 0.0, 3),
        "final_pass_s": round(result.final_seconds, 2),
        "map_resolution": [inputs.map_intrinsics.width, inputs.map_intrinsics.height],
        "model_mb": round((out / "gaussians.npz").stat().st_size / 2**20, 3),
    }

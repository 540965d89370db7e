"""Evaluate a run folder against its ground truth (layout in docs/ARTIFACTS.md) and plot trajectories.

The images scored are the map the user gets: the exported static map (refine/gaussians.npz, else
map/gaussians.npz) rendered at every frame's tracked pose (dlrecon/eval/renders.py), not map/renders.
A ground-truth folder's clean plates and labels are found by the names its rgb.txt gives the frames
(clean/<stem>.png|jpg, labels/<stem>.png; a run frame pairs with the rgb.txt line of its timestamp),
else by frame index (NNNNNN); when clean/ exists but no plate matches, the result says so.

Clean-plate metrics. `clean_psnr_db`: PSNR of the map's render against the clean plate (the
view without moving objects) over all pixels. `clean_psnr_moving_db`: the same over the pixels
where a moving or moved object is at that frame -- its label-map ids (objects.json motion !=
"static") grown by 1 px for anti-aliased borders, or, without labels, where frame and clean plate
differ by more than 12/255. Squared errors are pooled over all those pixels of all rendered
frames (a frame with few such pixels weighs little). `psnr_db` and `ssim` compare renders with
the input frames and are means over the rendered frames.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np

from dlrecon.errors import DlreconError
from dlrecon.eval.image import difference_mask, moving_mask, psnr, psnr_from_mse, ssim
from dlrecon.eval.renders import exported_map, render_run
from dlrecon.eval.trajectory import align, associate, ate
from dlrecon.io.artifacts import IngestArtifact, TrackArtifact
from dlrecon.io.tum import read_file_list, read_trajectory

log = logging.getLogger("dlrecon")

MAX_DIFF_S = 0.02  # association window, seconds (TUM's default)
IMAGE_EXTS = ("png", "jpg", "jpeg")


def _read_rgb(path: Path) -> np.ndarray | None:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _find_image(folder: Path, index: int | str) -> Path | None:
    """folder/<stem>.png|jpg|jpeg; an int index is the stem NNNNNN."""
    stem = f"{index:06d}" if isinstance(index, int) else index
    for ext in IMAGE_EXTS:
        p = folder / f"{stem}.{ext}"
        if p.is_file():
            return p
    return None


def ground_truth_stems(run_dir: Path, gt_dir: Path | None, time_offset: float = 0.0) -> dict[int, str]:
    """{run frame index: the stem its ground-truth images carry}: with a ground-truth folder that has
    rgb.txt, the stem of the rgb.txt name whose timestamp pairs with the frame's (plus time_offset);
    otherwise (RUN/ingest, which names by index) NNNNNN."""
    stamps = IngestArtifact.in_run(run_dir).timestamps()
    by_index = {i: f"{i:06d}" for i in range(len(stamps))}
    if gt_dir is None or not (Path(gt_dir) / "rgb.txt").is_file():
        return by_index
    listed = read_file_list(Path(gt_dir) / "rgb.txt")
    ia, ib = associate(stamps + time_offset, np.array([t for t, _ in listed]), MAX_DIFF_S)
    return {int(i): Path(listed[j][1]).stem for i, j in zip(ia, ib)}


def load_ground_truth(run_dir: Path, gt_dir: Path | None):
    """(timestamps [N], poses [N,4,4]) of valid ground truth, or None."""
    if gt_dir is not None:
        f = Path(gt_dir) / "groundtruth.txt"
        if not f.is_file():
            raise DlreconError(f"ground-truth folder {gt_dir} has no groundtruth.txt")
        return read_trajectory(f)
    stamped = IngestArtifact.in_run(run_dir).stamped_ground_truth()
    if stamped is None:
        return None
    stamps, poses, valid = stamped
    return stamps[valid], np.asarray(poses, float)[valid]


def _load_renders(run_dir: Path, renders: dict | None) -> dict:
    return dict(renders) if renders is not None else render_run(run_dir)


def _fit(img: np.ndarray | None, shape: tuple, interp: int) -> np.ndarray | None:
    """A ground-truth image at the render's size [H, W] (a source-resolution folder against a smaller run)."""
    if img is None or img.shape[:2] == tuple(shape[:2]):
        return img
    return cv2.resize(img, (shape[1], shape[0]), interpolation=interp)


def _dynamic_ids(objects_json: Path) -> set[int] | None:
    if not objects_json.is_file():
        return None
    table = json.loads(objects_json.read_text())
    return {int(k) for k, v in table.items() if v.get("motion", "static") != "static"}


def evaluate_run(run_dir: Path, gt_dir: Path | None = None, renders: dict | None = None,
                 time_offset: float = 0.0) -> dict:
    """Metrics for a run folder. gt_dir: a TUM-style ground-truth folder (groundtruth.txt, clean/,
    labels/, objects.json) used instead of RUN/ingest; renders: {frame index: RGB [H, W, 3]} instead
    of the exported map rendered at every frame (`render_run`); time_offset: seconds added to the estimate's timestamps before
    association (a video's frames are stamped from 0, its ground truth may not be). Keys (each only when computable): ate_rmse_m, ate_mean_m,
    ate_median_m, ate_std_m, ate_max_m, ate_pairs, alignment ("se3" when poses.npz says metric, else "sim3"),
    sim3_scale, psnr_db, ssim, clean_psnr_db, clean_psnr_moving_db, rendered_frames, map (the file scored),
    clean_plates_note (clean/ exists but no plate matched a rendered frame)."""
    run_dir = Path(run_dir)
    out: dict = {}
    ingest_art, track = IngestArtifact.in_run(run_dir), TrackArtifact.in_run(run_dir)
    ingest = ingest_art.folder
    gt = load_ground_truth(run_dir, gt_dir)
    if gt is not None and track.poses_file.is_file():
        est = track.trajectory()
        if track.has_metric_flag():  # the track's own word: depth in ingest does not make poses metric
            metric = est.metric
        else:  # poses.npz of older runs
            metric = ingest_art.has(IngestArtifact.DEPTH) and any((ingest / IngestArtifact.DEPTH).glob("*.npy"))
        mode = "se3" if metric else "sim3"
        ig, ie = associate(gt[0], est.timestamps + time_offset, MAX_DIFF_S)
        if len(ig) >= 3:
            res = ate(gt[1][ig], est.poses[ie], mode)
            out.update(ate_rmse_m=res["rmse"], ate_mean_m=res["mean"], ate_median_m=res["median"],
                       ate_std_m=res["std"], ate_max_m=res["max"], ate_pairs=res["count"], alignment=mode)
            if mode == "sim3":
                out["sim3_scale"] = res["scale"]

    frames = _load_renders(run_dir, renders)
    if renders is None and frames:
        out["map"] = str(exported_map(run_dir).relative_to(run_dir))
    gt_root = Path(gt_dir) if gt_dir is not None else ingest
    stems = ground_truth_stems(run_dir, gt_dir, time_offset) if gt_dir is not None else {}
    # a ground-truth folder has the dataset layout, whose names RUN/ingest keeps (IngestArtifact)
    dyn_ids = _dynamic_ids(gt_root / IngestArtifact.OBJECTS)
    psnrs, ssims, clean_psnrs = [], [], []
    moving_sq, moving_n = 0.0, 0
    for index, render in sorted(frames.items()):
        if render is None:
            continue
        frame_path = _find_image(ingest / IngestArtifact.FRAMES, index)
        frame = _read_rgb(frame_path) if frame_path else None
        if frame is not None and frame.shape == render.shape:
            psnrs.append(psnr(render, frame))
            ssims.append(ssim(render, frame))
        stem = stems.get(index) if gt_dir is not None else f"{index:06d}"
        if stem is None:
            continue
        clean_path = _find_image(gt_root / IngestArtifact.CLEAN, stem)
        clean = _fit(_read_rgb(clean_path) if clean_path else None, render.shape, cv2.INTER_AREA)
        if clean is None or clean.shape != render.shape:
            continue
        clean_psnrs.append(psnr(render, clean))
        label_path = gt_root / IngestArtifact.LABELS / f"{stem}.png"
        if dyn_ids is not None and label_path.is_file():
            labels = _fit(cv2.imread(str(label_path), cv2.IMREAD_UNCHANGED), render.shape, cv2.INTER_NEAREST)
            mask = moving_mask(labels, dyn_ids)
        elif frame is not None and frame.shape == clean.shape:
            mask = difference_mask(frame, clean)
        else:
            continue
        if mask.shape == render.shape[:2] and mask.any():
            diff = (render.astype(np.float64) - clean.astype(np.float64)) / (255.0 if render.dtype == np.uint8 else 1.0)
            moving_sq += float((diff[mask] ** 2).sum())
            moving_n += int(mask.sum()) * diff.shape[-1]
    if psnrs:
        out.update(psnr_db=float(np.mean(psnrs)), ssim=float(np.mean(ssims)))
    if clean_psnrs:
        out["clean_psnr_db"] = float(np.mean(clean_psnrs))
        out["rendered_frames"] = len(clean_psnrs)
    elif frames and (gt_root / IngestArtifact.CLEAN).is_dir():
        out["clean_plates_note"] = (f"{gt_root / IngestArtifact.CLEAN} exists but none of its images matches a rendered frame "
                                    "(looked up by the names in rgb.txt, else by frame index NNNNNN)")
        log.warning("eval: %s", out["clean_plates_note"])
    if moving_n:
        out["clean_psnr_moving_db"] = psnr_from_mse(moving_sq / moving_n)
    return out


def aligned_trajectory(run_dir: Path, mode: str, gt_dir: Path | None = None,
                       time_offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The run's poses associated with the ground truth and aligned to it ("se3" or "sim3"), as evaluate_run
    pairs them: (aligned estimate [M, 4, 4], ground truth [M, 4, 4])."""
    gt = load_ground_truth(Path(run_dir), gt_dir)
    if gt is None:
        raise DlreconError(f"{run_dir} has no ground truth")
    est = TrackArtifact.in_run(run_dir).trajectory()
    ig, ie = associate(gt[0], est.timestamps + time_offset, MAX_DIFF_S)
    aligned, _ = align(est.poses[ie], gt[1][ig], mode)
    return aligned, gt[1][ig]


def plot_trajectory(est: np.ndarray, gt: np.ndarray, path_png: Path, title: str = "trajectory") -> Path:
    """Write a PNG: top view (x-y) and x, y, z against pose index, for aligned est and gt
    positions ([N, 3]) or poses ([N, 4, 4]). Returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def positions(a):
        a = np.asarray(a, float)
        return a[:, :3, 3] if a.ndim == 3 else a

    e, g = positions(est), positions(gt)
    fig = plt.figure(figsize=(10, 5))
    ax = fig.add_subplot(1, 2, 1)
    # the plane of largest extent: the floor plane whether the world is z-up or y-down (first camera)
    a, b = sorted(np.argsort(np.ptp(g, axis=0))[-2:])
    ax.plot(g[:, a], g[:, b], "k-", label="ground truth")
    ax.plot(e[:, a], e[:, b], "r--", label="estimate")
    ax.set_xlabel(f"{'xyz'[a]} [m]")
    ax.set_ylabel(f"{'xyz'[b]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend()
    ax.set_title(f"{title}: top view")
    for k, name in enumerate("xyz"):
        axk = fig.add_subplot(3, 2, 2 * (k + 1))
        axk.plot(g[:, k], "k-")
        axk.plot(e[:, k], "r--")
        axk.set_ylabel(f"{name} [m]")
    fig.axes[-1].set_xlabel("pose index")
    fig.tight_layout()
    path_png = Path(path_png)
    path_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path_png, dpi=100)
    plt.close(fig)
    return path_png

"""Write a generated scene as a TUM-style folder (layout in docs/ARTIFACTS.md, last section)."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from pathlib import Path

import cv2
import numpy as np

from dlrecon.errors import DlreconError
from dlrecon.io.tum import write_file_list, write_trajectory
from dlrecon.scenes.dynamic import dynamic_records
from dlrecon.scenes.layout import Scene, build_scene
from dlrecon.scenes.realism import CameraEffects, noise_sigma, photometric_gain
from dlrecon.scenes.render import NOISE_SIGMA, render_view, sensor_noise, to_uint8

DEPTH_FACTOR = 5000  # depth PNG units per metre (TUM)
T0 = 1.0  # first timestamp, seconds

# 16-bit maps are smooth: zlib's "filtered" strategy makes them ~2.4x smaller than the default
_PNG16 = [cv2.IMWRITE_PNG_COMPRESSION, 9, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_FILTERED]
_WORK: dict = {}  # the scene and options of this process (set in each worker by _init_work)


def timestamps(frames: int, fps: float) -> np.ndarray:
    return np.round(T0 + np.arange(frames) / fps, 6)


def _write_image(path: Path, rgb: np.ndarray, jpeg_quality: int) -> None:
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if path.suffix == ".jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 6]
    if not cv2.imwrite(str(path), bgr, params):
        raise DlreconError(f"could not write {path}")


def _render_and_write(i: int) -> np.ndarray:
    scene: Scene = _WORK["scene"]
    out: Path = _WORK["out"]
    fx: CameraEffects | None = _WORK.get("effects")
    if fx is None or not fx.any:  # the original camera, bit for bit
        view = render_view(scene, i)
        noise = sensor_noise(scene.seed, i, scene.height, scene.width)
        rgb = to_uint8(view.rgb + noise)
        clean = to_uint8(view.clean + noise)
    else:
        view, rgb, clean = camera_images(scene, i, fx)
    name = f"{i:06d}"
    _write_image(out / "rgb" / f"{name}.{_WORK['rgb_ext']}", rgb, _WORK["jpeg_quality"])
    _write_image(out / "clean" / f"{name}.{_WORK['clean_ext']}", clean, _WORK["jpeg_quality"])
    depth = np.clip(np.round(view.depth * DEPTH_FACTOR), 0, 65535).astype(np.uint16)
    cv2.imwrite(str(out / "depth" / f"{name}.png"), depth, _PNG16)
    cv2.imwrite(str(out / "labels" / f"{name}.png"), view.labels, _PNG16)
    return rgb


def camera_images(scene: Scene, i: int, fx: CameraEffects):
    """Frame i through the camera effects: (View, rgb uint8 [H, W, 3], clean plate uint8 [H, W, 3]).

    The photometric effects and the noise field are the same on frame and clean plate, so both agree
    wherever no mover touched any ray of the pixel."""
    view = render_view(scene, i, effects=fx)
    gain = photometric_gain(fx, scene.seed, scene.time(i), scene.height, scene.width, scene.K)
    rgb, clean = view.rgb * gain, view.clean * gain
    z = sensor_noise(scene.seed, i, scene.height, scene.width) / np.float32(NOISE_SIGMA)  # unit normals
    if fx.noise > 0:
        rgb, clean = rgb + z * noise_sigma(fx, rgb), clean + z * noise_sigma(fx, clean)
    else:
        rgb, clean = rgb + z * np.float32(NOISE_SIGMA), clean + z * np.float32(NOISE_SIGMA)
    return view, to_uint8(rgb), to_uint8(clean)


def _init_work(build, out, rgb_ext, clean_ext, jpeg_quality, effects) -> None:
    """Worker set-up: the same scene the parent built, from the same arguments."""
    cv2.setNumThreads(1)
    _WORK.update(scene=build_scene(**build), out=out, rgb_ext=rgb_ext, clean_ext=clean_ext,
                 jpeg_quality=jpeg_quality, effects=effects)


class _VideoOut:
    """video.mp4: H.264 (x264 at a constant rate factor, through the ffmpeg binary that the imageio-ffmpeg
    wheel ships) when crf is given, else OpenCV's mp4v; `codec` says which was written."""

    def __init__(self, path: Path, fps: float, width: int, height: int, crf: int | None):
        self._cv = self._gen = None
        self.codec = "mp4v"
        if crf is not None:
            try:
                import imageio_ffmpeg
            except ImportError:  # documented fallback: mp4v, named in scene.json
                self.codec = "mp4v (h264 asked; imageio-ffmpeg is not installed)"
            else:
                pix = "yuv420p" if width % 2 == 0 and height % 2 == 0 else "yuv444p"
                self._gen = imageio_ffmpeg.write_frames(str(path), (width, height), fps=fps, codec="libx264",
                                                        pix_fmt_out=pix, quality=None, macro_block_size=1,
                                                        ffmpeg_log_level="error",
                                                        output_params=["-crf", str(int(crf)), "-preset", "medium"])
                self._gen.send(None)
                self.codec = f"h264 (libx264 crf {int(crf)}, {pix})"
        if self._gen is None:
            self._cv = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))

    def write(self, rgb: np.ndarray) -> None:
        if self._gen is not None:
            self._gen.send(np.ascontiguousarray(rgb))
        else:
            self._cv.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))

    def release(self) -> None:
        if self._gen is not None:
            self._gen.close()
        if self._cv is not None:
            self._cv.release()


def write_scene(out: Path, preset: str, width: int = 320, height: int = 240, frames: int = 100, fps: float = 15.0,
                seed: int = 0, rgb_format: str = "png", clean_format: str = "png", jpeg_quality: int = 92,
                video: bool = True, workers: int | None = None, world: str = "room", path: str = "arc",
                fov_deg: float | None = None, effects: CameraEffects | None = None) -> Scene:
    """Render a preset into `out` (created; must be empty or absent). Returns the Scene.

    rgb_format / clean_format: "png" (lossless) or "jpg" (small; rgb.txt lists the real names).
    workers: processes rendering frames in parallel (default: up to 2, the CPU count).
    world, path, fov_deg: see build_scene; effects: camera effects (dlrecon/scenes/realism.py; None or all
    off: the original camera, bit for bit).
    """
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise DlreconError(f"output folder {out} is not empty")
    for fmt in (rgb_format, clean_format):
        if fmt not in ("png", "jpg"):
            raise DlreconError(f"image format must be png or jpg, got {fmt!r}")
    if effects is not None:
        effects.check()
    build = dict(preset=preset, width=width, height=height, frames=frames, fps=fps, seed=seed, world=world, path=path,
                 fov_deg=fov_deg)
    scene = build_scene(**build)
    for sub in ("rgb", "depth", "labels", "clean"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    stamps = timestamps(frames, fps)

    _WORK.update(scene=scene, out=out, rgb_ext=rgb_format, clean_ext=clean_format, jpeg_quality=jpeg_quality,
                 effects=effects)
    workers = workers or min(2, os.cpu_count() or 1)
    writer = None
    if video:
        writer = _VideoOut(out / "video.mp4", fps, width, height, effects.h264_crf if effects is not None else None)
    try:
        if workers > 1:
            # never fork: a fork taken while OpenCV's or OpenMP's thread pools are alive deadlocks the child;
            # each worker rebuilds the (deterministic) scene instead of inheriting it
            method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
            init = (build, out, rgb_format, clean_format, jpeg_quality, effects)
            with mp.get_context(method).Pool(workers, initializer=_init_work, initargs=init) as pool:
                frames_iter = pool.imap(_render_and_write, range(frames), chunksize=2)
                for rgb in frames_iter:
                    if writer is not None:
                        writer.write(rgb)
        else:
            for i in range(frames):
                rgb = _render_and_write(i)
                if writer is not None:
                    writer.write(rgb)
    finally:
        if writer is not None:
            writer.release()
        _WORK.clear()

    write_file_list(out / "rgb.txt", [(t, f"rgb/{i:06d}.{rgb_format}") for i, t in enumerate(stamps)],
                    f"color images, dlrecon scene {preset} seed {seed}")
    write_file_list(out / "depth.txt", [(t, f"depth/{i:06d}.png") for i, t in enumerate(stamps)],
                    f"depth maps, uint16, metres x {DEPTH_FACTOR}")
    poses = np.stack([scene.camera(i) for i in range(frames)])
    write_trajectory(out / "groundtruth.txt", stamps, poses, header="ground truth camera-to-world, OpenCV camera axes")
    K = scene.K
    calib = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "width": width, "height": height,
             "depth_factor": DEPTH_FACTOR}
    if effects is not None and any(effects.distortion):  # OpenCV's model; ingest undoes it
        calib.update(zip(("k1", "k2", "p1", "p2"), (float(d) for d in effects.distortion)))
    (out / "calibration.json").write_text(json.dumps(calib, indent=1))
    (out / "objects.json").write_text(json.dumps(
        {str(o.obj_id): {"class": o.cls, "motion": o.motion} for o in scene.objects.values()}, indent=1))
    (out / "dynamic_poses.json").write_text(json.dumps(dynamic_records(scene)))
    info = {"generator": "dlrecon.scenes", "preset": preset, "width": width, "height": height, "frames": frames,
            "fps": fps, "seed": seed, "rgb_format": rgb_format, "clean_format": clean_format,
            "jpeg_quality": jpeg_quality, "noise_sigma_8bit": 2.0,
            "clean_plates": "static objects only, same sensor noise field as the frame"}
    # keys beyond the original ones only where they differ from it (so original scenes stay byte-identical)
    if world != "room":
        info["world"] = world
    if path != "arc":
        info["path"] = path
    if fov_deg is not None:
        info["fov_deg"] = fov_deg
    if effects is not None and effects.any:
        info["camera_effects"] = effects.to_dict()
        info["clean_plates"] = "static objects only, same camera effects and noise field as the frame"
        if effects.noise > 0:
            info["noise_sigma_8bit"] = f"sqrt({effects.noise}^2 (1 + 2 x)) at signal x in [0, 1]"
    if writer is not None and writer.codec != "mp4v":
        info["video_codec"] = writer.codec
    (out / "scene.json").write_text(json.dumps(info, indent=1))
    return scene

"""Open every export of a run with an independent reader and check what a user's tool would see.

    python tools/check_exports.py RUN [--gt DATASET_FOLDER] [--browser]

Readers (none of them dlrecon's own): plyfile (the 3DGS layout and header), trimesh and Open3D
(meshes: normals, vertex-manifold), pygltflib (GLB: glTF 2.0, +Y up with the floor at y = 0, floor
normals pointing up), pycolmap (the sparse model against the TUM keyframes), OpenEXR (channel
names, no `A`), evo (`evo_ape tum GT trajectory.tum -as`, as docs/EXPORTS.md prints it, against
`dlrecon eval`'s ATE) and, with --browser, headless Chromium on report.html (the 3D view drawn).
One line per check; exit status 1 when any fails. The functions return lists of (ok, name, detail)
so that tests call them on a small run.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

GS_FIELDS = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(45)]
             + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])
EXR_CHANNELS = {"R", "G", "B", "P", "P_post", "Z", "opacity"}
Check = tuple[bool, str, str]


def _frame(export: Path) -> dict:
    return json.loads((export / "frame.json").read_text())


def _up_of(export: Path, group_prefix: str) -> str:
    return next(v["up"] for k, v in _frame(export)["files"].items() if k.startswith(group_prefix))


def _extent(points: np.ndarray) -> float:
    """The scene's size: the largest 1st-99th percentile range over the axes (floaters left out)."""
    lo, hi = np.percentile(points, [1, 99], axis=0)
    return float((hi - lo).max())


def _floor_is_at_zero(heights: np.ndarray, extent: float) -> tuple[bool, str]:
    """The densest layer (1 % of the extent thick) among the lowest 20 % of points lies at height 0, and few
    points lie under it."""
    lo, hi = np.percentile(heights, [1, 20])
    hist, edges = np.histogram(heights, bins=np.arange(lo, hi + 0.01 * extent, 0.01 * extent))
    peak = 0.5 * (edges[hist.argmax()] + edges[hist.argmax() + 1])
    below = float((heights < -0.05 * extent).mean())
    return abs(peak) < 0.03 * extent and below < 0.05, f"floor layer at {peak:+.3f} (extent {extent:.2f}), {below:.1%} below"


def check_gaussian_plys(export: Path) -> list[Check]:
    from plyfile import PlyData

    out: list[Check] = []
    up = _up_of(export, "map.ply")
    axis = {"y": 1, "z": 2}.get(up)
    for name, extras in (("map.ply", True), ("map_3dgs.ply", False), ("map_semantic.ply", True)):
        path = export / name
        if not path.is_file():
            continue
        ply = PlyData.read(str(path))
        names = list(ply["vertex"].data.dtype.names)
        layout = names[:len(GS_FIELDS)] == GS_FIELDS and (names[len(GS_FIELDS):] == (["dyn_prob", "label"] if extras else []))
        v = ply["vertex"].data
        finite = all(np.isfinite(v[k]).all() for k in GS_FIELDS)
        comment = any(c.startswith("dlrecon up") for c in ply.comments)
        out.append((layout and finite and comment and ply.elements[0].name == "vertex" and not ply.text, f"plyfile {name}",
                    f"{len(v)} Gaussians, {len(names)} properties, binary, header '{ply.comments[0] if ply.comments else ''}'"))
        if name == "map.ply" and axis is not None:
            pts = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
            opaque = 1 / (1 + np.exp(-v["opacity"].astype(np.float64))) >= 0.5
            ok, detail = _floor_is_at_zero(pts[opaque][:, axis], _extent(pts[opaque]))
            out.append((ok, f"plyfile {name} upright (+{up.upper()} up)", detail))
    return out


def check_meshes(export: Path) -> list[Check]:
    import open3d as o3d
    import trimesh

    out: list[Check] = []
    mesh_dir = export / "mesh"
    if not (mesh_dir / "mesh.ply").is_file():
        return out
    meshes = {ext: trimesh.load(mesh_dir / f"mesh.{ext}", force="mesh", process=False) for ext in ("ply", "obj", "glb")}
    faces = {ext: len(m.faces) for ext, m in meshes.items()}
    area = {ext: m.area for ext, m in meshes.items()}
    out.append((len(set(faces.values())) == 1 and max(area.values()) - min(area.values()) < 1e-3 * area["ply"],
                "trimesh mesh.{ply,obj,glb}", f"{faces['ply']} faces each, areas {', '.join(f'{a:.2f}' for a in area.values())}"))
    head = (mesh_dir / "mesh.ply").read_bytes()[:2000]
    out.append((b"property float nx" in head and b"comment dlrecon up" in head, "mesh.ply header",
                "vertex normals and the frame comment"))
    o3 = o3d.io.read_triangle_mesh(str(mesh_dir / "mesh.ply"))
    vm, em = o3.is_vertex_manifold(), o3.is_edge_manifold()
    area_faces = meshes["ply"].area_faces
    degenerate = int((area_faces <= 1e-9 * area_faces.mean()).sum())
    out.append((vm and em and o3.has_vertex_normals() and degenerate == 0, "open3d mesh.ply clean",
                f"vertex-manifold {vm}, edge-manifold {em}, normals {o3.has_vertex_normals()}, {degenerate} degenerate faces"))
    return out


def check_glb(export: Path) -> list[Check]:
    import pygltflib

    path = export / "mesh" / "mesh.glb"
    if not path.is_file():
        return []
    g = pygltflib.GLTF2().load(str(path))
    prim = g.meshes[0].primitives[0]
    blob = g.binary_blob()

    def read(index: int, width: int) -> np.ndarray:
        acc = g.accessors[index]
        view = g.bufferViews[acc.bufferView]
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        return np.frombuffer(blob, np.float32, acc.count * width, start).reshape(acc.count, width)

    pos = read(prim.attributes.POSITION, 3).astype(np.float64)
    normals = read(prim.attributes.NORMAL, 3) if prim.attributes.NORMAL is not None else None
    out: list[Check] = [(g.asset.version == "2.0" and normals is not None and prim.attributes.COLOR_0 is not None,
                         "pygltflib mesh.glb", f"glTF {g.asset.version}, {len(pos)} vertices, NORMAL and COLOR_0")]
    extent = _extent(pos)
    ok, detail = _floor_is_at_zero(pos[:, 1], extent)
    if normals is not None:  # the floor's faces look up: +Y
        floor = np.abs(pos[:, 1]) < 0.02 * extent
        ny = float(np.median(normals[floor, 1])) if floor.any() else 0.0
        ok, detail = ok and ny > 0.8, detail + f"; floor normals' median y {ny:+.2f}"
    out.append((ok, "pygltflib mesh.glb +Y up", detail))
    return out


def check_colmap(export: Path) -> list[Check]:
    import pycolmap

    sparse = export / "colmap" / "sparse" / "0"
    if not sparse.is_dir():
        return []
    rec = pycolmap.Reconstruction(str(sparse))
    cam = next(iter(rec.cameras.values()))
    out: list[Check] = [(cam.model.name == "PINHOLE" and rec.num_reg_images() > 0 and rec.num_points3D() > 0,
                         "pycolmap model", f"{cam.model.name} {cam.width}x{cam.height}, {rec.num_reg_images()} images, "
                         f"{rec.num_points3D()} points")]
    tum = export / "trajectory_keyframes.tum"
    if tum.is_file():
        rows = np.loadtxt(tum, comments="#").reshape(-1, 8)
        centres = np.array([img.projection_center() for _, img in sorted(rec.images.items())])
        missing = [p for p in (export / "colmap" / "images").glob("*")] if (export / "colmap" / "images").is_dir() else []
        err = float(np.abs(centres - rows[:len(centres), 1:4]).max()) if len(centres) == len(rows) else np.inf
        out.append((err < 1e-5, "pycolmap poses = trajectory_keyframes.tum", f"max centre difference {err:.2e}; "
                    f"{len(missing)} image files"))
    return out


def check_exrs(export: Path) -> list[Check]:
    import OpenEXR

    files = sorted((export / "exr").glob("*.exr")) if (export / "exr").is_dir() else []
    if not files:
        return []
    bad = []
    for f in files:
        with OpenEXR.File(str(f), separate_channels=True) as e:
            names = set(e.channels())
            if names != EXR_CHANNELS or any(ch.pixels.dtype != np.float32 for ch in e.channels().values()):
                bad.append(f"{f.name}: {sorted(names)}")
    return [(not bad, "OpenEXR channels", f"{len(files)} files, channels {', '.join(sorted(EXR_CHANNELS))}"
             + (f"; wrong: {bad[:3]}" if bad else ""))]


def evo_ape_rmse(gt: Path, est: Path, t_offset: float | None = None) -> float:
    """`evo_ape tum GT EST -as [--t_offset T]`, run as the command line the docs print; its RMSE (metres)."""
    exe = Path(sys.executable).with_name("evo_ape")
    cmd = [str(exe) if exe.is_file() else "evo_ape", "tum", str(gt), str(est), "-as"]
    if t_offset is not None:
        cmd += ["--t_offset", repr(t_offset)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env={"MPLBACKEND": "Agg", **_env()})
    m = re.search(r"rmse\s+([0-9.eE+-]+)", done.stdout)
    if m is None:
        raise RuntimeError(f"evo_ape printed no rmse: {done.stdout[-500:]} {done.stderr[-500:]}")
    return float(m.group(1))


def _env() -> dict:
    import os

    return dict(os.environ)


def check_trajectory(run: Path, export: Path, gt_dir: Path | None) -> list[Check]:
    tum = export / "trajectory.tum"
    if not tum.is_file() or gt_dir is None:
        return []
    from dlrecon.eval.report import evaluate_run
    from dlrecon.io.tum import read_trajectory

    gt_file = gt_dir / "groundtruth.txt"
    stamps = read_trajectory(tum)[0]
    frames = np.load(run / "track" / "poses.npz")["timestamps"]
    offset = float(stamps[0] - frames[0])  # what the export added; dlrecon eval is given the same
    meta = run / "ingest" / "frames.json"
    video = meta.is_file() and json.loads(meta.read_text()).get("source_kind") == "video"
    t_offset = None
    if video and offset == 0.0:  # stamps from 0 s: the docs' command adds --t_offset (the ground truth's first stamp)
        t_offset = float(read_trajectory(gt_file)[0][0] - stamps[0])
    ours = evaluate_run(run, gt_dir, time_offset=offset + (t_offset or 0.0))["ate_rmse_m"]
    theirs = evo_ape_rmse(gt_file, tum, t_offset)
    how = f"--t_offset {t_offset:.6f}" if t_offset is not None else f"stamps in its clock ({offset:+.6f} s), no --t_offset"
    return [(abs(ours - theirs) < 2e-4, "evo_ape tum GT trajectory.tum -as",
             f"evo {theirs * 100:.3f} cm, dlrecon eval {ours * 100:.3f} cm ({how})")]


def chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def check_report(run: Path, out_png: Path) -> list[Check]:
    exe = chromium()
    report = run / "report.html"
    if exe is None or not report.is_file():
        return [(False, "chromium report.html", "no chromium on PATH" if exe is None else "no report.html")]
    import cv2

    flags = ["--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--use-angle=swiftshader",
             "--enable-unsafe-swiftshader", "--hide-scrollbars", "--window-size=1200,800", "--virtual-time-budget=8000"]
    subprocess.run([exe, *flags, f"--screenshot={out_png}", f"file://{report.resolve()}#removed=all"],
                   capture_output=True, timeout=300)
    img = cv2.imread(str(out_png))
    if img is None:
        return [(False, "chromium report.html", "no screenshot")]
    dark = (np.abs(img.astype(int) - [38, 33, 31]).sum(2) < 12)  # BGR of the canvas background
    rows = np.flatnonzero(dark.mean(1) > 0.2)
    drawn = float(1 - dark[rows].mean()) if len(rows) else 0.0
    return [(len(rows) > 100 and drawn > 0.1, "chromium report.html 3D view",
             f"canvas {len(rows)} px high, {drawn:.0%} of it drawn; screenshot {out_png}")]


def check_run(run: Path, gt_dir: Path | None = None, browser: bool = False) -> list[Check]:
    export = run / "export"
    checks = (check_gaussian_plys(export) + check_meshes(export) + check_glb(export) + check_colmap(export)
              + check_exrs(export) + check_trajectory(run, export, gt_dir))
    if browser:
        checks += check_report(run, run / "report_view.png")
    return checks


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run", type=Path)
    p.add_argument("--gt", type=Path, help="dataset folder with groundtruth.txt (the evo check)")
    p.add_argument("--browser", action="store_true", help="also screenshot report.html in headless Chromium")
    args = p.parse_args(argv)
    checks = check_run(args.run, args.gt, args.browser)
    for ok, name, detail in checks:
        print(f"{'ok  ' if ok else 'FAIL'}  {name}: {detail}")
    return 0 if checks and all(ok for ok, _, _ in checks) else 1


if __name__ == "__main__":
    sys.exit(main())

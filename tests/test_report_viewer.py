"""The report's 3D view in a real browser: headless Chromium loads the page, draws the canvas, toggles objects.

Needs Debian's `chromium` (tools/install_system_deps.sh installs it); skipped, with that reason, without it.
WebGL runs on SwiftShader (software GL); `#renderer=2d` forces the viewer's 2D-canvas fallback.
"""

import os
import re
import shutil
import subprocess

import cv2
import numpy as np
import pytest

from dlrecon.export.report import HtmlReport
from dlrecon.export.viewer import viewer_html, viewer_scene
from dlrecon.io.gaussians import GaussianArrays

CHROMIUM = os.environ.get("DLRECON_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = [pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH (tools/install_system_deps.sh installs it)"),
              pytest.mark.slow]  # 4 browser starts per renderer, 1-3 s each on a quiet 2-core machine
FLAGS = ["--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", "--hide-scrollbars", "--window-size=800,700", "--virtual-time-budget=6000"]


def gaussians(points: np.ndarray, rgb, label: int) -> GaussianArrays:
    n = len(points)
    return GaussianArrays(means=points, log_scales=np.full((n, 3), np.log(0.02)), quats=np.tile([1.0, 0, 0, 0], (n, 1)),
                          opacity_logits=np.full(n, 4.0), colors=np.tile(rgb, (n, 1)), prob=np.zeros(n),
                          label=np.full(n, label), created_kf=np.zeros(n))


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    """A report page with the 3D view of a grey floor and wall (y down, OpenCV world) and one removed object."""
    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(-2, 2, 6000), np.full(6000, 1.2), rng.uniform(0, 4, 6000)]
    wall = np.c_[rng.uniform(-2, 2, 3000), rng.uniform(-1.5, 1.2, 3000), np.full(3000, 4.0)]
    room = gaussians(np.concatenate([floor, wall]), [0.6, 0.6, 0.6], 1)
    walker = gaussians(rng.uniform([-0.3, 0.0, 1.7], [0.3, 1.2, 2.3], (3000, 3)), [1.0, 0.0, 0.0], 5)
    poses = np.tile(np.eye(4), (20, 1, 1))
    poses[:, 0, 3] = np.linspace(-1.5, 1.5, 20)
    m = np.diag([1.0, -1.0, -1.0, 1.0])  # the +Y-up file frame of a level room (floor at y = -1.2 there)
    scene = viewer_scene(room, poses, m, walker, {5: "person"}, max_points=20000)
    rep = HtmlReport("viewer test")
    rep.raw(viewer_html(scene, height=500))
    path = tmp_path_factory.mktemp("viewer") / "report.html"
    rep.write(path)
    return path


def run_chromium(args, timeout=120):
    done = subprocess.run([CHROMIUM, *FLAGS, *args], capture_output=True, text=True, timeout=timeout)
    return done


def screenshot(path, fragment: str, tmp_path) -> np.ndarray:
    out = tmp_path / f"shot_{abs(hash(fragment))}.png"
    done = run_chromium([f"--screenshot={out}", f"file://{path}#{fragment}"])
    img = cv2.imread(str(out))
    assert img is not None, done.stderr[-2000:]
    return img[..., ::-1]  # RGB


def dom(path, fragment: str) -> str:
    return run_chromium(["--dump-dom", f"file://{path}#{fragment}"]).stdout


def canvas_region(img: np.ndarray) -> np.ndarray:
    """The viewer's canvas: the rows whose background is the viewer's dark grey (31, 33, 38)."""
    dark = (np.abs(img.astype(int) - [31, 33, 38]).sum(2) < 12).mean(1) > 0.2
    rows = np.flatnonzero(dark)
    assert len(rows) > 100, "no viewer canvas in the screenshot"
    return img[rows[0]:rows[-1] + 1]


@pytest.mark.parametrize("renderer", ["webgl", "2d"])
def test_view_draws_the_map_and_toggles_the_removed_object(page, tmp_path, renderer):
    base = "" if renderer == "webgl" else "renderer=2d&"
    tree = dom(page, base)
    assert f'data-renderer="{renderer}"' in tree, re.findall(r"data-renderer=\"\w+\"", tree)
    assert re.search(r'data-frames="[1-9]', tree)
    assert "removed: 5 person" in tree and "camera path" in tree

    hidden = canvas_region(screenshot(page, base, tmp_path))
    shown = canvas_region(screenshot(page, base + "removed=all", tmp_path))
    # not blank: the grey room covers a good part of the canvas
    grey = (np.abs(hidden.astype(int) - 153).max(2) < 40).mean()
    assert grey > 0.05, grey
    # the removed object appears only when toggled on
    assert hidden.shape == shown.shape
    changed = (np.abs(hidden.astype(int) - shown.astype(int)).sum(2) > 60).sum()
    assert changed > 500, changed
    path_off = canvas_region(screenshot(page, base + "path=0", tmp_path))
    orange = lambda im: ((im[..., 0] > 200) & (im[..., 1] > 110) & (im[..., 1] < 190) & (im[..., 2] < 80)).sum()  # noqa: E731
    assert orange(hidden) > 50 and orange(path_off) < 5, (orange(hidden), orange(path_off))

"""The focal-length estimate for video without intrinsics (dlrecon/geometry/focal.py, Tracker._estimate_focal):
a known answer on exact projections, a 40 degree lens found from rendered frames through the Tracker while
ingest guessed 65 degrees, and no trust where the views cannot say (pure translation)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from test_track_frontend import pose, render, texture  # the tiny ray-cast box room (seconds, exact poses)

from dlrecon.config import TrackConfig
from dlrecon.geometry.camera import Intrinsics
from dlrecon.geometry.focal import focal_from_tracks, track_views
from dlrecon.tracking.tracker import Tracker, TrackInputs

W, H = 320, 240
F40 = 0.5 * W / math.tan(math.radians(20))          # 439.6 px: a 40 degree lens
GUESS = Intrinsics.from_fov(W, H, 65.0)              # what ingest assumes without intrinsics: 251 px


def turning_path(i: int) -> np.ndarray:
    """Camera-to-world of frame i: a turn of 2.5 deg a frame at most, a sideways and forward step, some pitch."""
    return pose(2.5 * math.sin(i / 6), (0.04 * i, 0.05 * math.sin(i / 3), 0.03 * i), 1.5 * math.cos(i / 4))


def exact_tracks(f: float, cam_to_world: list[np.ndarray], noise_px: float, seed: int = 0, k1: float = 0.0) -> np.ndarray:
    """Observations [V, T, 2] of random points of the box room seen by every view, with Gaussian noise, through
    a lens with radial distortion k1 (OpenCV's model, normalised coordinates)."""
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(-2.5, 2.5, 400), rng.uniform(-1.2, 1.0, 400), rng.uniform(2.5, 5.0, 400)])
    obs = np.full((len(cam_to_world), len(X), 2), np.nan)
    for v, c2w in enumerate(cam_to_world):
        w2c = np.linalg.inv(c2w)
        Xc = X @ w2c[:3, :3].T + w2c[:3, 3]
        x = Xc[:, :2] / Xc[:, 2:]
        uv = f * x * (1 + k1 * (x ** 2).sum(1, keepdims=True)) + [159.5, 119.5] + rng.normal(0, noise_px, (len(X), 2))
        inside = (Xc[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        obs[v, inside] = uv[inside]
    return obs


def test_bundle_adjustment_finds_the_focal_length_of_exact_projections():
    obs = exact_tracks(F40, [turning_path(3 * i) for i in range(8)], noise_px=0.3)
    fit = focal_from_tracks(obs, 159.5, 119.5, GUESS.fx)
    assert fit is not None and abs(fit.focal / F40 - 1) < 0.01
    assert fit.contrast > 2.0 and fit.rel_sigma < 0.03 and fit.inliers > 0.9


@pytest.mark.parametrize("k1", [-0.12, -0.25, 0.1])
def test_distortion_left_in_the_tracks_is_fitted_beside_f(k1):
    """A lens's radial distortion left in the frames pulls the pinhole f 10-23% off; fitted beside f it gives f
    within 1.5% and k1 to within a few hundredths, clearly off zero; on undistorted tracks k1 stays under the
    Tracker's threshold and the pinhole f is untouched."""
    views = [turning_path(3 * i) for i in range(8)]
    fit = focal_from_tracks(exact_tracks(F40, views, noise_px=0.3, k1=k1), 159.5, 119.5, GUESS.fx, distortion=True)
    assert abs(fit.focal / F40 - 1) > 0.08                       # the pinhole fit is fooled
    assert abs(fit.lens_focal / F40 - 1) < 0.015 and abs(fit.k1 - k1) < 0.03
    assert abs(fit.k1) >= max(TrackConfig().focal_min_k1, 4 * fit.k1_sigma)
    clean = focal_from_tracks(exact_tracks(F40, views, noise_px=0.3), 159.5, 119.5, GUESS.fx, distortion=True)
    plain = focal_from_tracks(exact_tracks(F40, views, noise_px=0.3), 159.5, 119.5, GUESS.fx)
    assert clean.focal == plain.focal and abs(clean.k1) < TrackConfig().focal_min_k1


def test_focal_estimate_on_distorted_frames_with_k1_fitted():
    """Rendered frames of a 40 degree lens with k1 = -0.12 left in (what a phone video without calibration has),
    `focal_distortion` on: the Tracker finds the distortion and reports k1 beside the pinhole estimate (13% off
    here), and tracks with the lens fit's f, which is closer (6% here: on rendered tracks f and k1 are far less
    separable than on exact ones, which is why the key is off by default). Off, nothing of it is fitted."""
    tex = texture(1)
    K = np.array([[F40, 0, 159.5], [0, F40, 119.5], [0, 0, 1]])
    imgs = [np.repeat(render(K, turning_path(i), W, H, tex, k1=-0.12)[..., None], 3, -1) for i in range(30)]
    inputs = TrackInputs(len(imgs), np.arange(len(imgs)) / 15.0, GUESS, lambda i: imgs[i])
    tr = Tracker(TrackConfig(focal_distortion=True), inputs)
    assert tr.focal["distortion_found"] and abs(tr.focal["k1"] + 0.12) < 0.04
    pinhole, lens = abs(tr.focal["pinhole_estimate"] / F40 - 1), abs(tr.focal["estimate"] / F40 - 1)
    assert pinhole > 0.08 and lens < pinhole and tr.focal["trusted"] and tr.K[0, 0] == pytest.approx(tr.focal["estimate"])
    off = Tracker(TrackConfig(), inputs)
    assert "k1" not in off.focal and off.focal["estimate"] == pytest.approx(tr.focal["pinhole_estimate"])


def test_pure_translation_says_nothing_about_f_and_is_not_trusted():
    """Translation alone fits any focal length equally well (the scene scales with it): the cost profile over
    f is flat, so the Tracker must keep the guess."""
    obs = exact_tracks(F40, [pose(0, (0.05 * i, 0.01 * i, 0.04 * i)) for i in range(8)], noise_px=0.3)
    fit = focal_from_tracks(obs, 159.5, 119.5, GUESS.fx)
    assert fit is None or fit.contrast < TrackConfig().focal_min_contrast


def test_focal_estimate_lands_within_3_percent_on_a_40_degree_lens():
    """Rendered frames of a 40 degree lens, ingest's 65 degree guess: the Tracker's estimate is within 3% of
    the truth (the guess is 43% off), trusted, reported beside the guess, and used with use_focal_estimate."""
    tex = texture(1)
    imgs = [np.repeat(render(np.array([[F40, 0, 159.5], [0, F40, 119.5], [0, 0, 1]]), turning_path(i), W, H,
                             tex)[..., None], 3, -1) for i in range(30)]
    inputs = TrackInputs(len(imgs), np.arange(len(imgs)) / 15.0, GUESS, lambda i: imgs[i])
    tr = Tracker(TrackConfig(use_focal_estimate=True), inputs)
    assert tr.focal["source"] == "fov-guess" and tr.focal["guess"] == pytest.approx(GUESS.fx)
    assert tr.focal["trusted"] and abs(tr.focal["estimate"] / F40 - 1) < 0.03
    assert tr.K[0, 0] == pytest.approx(tr.focal["estimate"]) and tr.intrinsics.source == "track-estimate"
    off = Tracker(TrackConfig(use_focal_estimate=False), inputs)
    assert off.K[0, 0] == pytest.approx(GUESS.fx) and off.focal["estimate"] == pytest.approx(tr.focal["estimate"])
    given = Tracker(TrackConfig(), TrackInputs(len(imgs), inputs.timestamps,
                                               Intrinsics(F40, F40, 159.5, 119.5, W, H, "dataset"), lambda i: imgs[i]))
    assert "estimate" not in given.focal and given.K[0, 0] == pytest.approx(F40)


def test_track_views_keeps_a_view_per_step_of_motion():
    tex = texture(2)
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    grays = [render(K, pose(0.5 * i, (0, 0, 0)), W, H, tex) for i in range(12)]   # 2.6 px of turn a frame
    views, obs = track_views(grays, step_px=10.0, max_views=20)
    assert views[0] == 0 and 3 <= len(views) <= 4 and all(b - a in (4, 5) for a, b in zip(views, views[1:]))
    assert obs.shape[0] == len(views) and obs.shape[1] > 100
    seen = ~np.isnan(obs[..., 0])
    assert seen.sum(0).min() >= 2                                # every track is seen in two views or more


@pytest.mark.slow
def test_focal_estimate_on_a_generator_scene_with_a_40_degree_lens(tmp_path):
    """The same target on the scene generator's room (a walker and a moved box, its own textures and noise),
    read the way the track stage reads it: within 3% and trusted."""
    from dlrecon.scenes import write_scene

    write_scene(tmp_path / "scene", "moved_box", W, H, 24, 15.0, seed=21, video=False, workers=1, fov_deg=40.0)
    names = [line.split()[1] for line in (tmp_path / "scene" / "rgb.txt").read_text().splitlines()
             if not line.startswith("#")]
    imgs = [cv2.imread(str(tmp_path / "scene" / n))[..., ::-1].copy() for n in names]
    tr = Tracker(TrackConfig(), TrackInputs(len(imgs), np.arange(len(imgs)) / 15.0, GUESS, lambda i: imgs[i]))
    assert tr.focal["trusted"] and abs(tr.focal["estimate"] / F40 - 1) < 0.03

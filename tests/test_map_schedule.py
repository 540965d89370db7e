"""Coarse to fine (map.fine_scale, Mapper.fine_pass) and per-keyframe exposure (map.exposure), issue 22."""

import math

import cv2
import numpy as np
import pytest
import torch

from dlrecon.config import Config, apply_overrides
from dlrecon.gaussians.densify import DensifyRule, GradientStats, densify_and_prune
from dlrecon.gaussians.model import GaussianMap
from dlrecon.geometry.camera import Intrinsics
from dlrecon.mapping.keyframes import Keyframe, MapInputs
from dlrecon.mapping.mapper import Mapper
from dlrecon.mapping.seeding import seed_gaussians, seed_mask

W, H = 48, 36
INTR = Intrinsics(40.0, 40.0, (W - 1) / 2, (H - 1) / 2, W, H)


def _wall(x_shift: float) -> np.ndarray:
    """[H, W, 3] in [0.1, 0.8]: a wall at 2 m seen from x = x_shift, with stripes 2 working pixels wide (what half
    the resolution cannot hold) over a smooth ramp."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    x = (u - INTR.cx) / INTR.fx * 2.0 + x_shift  # world metres on the wall
    stripes = (np.floor(x / 0.1 + 1e-6) % 2) * 0.3
    ramp = 0.1 + 0.3 * v / H + 0.1 * u / W
    return np.clip(np.stack([ramp + stripes, ramp + 0.5 * stripes, 0.8 - ramp], -1), 0.1, 0.8).astype(np.float32)


def _keyframes(scale: float, gains=(1.0, 1.0), offsets=(0.0, 0.0)) -> MapInputs:
    """Two views of the wall from camera positions 5 cm apart, at `scale` x 48x36 (area-downsampled); view k's
    colours are gains[k] * wall + offsets[k] (its exposure)."""
    w, h = round(W * scale), round(H * scale)
    kfs = []
    for k in range(2):
        c2w = np.eye(4)
        c2w[0, 3] = 0.05 * k
        img = _wall(0.05 * k)
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA) if scale != 1.0 else img
        rgb = torch.from_numpy(np.clip(gains[k] * img + offsets[k], 0, 1).astype(np.float32))
        kfs.append(Keyframe(k, 4 * k, c2w, rgb, torch.full((h, w), 2.0), torch.full((h, w), 0.05),
                            torch.zeros(h, w, dtype=torch.int64), np.zeros((H, W), np.float32),
                            np.zeros((H, W), np.int64)))
    return MapInputs(kfs, INTR, INTR.scaled(w, h), "ingest", True)


def _psnr(m: Mapper, inputs: MapInputs) -> float:
    """Mean PSNR of the map rendered at each keyframe of `inputs` (their resolution) against its colours."""
    vals = []
    for kf in inputs.keyframes:
        out = m.render(kf, intr=inputs.map_intrinsics)
        mse = float(((out.color.clamp(0, 1) - kf.rgb) ** 2).mean())
        vals.append(-10 * math.log10(max(mse, 1e-12)))
    return float(np.mean(vals))


def _run(overrides: list[str], fine: bool) -> tuple[Mapper, MapInputs]:
    cfg = apply_overrides(Config(), ["map.max_iters=5", "map.min_iters=5", "map.final_iters=30", "map.fine_iters=30",
                                     "map.hidden_margin=0", "map.free_space_margin=0", "map.see_through=0",
                                     "map.static_min_opacity=0", "map.seed_stride=1", *overrides]).map
    working = _keyframes(1.0)
    m = Mapper(_keyframes(0.5), cfg, fine=working if fine else None)
    m.run()
    return m, working


def test_fine_pass_ends_at_the_working_resolution_and_fits_it_better():
    coarse, working = _run(["map.fine_scale=1.0"], fine=False)
    fine, _ = _run(["map.fine_scale=1.0"], fine=True)
    tags = [x["keyframe"] for x in fine.result.losses]
    assert tags.count("fine") == 30 and "fine" not in [x["keyframe"] for x in coarse.result.losses]
    assert tags.index("fine") > max(i for i, t in enumerate(tags) if t == "final")  # after the coarse final pass
    assert (fine.intr.width, fine.intr.height) == (W, H) and (coarse.intr.width, coarse.intr.height) == (W // 2, H // 2)
    assert fine.inputs is not coarse.inputs and fine.inputs.keyframes[0].rgb.shape == (H, W, 3)
    fine_losses = [x["loss"] for x in fine.result.losses if x["keyframe"] == "fine"]
    assert np.mean(fine_losses[-5:]) < np.mean(fine_losses[:5])  # the pass lowers the working-resolution loss
    p_coarse, p_fine = _psnr(coarse, working), _psnr(fine, working)
    assert p_fine > p_coarse + 1.0, (p_coarse, p_fine)  # the stripes are 2 px wide: only the fine pass can hold them


def test_default_schedule_is_the_gated_fine_pass_and_needs_the_fine_keyframes():
    cfg = Config().map
    assert (cfg.fine_scale, cfg.final_iters, cfg.densify_max_prob) == (1.0, 0, 0.5) and not cfg.exposure
    m, _ = _run([], fine=False)
    assert "fine" not in {x["keyframe"] for x in m.result.losses} and "fine_seconds" not in m.result.stats


@pytest.mark.slow  # 300 steps on two views: about 30 s on a loaded 2-core machine
def test_exposure_affine_recovers_a_known_gain_and_offset():
    """View 1 is view 0 with gain 0.7 and offset 0.1: its affine finds them and the map keeps view 0's colours;
    without map.exposure the map's colours average the two exposures."""
    inputs = _keyframes(1.0, gains=(1.0, 0.7), offsets=(0.0, 0.1))

    def fit(exposure: bool) -> Mapper:
        cfg = apply_overrides(Config(), [f"map.exposure={str(exposure).lower()}", "map.densify_every=1000",
                                         "map.lr_exposure=0.01", "map.see_through=0"]).map
        m = Mapper(inputs, cfg)
        kf = inputs.keyframes[0]
        m.gmap.add(**seed_gaussians(kf, INTR, seed_mask(kf, None, None, 1, 0.5, 0.9, set()), 1, 0.9))
        m.optimise(inputs.keyframes, 300, 300, 0)
        return m

    m = fit(True)
    assert set(m.exposure) == {1}  # keyframe 0 is the reference: no affine of its own
    gain, offset = m.exposure[1].detach().numpy()
    np.testing.assert_allclose(gain, 0.7, atol=0.06)
    np.testing.assert_allclose(offset, 0.1, atol=0.04)
    table = m.exposure_table()
    assert list(table) == ["1"] and np.allclose(table["1"], m.exposure[1].detach().numpy(), atol=1e-4)
    with_exp = _psnr(m, MapInputs(inputs.keyframes[:1], INTR, INTR, "ingest", True))
    without = _psnr(fit(False), MapInputs(inputs.keyframes[:1], INTR, INTR, "ingest", True))
    assert with_exp > without + 3.0, (with_exp, without)  # the map renders keyframe 0's exposure


def test_saved_exposure_continues():
    cfg = apply_overrides(Config(), ["map.exposure=true"]).map
    m = Mapper(_keyframes(1.0), cfg)
    m.set_exposure({"1": [[0.5, 0.6, 0.7], [0.1, 0.2, 0.3]]})
    kf = m.inputs.keyframes[1]
    out = m.exposed(kf, torch.ones(2, 2, 3))
    torch.testing.assert_close(out[0, 0], torch.tensor([0.6, 0.8, 1.0]))
    torch.testing.assert_close(m.exposed(m.inputs.keyframes[0], torch.ones(2, 2, 3)), torch.ones(2, 2, 3))  # reference


def test_blocked_gaussians_are_not_densified():
    """Two Gaussians with the same large screen-space gradient: the one a render blocked is neither cloned nor
    split, the other is."""
    gmap = GaussianMap({k: 0.01 for k in ("means", "log_scales", "quats", "opacity_logits", "colors")})
    gmap.add(means=torch.tensor([[0.0, 0.0, 2.0], [0.5, 0.0, 2.0]]), log_scales=torch.full((2, 3), -6.0),
             quats=torch.tensor([[1.0, 0, 0, 0]] * 2), opacity_logits=torch.zeros(2), colors=torch.full((2, 3), 0.5),
             prob=torch.zeros(2), label=torch.zeros(2, dtype=torch.int32), created_kf=torch.zeros(2, dtype=torch.int32))
    stats = GradientStats(2)
    stats.add(torch.ones(2, 2), torch.tensor([True, True]), W, H, blocked=torch.tensor([False, True]))
    rule = DensifyRule(grad_threshold=1e-4, dense_extent=0.01, min_opacity=0.005, max_scale=1.0, max_gaussians=100)
    counts = densify_and_prune(gmap, stats, rule)
    assert counts["cloned"] == 1 and counts["split"] == 0 and len(gmap) == 3
    assert int((gmap.params["means"][:, 0] > 0.25).sum()) == 1  # the blocked one, alone


def _striped_half_moving(p_left: float) -> MapInputs:
    """The two working-resolution views of the wall, with P_k = p_left where the wall's x < 0 (the left part)."""
    inputs = _keyframes(1.0)
    u = torch.arange(W).float()
    for kf in inputs.keyframes:
        x = (u - INTR.cx) / INTR.fx * 2.0 + kf.c2w[0, 3]
        kf.prob[:, x < 0] = p_left
    return inputs


def _grown_left_right(densify_max_prob: float) -> tuple[tuple[int, int], tuple[int, int]]:
    """(left, right) Gaussian counts (centres at x < -0.05 / > 0.1) before and after a resampled pass of 30
    iterations, densifying in its first 20, with map.densify_max_prob."""
    inputs = _striped_half_moving(0.4)
    cfg = apply_overrides(Config(), [f"map.densify_max_prob={densify_max_prob}", "map.see_through=0"]).map
    m = Mapper(inputs, cfg)
    for kf in inputs.keyframes:
        m.gmap.add(**seed_gaussians(kf, INTR, seed_mask(kf, None, None, 3, 0.5, 0.9, set()), 3, 0.5))

    def counts() -> tuple[int, int]:
        x = m.gmap.params["means"][:, 0]
        return int((x < -0.05).sum()), int((x > 0.1).sum())

    before = counts()
    m.optimise(inputs.keyframes, 30, 30, "fine", densify_until=20, resample=True)
    return before, counts()


def test_passes_after_the_clean_up_densify_off_moving_pixels():
    """With map.densify_max_prob=0.3, no Gaussian on the part of the wall whose P_k (0.4) exceeds it grows; the
    static part densifies as without the gate (1.0, the default), which grows both parts."""
    (left0, right0), (left_off, right_off) = _grown_left_right(1.0)
    _, (left_on, right_on) = _grown_left_right(0.3)
    assert left_off > left0 and right_off > right0, (left0, left_off, right0, right_off)  # both parts need detail
    assert left_on <= left0, (left0, left_on)  # pruned at most, never grown
    assert right_on > right0, (right0, right_on)

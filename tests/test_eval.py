"""Evaluation matches evo (ATE, association, RPE) and known values (PSNR, SSIM)."""

import json

import cv2
import numpy as np
import pytest
import torch
from evo.core import metrics, sync
from evo.core.trajectory import PoseTrajectory3D
from pytorch_msssim import ssim as ms_ssim
from scipy.spatial.transform import Rotation

from dlrecon.errors import DlreconError
from dlrecon.eval import associate, ate, evaluate_run, lpips, plot_trajectory, psnr, rpe, ssim
from dlrecon.eval.renders import render_run, render_run_alpha
from dlrecon.io.tum import poses_to_tum, read_trajectory, write_trajectory


def make_gt(n=80, seed=0):
    t = np.linspace(0, 1, n)
    pos = np.stack([2 * np.cos(3 * t), 1.5 * np.sin(3 * t), 1.4 + 0.2 * np.sin(7 * t)], 1)
    rot = Rotation.from_euler("zyx", np.stack([2 * t, 0.3 * np.sin(5 * t), 0.2 * t], 1)).as_matrix()
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3], poses[:, :3, 3] = rot, pos
    return 1.0 + np.arange(n) / 15.0, poses


def make_est(gt, stamps, scale, seed=1):
    rng = np.random.default_rng(seed)
    S = np.eye(4)
    S[:3, :3] = Rotation.from_euler("xyz", [0.3, -0.5, 1.1]).as_matrix()
    S[:3, 3] = [0.4, -2.0, 0.7]
    est = np.linalg.inv(S)[None] @ gt
    est[:, :3, 3] *= scale
    est[:, :3, 3] += rng.normal(0, 0.01, est[:, :3, 3].shape)
    est[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.01, (len(est), 3))).as_matrix() @ est[:, :3, :3]
    keep = np.ones(len(est), bool)
    keep[rng.choice(len(est), 12, replace=False)] = False  # partly missing
    est_stamps = stamps + rng.uniform(-0.004, 0.004, len(stamps))
    return est_stamps[keep], est[keep]


def evo_traj(stamps, poses):
    tum = poses_to_tum(poses)
    return PoseTrajectory3D(positions_xyz=tum[:, :3], orientations_quat_wxyz=tum[:, [6, 3, 4, 5]], timestamps=stamps)


@pytest.mark.parametrize("mode,scale", [("se3", 1.0), ("sim3", 0.37)])
def test_ate_equals_evo(mode, scale):
    stamps, gt = make_gt()
    est_stamps, est = make_est(gt, stamps, scale)
    ref_e, est_e = sync.associate_trajectories(evo_traj(stamps, gt), evo_traj(est_stamps, est), max_diff=0.02)
    est_e.align(ref_e, correct_scale=(mode == "sim3"))
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref_e, est_e))
    ev = ape.get_all_statistics()

    ig, ie = associate(stamps, est_stamps, 0.02)
    np.testing.assert_allclose(stamps[ig], ref_e.timestamps)
    ours = ate(gt[ig], est[ie], mode)
    for key in ("rmse", "mean", "median", "std", "max", "min"):
        assert ours[key] == pytest.approx(ev[key], abs=1e-6), key
    if mode == "sim3":
        assert ours["scale"] == pytest.approx(1 / scale, rel=0.05)
    else:
        assert ours["rmse"] < 0.03


@pytest.mark.parametrize("relation,key", [(metrics.PoseRelation.translation_part, "trans"),
                                          (metrics.PoseRelation.rotation_angle_deg, "rot")])
def test_rpe_equals_evo(relation, key):
    stamps, gt = make_gt()
    est_stamps, est = make_est(gt, stamps, 1.0)
    ig, ie = associate(stamps, est_stamps, 0.02)
    r = metrics.RPE(relation, delta=3, delta_unit=metrics.Unit.frames, all_pairs=True)
    r.process_data((evo_traj(stamps[ig], gt[ig]), evo_traj(est_stamps[ie], est[ie])))
    ev = r.get_all_statistics()
    ours = rpe(gt[ig], est[ie], delta=3)[key]
    for k in ("rmse", "mean", "median", "std", "max"):
        assert ours[k] == pytest.approx(ev[k], abs=1e-6), k


def test_associate_one_to_one():
    a = np.array([0.0, 0.01, 0.1, 0.5])
    b = np.array([0.005, 0.09, 0.3])
    ia, ib = associate(a, b, 0.02)
    assert ia.tolist() == [0, 2] and ib.tolist() == [0, 1]  # 0.01 loses 0.005 to the closer 0.0


def test_tum_round_trip(tmp_path):
    stamps, gt = make_gt(10)
    write_trajectory(tmp_path / "t.txt", stamps, gt)
    s2, p2 = read_trajectory(tmp_path / "t.txt")
    np.testing.assert_allclose(s2, stamps, atol=1e-6)
    np.testing.assert_allclose(p2, gt, atol=1e-8)


def test_psnr_known_values():
    a = np.full((20, 30, 3), 0.5)
    assert psnr(a, a + 0.1) == pytest.approx(20.0)
    assert psnr(a, a) == float("inf")
    b = a.copy()
    b[:10] += 0.01  # 40 dB on the top half
    mask = np.zeros((20, 30), bool)
    mask[:10] = True
    assert psnr(a, b, mask) == pytest.approx(40.0)
    assert psnr((a * 255).astype(np.uint8), (a * 255).astype(np.uint8) + 10) == pytest.approx(20 * np.log10(25.5))


def test_ssim_known_values():
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.random((48, 64, 3)), (0, 0), 2.0)
    noisy = np.clip(img + rng.normal(0, 0.05, img.shape), 0, 1)
    assert ssim(img, img) == pytest.approx(1.0, abs=1e-6)
    s = ssim(img, noisy)
    assert 0.0 < s < 0.99
    ref = ms_ssim(torch.tensor(img).permute(2, 0, 1)[None].float(), torch.tensor(noisy).permute(2, 0, 1)[None].float(),
                  data_range=1.0)
    assert s == pytest.approx(float(ref), abs=1e-6)


def test_lpips_refuses_without_weights():
    with pytest.raises(DlreconError, match="--lpips-weights"):
        lpips(np.zeros((8, 8, 3)), np.zeros((8, 8, 3)))


def _write_rgb(path, img):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))


def test_evaluate_run(tmp_path):
    stamps, gt = make_gt(30)
    run = tmp_path / "run"
    (run / "ingest").mkdir(parents=True)
    (run / "track").mkdir()
    np.savez(run / "ingest/gt_poses.npz", poses=gt, valid=np.ones(30, bool), timestamps=stamps)
    est = gt.copy()
    est[:, :3, 3] *= 2.0
    np.savez(run / "track/poses.npz", poses=est, timestamps=stamps, keyframes=np.arange(0, 30, 5), metric=False)
    rng = np.random.default_rng(0)
    renders = {}
    for i in range(3):
        clean = (rng.random((24, 32, 3)) * 200).astype(np.uint8)
        frame = clean.copy()
        frame[5:10, 5:10] = 255  # a mover
        labels = np.full((24, 32), 1, np.uint16)
        labels[5:10, 5:10] = 2
        _write_rgb(run / f"ingest/frames/{i:06d}.png", frame)
        _write_rgb(run / f"ingest/clean/{i:06d}.png", clean)
        (run / "ingest/labels").mkdir(exist_ok=True)
        cv2.imwrite(str(run / f"ingest/labels/{i:06d}.png"), labels)
        render = clean.copy()
        render[4:11, 4:11] = np.clip(render[4:11, 4:11].astype(int) + 20, 0, 255)  # artefact where the mover was
        renders[i] = render
    (run / "ingest/objects.json").write_text(json.dumps({"1": {"class": "wall", "motion": "static"},
                                                          "2": {"class": "person", "motion": "moving"}}))
    res = evaluate_run(run, renders=renders)
    assert res["alignment"] == "sim3" and res["ate_rmse_m"] < 1e-9 and res["sim3_scale"] == pytest.approx(0.5)
    assert res["clean_psnr_moving_db"] < res["clean_psnr_db"] < float("inf")
    assert {"psnr_db", "ssim", "ate_std_m"} <= set(res)
    (run / "ingest/depth").mkdir()
    np.save(run / "ingest/depth/000000.npy", np.ones((24, 32), np.float32))
    assert evaluate_run(run)["alignment"] == "sim3"  # depth in ingest, but the track says up to scale
    np.savez(run / "track/poses.npz", poses=est, timestamps=stamps, keyframes=np.arange(0, 30, 5), metric=True)
    res2 = evaluate_run(run)  # metric track: rigid alignment; no renders: no image metrics
    assert res2["alignment"] == "se3" and res2["ate_rmse_m"] > 0.1 and "psnr_db" not in res2


def test_plot_trajectory(tmp_path):
    _, gt = make_gt(20)
    out = plot_trajectory(gt, gt, tmp_path / "plot.png")
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 100


def test_eval_command_reports_evos_ate(tmp_path, cli):
    """`dlrecon eval` on a run whose trajectory is ground truth plus known noise reports evo's ATE."""
    from conftest import write_tum_folder

    stamps, gt = make_gt(n=30)
    scene = write_tum_folder(tmp_path / "scene", n=30, with_depth=False, with_gt=False)
    lines = (scene / "rgb.txt").read_text().splitlines()
    stamps = np.array([float(l.split()[0]) for l in lines if not l.startswith("#")])
    write_trajectory(scene / "groundtruth.txt", stamps, gt)
    run = tmp_path / "run"
    cli("process", scene, "-o", run, "--until", "ingest", check=0)
    est_stamps, est = make_est(gt, stamps, scale=0.5)
    (run / "track").mkdir()
    np.savez(run / "track" / "poses.npz", poses=est, timestamps=est_stamps, keyframes=np.arange(3), metric=False)
    out = cli("eval", run, check=0)
    result = json.loads((run / "eval.json").read_text())
    assert result["alignment"] == "sim3"
    t_ref, t_est = sync.associate_trajectories(evo_traj(stamps, gt), evo_traj(est_stamps, est), max_diff=0.02)
    t_est.align(t_ref, correct_scale=True)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((t_ref, t_est))
    assert result["ate_rmse_m"] == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), abs=1e-6)
    assert result["ate_std_m"] == pytest.approx(ape.get_statistic(metrics.StatisticsType.std), abs=1e-6)
    assert "ATE RMSE" in out.stdout and (run / "eval_trajectory.png").stat().st_size > 1000


def test_eval_command_errors(tmp_path, cli, video):
    run = tmp_path / "run"
    cli("process", video, "-o", run, "--until", "ingest", check=0)
    out = cli("eval", run)
    assert out.returncode == 2 and "nothing to evaluate" in out.stderr and "Traceback" not in out.stderr
    out = cli("eval", run, "--gt", tmp_path / "nowhere")
    assert out.returncode == 2 and "ground-truth folder not found" in out.stderr


def test_eval_shifts_a_videos_timestamps_onto_the_ground_truth(tmp_path, cli):
    from conftest import write_video

    video = write_video(tmp_path / "v.mp4", 30, fps=15.0)
    run = tmp_path / "run"
    cli("process", video, "-o", run, "--until", "ingest", check=0)
    stamps, gt = make_gt(n=30)  # ground truth stamped from 1.0 s at 15 Hz
    gt_dir = tmp_path / "gt"
    gt_dir.mkdir()
    write_trajectory(gt_dir / "groundtruth.txt", stamps, gt)
    (run / "track").mkdir()
    np.savez(run / "track" / "poses.npz", poses=gt, timestamps=np.arange(30) / 15.0, keyframes=np.arange(3), metric=True)
    cli("eval", run, "--gt", gt_dir, check=0)
    result = json.loads((run / "eval.json").read_text())
    assert result["ate_pairs"] == 30 and result["ate_rmse_m"] < 1e-9  # frame i pairs with ground-truth pose i
    cli("eval", run, "--gt", gt_dir, "--offset", "0", check=0)
    assert json.loads((run / "eval.json").read_text())["ate_rmse_m"] > 0.01  # unshifted pairs are wrong


def _wall_map(path, rgb):
    """A flat wall of opaque Gaussians at z = 2 in front of the identity camera, one colour, npz layout."""
    ys, xs = np.meshgrid(np.linspace(-1.2, 1.2, 25), np.linspace(-1.6, 1.6, 33), indexing="ij")
    n = xs.size
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, means=np.stack([xs.ravel(), ys.ravel(), np.full(n, 2.0)], 1).astype(np.float32),
             log_scales=np.full((n, 3), np.log(0.08), np.float32), quats=np.tile([1.0, 0, 0, 0], (n, 1)).astype(np.float32),
             opacity_logits=np.full(n, 6.0, np.float32), colors=np.tile(rgb, (n, 1)).astype(np.float32),
             prob=np.zeros(n, np.float32), label=np.zeros(n, np.int32), created_kf=np.zeros(n, np.int32))


def _run_with_frames(tmp_path, n=3, stamps=None):
    """A run folder with ingest (frames, intrinsics, timestamps) and track poses (identity), 32x24."""
    run = tmp_path / "run"
    (run / "ingest" / "frames").mkdir(parents=True)
    (run / "track").mkdir()
    stamps = np.arange(n) / 15.0 if stamps is None else np.asarray(stamps)
    (run / "ingest" / "frames.json").write_text(json.dumps({"count": n, "width": 32, "height": 24,
                                                            "timestamps": stamps.tolist(), "names": [""] * n}))
    (run / "ingest" / "intrinsics.json").write_text(json.dumps({"fx": 20.0, "fy": 20.0, "cx": 15.5, "cy": 11.5,
                                                                "width": 32, "height": 24}))
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * 1e-3  # a tiny sideways path (alignment needs distinct positions)
    poses[:, 1, 3] = (np.arange(n) % 2) * 1e-3
    np.savez(run / "track" / "poses.npz", poses=poses, timestamps=stamps, keyframes=np.arange(n), metric=False)
    return run


def test_eval_scores_the_exported_map_not_map_renders(tmp_path):
    run = _run_with_frames(tmp_path)
    green = np.zeros((24, 32, 3), np.uint8)
    green[..., 1] = 200
    for i in range(3):
        _write_rgb(run / f"ingest/frames/{i:06d}.png", green)
        _write_rgb(run / f"map/renders/{i:06d}.png", green)  # a perfect render that is not the user's map
    _write_rgb(run / "ingest/clean/000000.png", green)
    _wall_map(run / "map" / "gaussians.npz", [0.8, 0.0, 0.0])  # the map: red
    _wall_map(run / "refine" / "gaussians.npz", [0.0, 200 / 255, 0.0])  # refined: green, what export writes
    res = evaluate_run(run)
    assert res["map"] == "refine/gaussians.npz" and res["psnr_db"] > 35 and res["rendered_frames"] == 1
    (run / "refine" / "gaussians.npz").unlink()
    res = evaluate_run(run)
    assert res["map"] == "map/gaussians.npz" and res["psnr_db"] < 10


def test_clean_plates_are_found_by_the_names_in_rgb_txt(tmp_path):
    stamps = [1305031102.175304, 1305031102.211214, 1305031102.243211]
    run = _run_with_frames(tmp_path, stamps=np.array(stamps) - stamps[0])  # a video: stamped from 0
    grey = np.full((24, 32, 3), 120, np.uint8)
    for i in range(3):
        _write_rgb(run / f"ingest/frames/{i:06d}.png", grey)
    _wall_map(run / "map" / "gaussians.npz", [120 / 255] * 3)
    gt = tmp_path / "gt"
    (gt / "clean").mkdir(parents=True)
    (gt / "rgb.txt").write_text("# color images\n" + "".join(f"{t:.6f} rgb/{t:.6f}.png\n" for t in stamps))
    write_trajectory(gt / "groundtruth.txt", np.array(stamps), np.load(run / "track" / "poses.npz")["poses"])
    for t in stamps[:2]:
        _write_rgb(gt / "clean" / f"{t:.6f}.png", grey)  # TUM layout: named by timestamp; the third is missing
    res = evaluate_run(run, gt_dir=gt, time_offset=stamps[0])
    assert res["rendered_frames"] == 2 and res["clean_psnr_db"] > 35 and "clean_plates_note" not in res
    res = evaluate_run(run, gt_dir=gt, time_offset=0.0)  # unshifted: no frame pairs with an rgb.txt line
    assert "clean_psnr_db" not in res and "exists but none" in res["clean_plates_note"]


def test_render_run_alpha_is_opaque_on_the_wall_and_empty_behind_the_camera(tmp_path):
    run = _run_with_frames(tmp_path, n=1)
    _wall_map(run / "refine" / "gaussians.npz", [0.0, 0.5, 0.0])
    (color, alpha), plain = render_run_alpha(run)[0], render_run(run)[0]
    assert np.array_equal(color, plain)  # the same render as eval scores
    assert alpha.shape == (24, 32) and alpha[12, 16] > 0.95
    g = dict(np.load(run / "refine" / "gaussians.npz"))
    g["means"][:, 2] = -2.0  # the wall moved behind the camera: nothing in view
    np.savez(run / "refine" / "gaussians.npz", **g)
    assert float(render_run_alpha(run)[0][1].max()) < 1e-3

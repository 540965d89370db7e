"""Evaluation: trajectory accuracy (ATE / RPE after SE(3) or Sim(3) alignment), rendering metrics
(PSNR, SSIM; LPIPS only with user weights) and clean-plate metrics for generated scenes."""

from dlrecon.eval.image import lpips, moving_mask, psnr, ssim
from dlrecon.eval.report import evaluate_run, plot_trajectory
from dlrecon.eval.trajectory import align, associate, ate, rpe, umeyama

__all__ = ["associate", "umeyama", "align", "ate", "rpe", "psnr", "ssim", "lpips", "moving_mask",
           "evaluate_run", "plot_trajectory"]

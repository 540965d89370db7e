"""Rendering metrics: PSNR, SSIM (pytorch-msssim), LPIPS (only with user weights), clean-plate PSNR.

Images are float in [0, 1] or uint8, [H, W, 3] (or [H, W]); masks are bool [H, W].
"""

from __future__ import annotations

import numpy as np
import torch
from pytorch_msssim import ssim as _ms_ssim

from dlrecon.errors import DlreconError


def as_float(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.dtype == np.uint8:
        return img.astype(np.float64) / 255.0
    return img.astype(np.float64)


def mse(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean squared error over all pixels (and channels), or over mask [H, W] only (nan if empty)."""
    a, b = as_float(a), as_float(b)
    assert a.shape == b.shape, f"image shapes differ: {a.shape} vs {b.shape}"
    sq = (a - b) ** 2
    if mask is None:
        return float(sq.mean())
    mask = np.asarray(mask, bool)
    assert mask.shape == a.shape[:2], f"mask must be [H, W] = {a.shape[:2]}, got {mask.shape}"
    return float(sq[mask].mean()) if mask.any() else float("nan")


def psnr_from_mse(m: float, max_val: float = 1.0) -> float:
    if np.isnan(m):
        return float("nan")
    return float("inf") if m == 0 else float(10.0 * np.log10(max_val ** 2 / m))


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """PSNR in dB of images in [0, 1] (uint8 is scaled), optionally over mask [H, W]."""
    return psnr_from_mse(mse(a, b, mask))


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """Mean SSIM (gaussian window 11, sigma 1.5, K = 0.01, 0.03) of two [H, W, 3] or [H, W] images."""
    a, b = as_float(a), as_float(b)
    assert a.shape == b.shape, f"image shapes differ: {a.shape} vs {b.shape}"
    if a.ndim == 2:
        a, b = a[..., None], b[..., None]
    ta = torch.from_numpy(a).permute(2, 0, 1)[None].float()
    tb = torch.from_numpy(b).permute(2, 0, 1)[None].float()
    return float(_ms_ssim(ta, tb, data_range=1.0, size_average=True))


def lpips(a: np.ndarray, b: np.ndarray, weights: str | None = None) -> float:
    """LPIPS needs a pretrained backbone that cannot be downloaded here; it runs only from
    user-supplied weights, and that adapter does not exist yet: this never returns a made-up number."""
    if weights is None:
        raise DlreconError("LPIPS needs pretrained network weights: pass them with --lpips-weights PATH "
                           "(not bundled, and dlrecon never downloads them)")
    raise DlreconError(f"LPIPS from user weights ({weights}) is not implemented yet; "
                       "drop the --lpips-weights option to evaluate PSNR and SSIM only")


def moving_mask(labels: np.ndarray, dynamic_ids, dilate_px: int = 1) -> np.ndarray:
    """Pixels where a moving/moved object is in this frame: its ids in the label map [H, W],
    grown by dilate_px so anti-aliased borders (mixed colours) count as covered. -> bool [H, W]."""
    import cv2

    mask = np.isin(labels, np.asarray(list(dynamic_ids), labels.dtype))
    if dilate_px > 0 and mask.any():
        k = np.ones((2 * dilate_px + 1, 2 * dilate_px + 1), np.uint8)
        mask = cv2.dilate(mask.astype(np.uint8), k) > 0
    return mask


def difference_mask(frame: np.ndarray, clean: np.ndarray, threshold: float = 12.0 / 255.0) -> np.ndarray:
    """Fallback when no labels exist: pixels where the frame differs from its clean plate by more than
    threshold in any channel (the generator puts the same noise on both). -> bool [H, W]."""
    return np.abs(as_float(frame) - as_float(clean)).max(axis=-1) > threshold

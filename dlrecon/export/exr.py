"""Per-keyframe EXR files that hold the method's maps in one place (float32 [H, W] channels).

Channels: `R`, `G`, `B` the map's render at the keyframe, in linear light (so that the file opens
as a picture in any EXR viewer or compositor, which show R, G, B by default); `P` the pixel-level
probability P_k (track); `P_post` the fused probability (map feedback); `Z` the rendered depth of
the map (camera z, map units, 0 where the map covers less than the opacity threshold; compositors
take a channel named Z for depth); `opacity` the rendered opacity. The opacity is not called `A`:
compositors read `A` as the alpha of R, G, B and would premultiply or key with it. A channel whose
source is missing is left out.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from dlrecon.io.exr import write_exr


def srgb_to_linear(rgb: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear light (the IEC 61966-2-1 curve)."""
    c = np.clip(np.asarray(rgb, np.float32), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def write_keyframe_exr(path: Path, prob: Optional[np.ndarray], prob_post: Optional[np.ndarray],
                       depth: Optional[np.ndarray], alpha: Optional[np.ndarray] = None,
                       color: Optional[np.ndarray] = None) -> list[str]:
    """Write the given planes [H, W] (and `color` [H, W, 3] sRGB in [0, 1]) to `path`; returns the channels written."""
    channels: dict[str, np.ndarray] = {}
    if color is not None:
        linear = srgb_to_linear(color)
        channels.update(R=linear[..., 0], G=linear[..., 1], B=linear[..., 2])
    channels.update({name: plane for name, plane in (("P", prob), ("P_post", prob_post), ("Z", depth),
                                                     ("opacity", alpha)) if plane is not None})
    write_exr(path, channels)
    return list(channels)

"""Per-keyframe EXR files that hold the method's maps in one place (float32 [H, W] channels).

Channels: `P` the pixel-level probability P_k (track), `P_post` the fused
probability (map feedback), `Z` the rendered depth of the map (camera z, map
units, 0 where the map covers less than the opacity threshold) and `A` the
rendered opacity. A channel whose source is missing is left out.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from dlrecon.io.exr import write_exr


def write_keyframe_exr(path: Path, prob: Optional[np.ndarray], prob_post: Optional[np.ndarray],
                       depth: Optional[np.ndarray], alpha: Optional[np.ndarray] = None) -> list[str]:
    """Write the given planes [H, W] to `path`; returns the channel names written."""
    channels = {name: plane for name, plane in (("P", prob), ("P_post", prob_post), ("Z", depth), ("A", alpha))
                if plane is not None}
    write_exr(path, channels)
    return list(channels)

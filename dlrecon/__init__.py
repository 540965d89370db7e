"""dlrecon: offline reconstruction of dynamic scenes with dual-level dynamic probability (DL-SLAM)."""

import os as _os

# Torch's OpenMP threads spin ("active" wait) between parallel regions; Open3D's TSDF integration and the
# C++ rasterizer share that runtime, and on a 2-core machine the spinning threads starved them (one TSDF
# integration took 1.2 s instead of 0.03 s after a 2-thread torch call). libgomp reads this when it is
# loaded, so it must be set before torch is imported; a value the user set wins.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"

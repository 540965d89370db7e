"""dlrecon: offline reconstruction of dynamic scenes with dual-level dynamic probability (DL-SLAM)."""

__version__ = "0.1.0"

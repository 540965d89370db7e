"""Optical flow plug-ins (OpenCV DIS by default) with forward-backward confidence."""

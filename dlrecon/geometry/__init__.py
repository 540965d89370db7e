"""Geometry: SE(3), pinhole cameras and projection, epipolar geometry."""

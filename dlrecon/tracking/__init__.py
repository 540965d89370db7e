"""Tracking: keyframe selection, the keyframe graph, dense bundle adjustment, the trajectory filler."""

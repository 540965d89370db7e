"""Mapping: keyframe inputs, seeding, the window optimiser, object-level pruning and the feedback loop."""

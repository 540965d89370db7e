"""Dynamic probability: pixel level (chi-square of epipolar errors, object aggregation)."""

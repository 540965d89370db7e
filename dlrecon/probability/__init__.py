"""Dynamic probability: pixel level (chi-square of epipolar errors, object aggregation), object level and Bayesian fusion."""

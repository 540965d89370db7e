"""Dynamic probability: pixel level (track) and object level, Bayesian fusion (map)."""

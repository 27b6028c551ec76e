"""The constrained particle filter process: the Bayesian baseline of §II-C (Alg. 1)."""

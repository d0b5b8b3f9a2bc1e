"""After training: observations, post-optimisation, the evaluator, the ablation and one-photo reconstruction."""

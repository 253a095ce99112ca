"""Trajectory predictors behind one interface: GKAE, the paper's recurrent baselines,
physical baselines (constant velocity, constant turn rate) and the evaluation-only oracle."""

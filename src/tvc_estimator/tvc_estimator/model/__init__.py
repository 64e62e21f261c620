"""The models the estimator and the diagnosis simulate: the in-process closed loop (the same
plant and controller cores as the nodes), its linear frequency-domain twin, the rigid axis, and
the model report."""

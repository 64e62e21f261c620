"""Mismatch diagnosis: where a model and recordings disagree, what physics is missing, and
the augmented model that fixes it (``tvc-diagnose``).

Modules
-------
residuals  re-simulation under recorded inputs, subsystem relations
           (equation errors from measured signals), NRMSE, localisation by subsystem /
           window / regime / band, whiteness, cross-correlation, spectra.
library    the candidate effects: plant fields, parameter bounds, what they explain, contract
           names and units.
fit        fitting an effect (with re-estimated linear parameters) on held-in blocks, with
           ci95 from the Jacobian (inflated for coloured residuals) or a profile.
select     held-out blocks, greedy forward selection (two effects and more), verdict.
report     the contract JSON, before/after plots, the updated parameters YAML.
generator  seeded benchmark recordings with hidden effects; labels in a separate file.

Everything is pure Python (numpy/scipy); nothing imports rclpy. Recordings are read by
:func:`tvc_estimator.recording.reader.load_recording` with ``time_base="grid", gaps="hold"``
(:data:`tvc_estimator.diagnosis.residuals.READ_OPTIONS`).
"""

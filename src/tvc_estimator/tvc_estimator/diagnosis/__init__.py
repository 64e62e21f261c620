"""Mismatch diagnosis: where a model and recordings disagree, what physics is missing, and
the augmented model that fixes it (``tvc-diagnose``).

Modules
-------
residuals  recordings I/O, re-simulation under recorded inputs, subsystem relations
           (equation errors from measured signals), NRMSE, localisation by subsystem /
           window / regime / band, whiteness, cross-correlation, spectra.
library    the candidate effects: plant fields, parameter bounds, what they explain, contract
           names and units.
fit        fitting an effect (with re-estimated linear parameters) on held-in blocks, with
           ci95 from the Jacobian (inflated for coloured residuals) or a profile.
select     held-out blocks, greedy forward selection (two effects and more), verdict.
report     the contract JSON, before/after plots, the updated parameters YAML.
generator  seeded benchmark recordings with hidden effects; labels in a separate file.
cli        ``tvc-diagnose``.

Everything is pure Python (numpy/scipy); nothing imports rclpy.
"""

from tvc_estimator.diagnosis.residuals import (  # noqa: F401
    REGIMES, SUBSYSTEMS, load_recording, load_trace, nrmse, resimulate, save_trace)

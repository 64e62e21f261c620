"""Mismatch diagnosis: where a model and recordings disagree, what physics is missing, and
the augmented model that fixes it (``tvc-diagnose``).

Modules, in import order: each imports only modules above it (and the layers below the
diagnosis: experiments, model, recording, tvc_common, the plant and controller cores).

==============================  ===========================================================
module                          what it holds
==============================  ===========================================================
signal_tools                    generic signal functions: zero-phase low-pass, moving
                                average, shifts, runs; whiteness (Ljung-Box), integrated
                                autocorrelation time, cross-correlation, spectra, octave
                                bands, frequency response
resimulate                      recorded inputs (profile, SampledSetpoints, hammer blows,
                                rig), closed-loop re-simulation, NRMSE, held-out blocks
prepared                        READ_OPTIONS, a recording prepared for the relations
                                (Prepared, prepare) and what a relation returns (Relation)
relations/                      the subsystem relations, one module each (its own map):
                                transmission, gear_play (gear-backlash motor model),
                                electrics, mechanics (friction, stick), pendulum (mode,
                                analytic noise), smoother (pot fusion), controller
noise                           sensor noise from the data, each relation's expected noise
context                         Context: prepared recordings, held-in / held-out split,
                                noise levels, every relation under a model, normalised
model_floor                     the closed loop under every recording's inputs; each
                                relation's floor on the model's own noise-free response
localise                        regimes, windows, bands, located windows of every relation
library                         the candidate effects (contract names, parameters, bounds)
fit_space                       fit-space parameters and the model at given values
intervals                       ci95 from covariance or profile, widths' systematic part
fit                             the joint fit of candidates on held-in blocks (FitResult),
                                break-away friction, contract parameters with ci95
linear_update                   b1, k, b2 (attached, detached) re-estimated first where
                                they shifted (fit.updated_parameters)
select                          the held-out test, greedy forward selection, leftover
diagnostics                     the standard diagnostics (whiteness, cross-correlation,
                                spectra, ring-down, frequency responses, restoring force)
fit_gate                        closed loop before / after, NRMSE on held-out blocks, the
                                fit gate
report                          diagnose(): the pipeline end to end, the contract
                                (Diagnosis), params_fitted.yaml
plots                           the figures (matplotlib, optional: imported in plot())
rigid/                          the rigid single-axis rig (EMPS): model, relation,
                                statistics, localise, simulate, axis_diagnosis, plots
                                (its own map); uses resimulate, signal_tools, localise,
                                select's thresholds, fit_gate's gain
generator                       seeded benchmark recordings with hidden effects; labels in
                                a separate file (uses only the model and the cores)
==============================  ===========================================================

Everything is pure Python (numpy/scipy); nothing imports rclpy. Recordings are read by
:func:`tvc_estimator.recording.reader.load_recording` with ``time_base="grid", gaps="hold"``
(:data:`tvc_estimator.diagnosis.prepared.READ_OPTIONS`).
"""

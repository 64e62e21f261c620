"""Mismatch diagnosis on a rigid single-axis rig (the EMPS benchmark is one): motor, screw and
load as one mass, driven by a known force, no spring, no pendulum, no load cell.

Pure numpy/scipy: no ROS, no file I/O (the command line, ``tvc-diagnose``, reads the recording
and the model file and writes what :func:`diagnose_axis` returns).

The model
---------
The rigid-axis force balance (subsystem ``actuator_mechanics``)::

    tau(t) = M ddq + Fv+ dq+ + Fv- dq- + Fc+ [dq > 0] - Fc- [dq < 0] + offset

with ``dq+ = max(dq, 0)``, ``dq- = min(dq, 0)``; the symmetric model has ``Fv+ = Fv- = Fv``
and ``Fc+ = Fc- = Fc`` (``tau = M ddq + Fv dq + Fc sign(dq) + offset``, the benchmark's
Eq. 1). The drive force the balance sees is the recorded one through the actuation::

    tau(t) = gain * clip(u(t - d), -V_lim, V_lim)

(EMPS: ``gain = gtau``, ``u = vir``; a delay ``d`` and a voltage limit ``V_lim`` are absent
unless the model has them). At rest the axis sticks while ``|tau - offset|`` stays within the
break-away (static) friction.

The relation
------------
Equation error of the force balance, computed as :func:`~tvc_estimator.model.rigid_axis.idim_ls`
does: the position through a 4th-order Butterworth ``filtfilt`` (100 Hz), central
differences for ``dq`` and ``ddq``, edge samples dropped, every regressor column and the
force decimated in parallel (``scipy.signal.decimate``, factor 10: 100 Hz rows). Rows where
the filtered speed is below ``V_MIN_FRACTION`` of its 99th percentile are left out of the
relation: there the Coulomb term switches and the axis may stick, so the equation error is
dominated by the filter's smearing of ``sign(dq)``, not by the model.

Localisation, candidates, selection
-----------------------------------
The residual of the starting model is split into windows (``WINDOW_S``); a window is
*located* where its excess energy over the noise is significant, with its regime
(:data:`~tvc_estimator.diagnosis.localise.REGIMES` names), its dominant band, and its share
of the excess energy (``score``). Candidates (all linear in their parameters except the delay,
a grid of whole control periods, and the voltage limit, a bounded 1-D search): Coulomb
friction, asymmetric friction, force offset, actuation delay, voltage saturation. Each is
fitted on the held-in blocks together with the model's linear parameters (M, Fv and the
terms already in the model), and judged on the held-out blocks with
:mod:`~tvc_estimator.diagnosis.select`'s statistic: the noise-normalised held-out
``dSSE / (s1^2 tau)`` against ``STAT_PER_PARAM * p + STAT_MIN`` (``tau``: integrated
autocorrelation time of the held-out residual), with its minimum gain and excess share.
Greedy forward selection, up to ``max_effects``. Uncertainty: a moving-block bootstrap over
contiguous blocks of held-in rows (the residuals are coloured), percentile ci95.

Held-out data are contiguous blocks (:func:`~tvc_estimator.diagnosis.resimulate.block_masks`,
alternating, ``block`` seconds), never interleaved samples. The fit is shown on them: the
closed-loop re-simulation (the recorded reference, the recorded controller
:class:`~tvc_estimator.model.rigid_axis.CascadedPPV`) of the model before and after, NRMSE per
signal, and the one-step force relation's NRMSE.

Modules (each imports only those above it)
------------------------------------------
model           :class:`~.model.RigidModel`, its ``tvc_rigid_axis`` file section, subsystem
                coverage, recognising a rigid-axis recording
relation        the force balance's rows (IDIM processing, band filter), structures,
                residual, least squares with the delay / voltage-limit search
statistics      noise level, held-out test, moving-block bootstrap ci95, break-away
localise        located windows and regimes of the force-balance residual
simulate        closed-loop re-simulation of the augmented model, NRMSE per signal
axis_diagnosis  :func:`~.axis_diagnosis.diagnose_axis`: candidates, selection, contract,
                diagnostics
plots           the before / after figure (matplotlib, optional)
"""

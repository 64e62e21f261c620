"""In-process closed loop: the plant core and the controller core stepped in one loop.

This is the fast path the estimator and the diagnosis fit with. The Python loop
(:func:`_run_python`) uses exactly the ``step()`` functions the nodes use, in the same order
the lockstep protocol imposes: at sample ``k`` the
controller sees the sensors at ``t_k`` and its voltage is applied over ``[t_k, t_k+1)``. With
the current loop in the drive (``current_loop: analog``, or digital at its own rate) the
controller's current command is held over ``[t_k, t_k+1)`` instead and the plant integrates
the drive's loop (:meth:`tvc_plant_sim.simulator.PlantSimulator.step_drive`); the logged
voltage is then the drive's mean over the period.

The trace is what the logger records (:func:`logged_channels`): the voltage channel where the
model file's ``voltage_measured`` says - the controller's command, or ``after_drive`` the
drive's applied voltage over the period (clipped, delayed, folded back), delayed by
``voltage_delay`` - and the resolver channel delayed by ``resolver_log_delay``; the
controller reads the resolver undelayed.

:func:`simulate` runs the same loop compiled (:mod:`~tvc_estimator.model.closed_loop_compiled`,
the same arithmetic on the same simulator and controller, to round-off) wherever it can, and
the Python loop where it cannot (an element or profile the kernels do not know, a value the
Python cores would raise on) or when ``TVC_PURE_PYTHON=1`` asks for it (debugging).
"""

from __future__ import annotations

import math
import os
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from tvc_common.trace import TRACE_SIGNALS, HammerBlow, Trace
from tvc_controller.controller import Controller, ControllerInputs, Mode, Setpoint
from tvc_controller.parameters import ControllerParameters, paper_controller_values
from tvc_controller.profiles import Profile
from tvc_estimator.model import closed_loop_compiled
from tvc_plant_sim.parameters import PlantParameters
from tvc_plant_sim.simulator import PlantSimulator

#: Set to 1 to run the closed loop in Python (the nodes' cores) instead of compiled.
PURE_PYTHON_ENV = "TVC_PURE_PYTHON"


def inputs_from(m, feedback_needs_pendulum: bool = False) -> ControllerInputs:
    """The controller's view of one plant measurement (its current is ``loop_current``: the
    logged channel's offset only if ``current_offset_in_loop``)."""
    current = m.loop_current if math.isfinite(m.loop_current) else m.motor_current
    return ControllerInputs(actuator_position=m.actuator_position, motor_current=current,
                            load_force=0.0 if math.isnan(m.load_force) else m.load_force,
                            pendulum_position=m.pendulum_position)


def released_state(sim: PlantSimulator, x2: float) -> np.ndarray:
    """The plant state at rest with the pendulum at ``x2`` [m]: only the pendulum's bodies
    move when detached; attached, every body does (the spring unloaded)."""
    st = sim.structure
    x = np.zeros(st.n_states)
    moved = range(st.n_bodies)
    if sim.params.attachment == "detached" and st.pendulum_body is not None:
        moved = range(st.pendulum_body, st.n_bodies)     # the pendulum, then its mode body
    for b in moved:
        x[st.pos(b)] = x2
    return x


def simulate(plant: PlantParameters, controller: ControllerParameters,
             profile: Optional[Profile], duration: float,
             hammer: Sequence[HammerBlow] = (), truth: bool = False,
             initial_pendulum_position: float = 0.0) -> Trace:
    """Run plant + controller for ``duration`` s of sim time and return the sampled trace.

    Parameters
    ----------
    plant, controller : parameters of the two cores.
    profile : what the controller follows; ``None`` holds position 0.
    duration : sim seconds; the trace has ``round(duration / period) + 1`` samples.
    hammer : blows scheduled in sim time.
    truth : also record the true (noise-free) states as ``true_*`` signals.
    initial_pendulum_position : the pendulum's position at t = 0 [m], at rest (a release:
        the free swing of a detached pendulum let go from an offset); an attached rig
        starts there as a whole, its spring unloaded.
    """
    period = controller.period
    sim = PlantSimulator(plant, period)
    if initial_pendulum_position:
        sim.reset(released_state(sim, float(initial_pendulum_position)))
    ctrl = Controller(controller)
    drive = ctrl.make_drive()     # the current loop in the drive, integrated by the plant
    for blow in hammer:
        sim.strike(blow.peak, blow.duration, t0=blow.t)
    n = int(round(duration / period)) + 1
    t = np.arange(n) * period
    compiled = None if pure_python() else closed_loop_compiled.run(sim, ctrl, drive, profile,
                                                                   n, truth)
    if compiled is not None:
        rows, true_rows = compiled
        out = dict(zip(TRACE_SIGNALS, rows))
        extra: Dict[str, np.ndarray] = {}
        if truth:
            extra = {f"true_{k}": v for k, v in zip(sim.true_signals(), true_rows)}
    else:
        out, extra = _run_python(sim, ctrl, drive, profile, n, truth)
    logged_channels(out, plant, period)
    out.update(extra)
    desc = {"plant": plant.to_mapping(), "controller": controller.to_mapping(),
            "profile": profile.spec if profile is not None else None,
            "hammer": [blow.__dict__ for blow in hammer], "source": "in-process"}
    return Trace(t=t, signals=out, description=desc)


def logged_channels(signals: Dict[str, np.ndarray], plant: PlantParameters,
                    period: float) -> None:
    """The channels of ``signals`` that the logger records later than the loop reads them,
    delayed in place by whole control periods (the first sample held before it): the
    resolver (``resolver_log_delay``) and the voltage measured after the drive
    (``voltage_delay``)."""
    for name, delay in (("actuator_position", plant.resolver_log_delay),
                        ("motor_voltage", plant.voltage_delay)):
        a = signals.get(name)
        if a is not None:
            a[:] = log_delayed(a, int(round(delay / period)))


def log_delayed(a: np.ndarray, k: int, first: Optional[float] = None) -> np.ndarray:
    """``a`` delayed by ``k`` samples, as a channel logged ``k`` samples late records it:
    ``first`` before it (default: its first value held, the rig at rest); ``a`` itself for
    ``k`` <= 0."""
    a = np.asarray(a)
    if k <= 0 or not len(a):
        return a
    head = np.full(min(k, len(a)), a[0] if first is None else first, dtype=a.dtype)
    return np.r_[head, a[:-k] if k < len(a) else a[:0]]


def pure_python() -> bool:
    """Whether ``TVC_PURE_PYTHON`` asks for the Python cores (debugging: every step in
    plain Python, the nodes' own ``step()`` functions) instead of the compiled loop."""
    return os.environ.get(PURE_PYTHON_ENV, "").strip() not in ("", "0")


def warm_up() -> None:
    """Compile the compiled loop's kernels now (or load them from numba's cache), unless
    ``TVC_PURE_PYTHON``: a process about to fork workers calls this first, so that they
    inherit the kernels instead of each compiling its own (a minute each, cold)."""
    if not pure_python():
        simulate(PlantParameters(), ControllerParameters.from_mapping(paper_controller_values()),
                 None, 0.0)


def _run_python(sim: PlantSimulator, ctrl: Controller, drive, profile: Optional[Profile],
                n: int, truth: bool) -> Tuple[Dict[str, np.ndarray], Dict[str, np.ndarray]]:
    """The loop of :func:`simulate` in Python, stepping the nodes' cores: the trace's
    signals and (``truth``) the true ones."""
    out = {name: np.empty(n) for name in TRACE_SIGNALS}
    extra: Dict[str, np.ndarray] = {}
    if truth:
        extra = {f"true_{k}": np.empty(n) for k in sim.true_signals()}
    hold = Setpoint(mode=Mode.POSITION, position=0.0)
    m = sim.last
    after = closed_loop_compiled.voltage_after_drive(sim.params, drive)
    for k in range(n):
        sp = profile.setpoint(m.t) if profile is not None else hold
        c = ctrl.step(inputs_from(m), sp)
        out["actuator_position"][k] = m.actuator_position
        out["actuator_velocity"][k] = m.actuator_velocity
        out["pendulum_position"][k] = m.pendulum_position
        out["motor_current"][k] = m.motor_current
        out["load_force"][k] = m.load_force
        out["hammer_force"][k] = m.hammer_force
        out["position_command"][k] = c.position_command
        out["current_command"][k] = c.current_command
        out["dff_term"][k] = c.dff_term
        if not after:
            out["motor_voltage"][k] = sim.measured_voltage(c.voltage)
        if truth:
            for name, value in sim.true_signals().items():
                extra[f"true_{name}"][k] = value
        if k + 1 < n:
            if drive is None:
                m = sim.step(c.voltage)
            elif c.drive:
                m = sim.step_drive(c.current_command, drive)
            else:                       # off or a fault: the drive is disabled, 0 V
                drive.reset()
                m = sim.step(0.0)
        if after:
            # the drive's voltage over [t_k, t_k+1), as logged; the last sample repeats it
            v = m.motor_voltage if k + 1 < n else out["motor_voltage"][k - 1] if k else 0.0
            out["motor_voltage"][k] = sim.measured_voltage(v) if k + 1 < n else v
    return out, extra

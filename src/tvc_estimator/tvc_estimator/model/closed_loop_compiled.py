"""The in-process closed loop compiled (numba): the plant kernel
(:mod:`tvc_plant_sim.compiled`) and the controller kernel (:mod:`tvc_controller.compiled`)
stepped in one compiled loop, in the order :func:`tvc_estimator.model.closed_loop.simulate`
steps the Python cores, with the drive's current loop (analog or digital at its own rate)
integrated with the plant as :meth:`PlantSimulator.step_drive` does.

:func:`run` takes the same fresh simulator, controller and drive the Python loop would
step, packs them, and returns the same arrays, or None where it cannot (an element or a
profile it does not know, a configuration the Python path refuses, or a value the Python
path would raise on: the Python path then runs and reports it as it always has). The
setpoints are evaluated beforehand at every sample time: a profile is a function of time
only (:meth:`Profile.setpoint` takes the sample time and nothing else).
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path
from typing import Dict, Optional, Tuple

import numpy as np
from numba import njit

from tvc_controller import compiled as cc
from tvc_controller.controller import Controller, Mode
from tvc_controller.laws import AnalogPICurrent, PICurrent
from tvc_controller.profiles import Profile
from tvc_plant_sim import compiled as pc
from tvc_plant_sim.simulator import PlantSimulator

NO_DRIVE, ANALOG, DIGITAL = 0, 1, 2
# drive parameters: kind, analog gains and clamps, sub-steps (analog), divisions (digital)
D_KIND, D_KPI, D_KII, D_LIM, D_RAIL, D_SUBSTEPS, D_DIV = range(7)
#: the digital drive's PI law starts here in the drive vector
D_PI = 7


def voltage_after_drive(plant, drive) -> bool:
    """Whether the logged voltage is the drive's applied one: the model file says so
    (``voltage_measured: after_drive``), or the current loop is in the drive (no voltage
    command to log). The Python loop and this one ask here."""
    return drive is not None or plant.voltage_measured == "after_drive"


def _drive_counts(counts: np.ndarray, drive, period: float) -> Optional[np.ndarray]:
    """The sub-step counts :meth:`PlantSimulator.step_drive` takes for the plant's own
    ``counts``; None where it refuses the drive's period."""
    if drive.continuous:
        sub = int(drive.substeps(period))
        return np.array([max(int(n), sub) for n in counts], dtype=np.int64)
    div = period / float(drive.period)
    if div < 1.0 - 1e-9 or abs(div - round(div)) > 1e-6:
        return None
    div = int(round(div))
    return np.array([div * math.ceil(int(n) / div) for n in counts], dtype=np.int64)


def pack_drive(sim: PlantSimulator, drive) -> Optional[Dict[str, np.ndarray]]:
    """The drive's law and the discretisations its periods need; None where the Python path
    would refuse it or it is of a kind not compiled."""
    d = np.zeros(D_PI + 7)
    empty = np.zeros((2, 1, 1))
    out = {"d": d, "dcounts": np.zeros(2, dtype=np.int64), "ddisc": empty, "dcl": empty,
           "fast": np.zeros(1), "fA": np.zeros((1, 1)), "fb": np.zeros(1),
           "fMz": np.zeros((1, 1)), "fMi": np.zeros(1), "fbound": np.zeros(1),
           "fIz": np.zeros((0, 1)), "fIi": np.zeros(0), "ds": np.zeros(2)}
    if drive is None:
        return out
    counts = pc.substep_counts(sim)
    dcounts = _drive_counts(counts, drive, sim.period)
    if dcounts is None:
        return None
    out["dcounts"] = dcounts
    out["ddisc"] = pc.discretisations(sim, dcounts)
    if type(drive) is AnalogPICurrent:
        d[D_KIND] = ANALOG
        d[D_KPI], d[D_KII], d[D_LIM], d[D_RAIL] = drive.k_pi, drive.k_ii, drive.voltage_limit, \
            drive.integrator_rail
        d[D_SUBSTEPS] = drive.substeps(sim.period)
        keys = []
        cl = []
        for n in dcounts:
            key, (Ac_d, Bc_d) = sim._analog_discretisation(drive, int(n))
            keys.append(key)
            cl.append(np.hstack((Ac_d, Bc_d)))
        out["dcl"] = np.stack(cl)
        out["ds"][0] = drive.integral
        if not sim.elements:
            # no element: one sub-step count, and the one-step period where no clamp is hit
            A_n, b_n, M_z, M_i, bound, _, i_rows = sim._analog_period_matrices(
                drive, int(dcounts[0]), keys[0])
            out.update(fast=np.ones(1), fA=A_n.copy(), fb=b_n.copy(), fMz=M_z.copy(),
                       fMi=M_i.copy(), fbound=bound.copy())
            if i_rows is not None:
                # the drive's current limit: each sub-step's end current, checked as there
                out.update(fIz=np.ascontiguousarray(i_rows[0]),
                           fIi=np.ascontiguousarray(i_rows[1]))
    elif type(drive) is PICurrent:
        d[D_KIND] = DIGITAL
        d[D_DIV] = int(round(sim.period / float(drive.period)))
        d[D_PI:] = cc.pi_parameters(drive)
        out["ds"][:] = (drive.integral, drive._e_prev)
    else:
        return None
    return out


def setpoint_arrays(profile, t: np.ndarray) -> Optional[Tuple[np.ndarray, ...]]:
    """The setpoints at the sample times ``t``: mode codes, position, current, DFF switch
    (-1: the parameter's) and hold gain; None for a profile that cannot be evaluated ahead.

    A :class:`Profile` is evaluated by the compiled profile kernel; another profile object
    (e.g. the diagnosis's recorded setpoints) qualifies by ``mode``, ``dff``, ``hold_gain``
    and a vectorised ``values(t)`` that is its ``setpoint(t)``'s value at every time.
    """
    n = len(t)
    pos = np.zeros(n)
    cur = np.zeros(n)
    if profile is None:
        return (np.full(n, cc.POSITION, dtype=np.int64), pos, cur,
                np.full(n, -1, dtype=np.int64), np.zeros(n))
    if type(profile) is Profile:
        values = cc.profile_values(profile, t)
    elif all(hasattr(profile, a) for a in ("values", "mode", "dff", "hold_gain")):
        values = np.asarray(profile.values(t), dtype=float)
    else:
        return None
    mode = Mode(profile.mode)
    if mode is Mode.CURRENT:
        cur = values
        hold = float(profile.hold_gain)
    else:
        pos = values
        hold = 0.0
    dff = -1 if profile.dff is None else int(bool(profile.dff))
    return (np.full(n, cc.MODE_CODES[mode], dtype=np.int64), pos, cur,
            np.full(n, dff, dtype=np.int64), np.full(n, hold))


# ------------------------------------------------------------------------------------
# the drive's period and the loop
# ------------------------------------------------------------------------------------

@njit(cache=True, _nrt=False)
def drive_step(q, elements, stuck, A, B, masses, counts, x, r, draws, vhist, fhist,
               hammers, active, d, ds, dcounts, ddisc, dcl, fast, fA, fb, fMz, fMi, fbound,
               fIz, fIi, current_command, u, x_new, z, z_new, m):
    """:meth:`PlantSimulator.step_drive`: one period with the drive regulating
    ``current_command``; False where the Python path raises."""
    # simulator.drive_input: garbage gives 0 A, no more than the drive's own current limit
    ilim = q[pc.Q_ILIM]
    ic = current_command if math.isfinite(current_command) else 0.0
    ic = ic if ic < ilim else ilim
    ic = ic if ic > -ilim else -ilim
    ic = pc.delayed(q, r, vhist, ic)
    continuous = int(d[D_KIND]) == ANALOG
    variant = pc.substep_variant(q, x)
    n = dcounts[variant]
    per_update = 0 if continuous else n // int(d[D_DIV])
    h = q[pc.Q_PERIOD] / n
    nx = x.size
    t = r[pc.R_T]
    if continuous and fast[0] != 0.0 and not pc.hammer_in(hammers, active, t,
                                                          t + q[pc.Q_PERIOD]):
        for i in range(nx):
            z[i] = x[i]
        z[nx] = ds[0]
        within = True
        v_sum = 0.0
        for i in range(fMz.shape[0]):
            w = 0.0
            for j in range(nx + 1):
                w += fMz[i, j] * z[j]
            w = w + fMi[i] * ic
            if not abs(w) <= fbound[i]:
                within = False
                break
            if i < n:
                v_sum += w
        if within:
            for i in range(fIz.shape[0]):
                w = 0.0
                for j in range(nx + 1):
                    w += fIz[i, j] * z[j]
                if not abs(w + fIi[i] * ic) <= ilim:
                    within = False
                    break
        if within:
            for i in range(nx + 1):
                acc = 0.0
                for j in range(nx + 1):
                    acc += fA[i, j] * z[j]
                z_new[i] = acc + fb[i] * ic
            ds[0] = cc.clip(z_new[nx], -d[D_RAIL], d[D_RAIL])
            for i in range(nx):
                x[i] = z_new[i]
            r[pc.R_VOLTAGE] = v_sum / n
            return pc.finish_period(q, elements, x, r, draws, fhist, hammers, active, m)
    return _drive_substeps(q, elements, stuck, A, B, masses, x, r, draws, fhist, hammers,
                           active, d, ds, ddisc, dcl, ic, continuous, variant, n, per_update,
                           h, u, x_new, z, z_new, m)


@njit(cache=True, _nrt=False)
def _drive_substeps(q, elements, stuck, A, B, masses, x, r, draws, fhist, hammers, active,
                    d, ds, ddisc, dcl, ic, continuous, variant, n, per_update, h, u, x_new, z,
                    z_new, m):
    """:meth:`PlantSimulator.step_drive`'s sub-steps (the drive's law with the plant)."""
    ci = int(q[pc.Q_CI])
    ilim = q[pc.Q_ILIM]
    nx = x.size
    t = r[pc.R_T]
    for j in range(u.size):
        u[j] = 0.0
    plant_lim = q[pc.Q_VLIM]
    v_sum = 0.0
    v_held = 0.0
    for k in range(n):
        t_mid = t + (k + 0.5) * h
        u[1] = pc.hammer_input(q, hammers, active, t_mid)
        linear = False
        if continuous:
            dl = d[D_LIM]
            lim = dl if dl < plant_lim else plant_lim
            v_un = cc.analog_unclamped(d[D_KPI], ds[0], ic, x[ci])
            linear = abs(v_un) <= lim
            u[0] = v_un if linear else math.copysign(lim, v_un)
        else:
            if k % per_update == 0:
                v, ok = cc.pi_step(d, D_PI, ds, 0, ic, x[ci])
                if not ok:
                    return False
                w = v if v < plant_lim else plant_lim
                v_held = w if w > -plant_lim else -plant_lim
            u[0] = v_held
        pc.element_forces(elements, stuck, x, u, A, B, masses)
        if linear:
            for i in range(nx):
                z[i] = x[i]
            z[nx] = ds[0]
            u0 = u[0]
            u[0] = ic
            pc.advance(dcl, variant, z, u, z_new)
            u[0] = u0
            if abs(z_new[ci]) <= ilim:
                for i in range(nx):
                    x_new[i] = z_new[i]
                ds[0] = cc.clip(z_new[nx], -d[D_RAIL], d[D_RAIL])
            else:
                # the drive's current limit overrides its loop on this sub-step: open loop
                # at the loop's voltage, folded back below
                linear = False
        if not linear:
            pc.advance(ddisc, variant, x, u, x_new)
            if continuous:
                ds[0] = cc.analog_integrate_clamped(d[D_KPI], d[D_KII], d[D_LIM], d[D_RAIL],
                                                    ds[0], ic, x[ci], h)
            v_k, _ = pc.current_fold_back(ddisc, variant, x_new, u[0], ci, ilim, plant_lim)
            u[0] = v_k
        pc.after_substep(elements, stuck, x, x_new)
        for i in range(x.size):
            x[i] = x_new[i]
        v_sum += u[0]
    r[pc.R_VOLTAGE] = v_sum / n
    return pc.finish_period(q, elements, x, r, draws, fhist, hammers, active, m)


@njit(cache=True, _nrt=False)
def _truth(q, elements, x, k, truth):
    truth[0, k] = x[2 * int(q[pc.Q_SCREW])]
    truth[1, k] = x[2 * int(q[pc.Q_SCREW]) + 1]
    truth[2, k] = x[2 * int(q[pc.Q_MOTOR])]
    truth[3, k] = x[int(q[pc.Q_CI])]
    truth[4, k] = pc.true_load_force(q, elements, x)
    pend = int(q[pc.Q_PEND])
    if pend >= 0:
        truth[5, k] = x[2 * pend]
        truth[6, k] = x[2 * pend + 1]


@njit(cache=True, _nrt=False)
def run_loop(cp, cs, q, elements, stuck, A, B, masses, counts, disc, x, r, draws, vhist,
             fhist, hammers, active, d, ds, dcounts, ddisc, dcl, fast, fA, fb, fMz, fMi,
             fbound, fIz, fIi, sp_mode, sp_pos, sp_cur, sp_dff, sp_hold, out, truth,
             want_truth, work, after):
    """The closed loop of :func:`tvc_estimator.model.closed_loop.simulate` over
    ``out.shape[1]`` samples; ``out`` rows in ``TRACE_SIGNALS`` order; ``after``: the logged
    voltage is the drive's applied one (:func:`voltage_after_drive`). Returns 0, or 1 where
    the Python path raises."""
    n = out.shape[1]
    m, c, u, x_new, z, z_new = work
    if not pc.measure(q, elements, x, r, draws, fhist, hammers, active, m):
        return 1
    kind = int(d[D_KIND])
    for k in range(n):
        cur = m[pc.M_LOOP_I] if math.isfinite(m[pc.M_LOOP_I]) else m[pc.M_I]
        force = 0.0 if math.isnan(m[pc.M_F]) else m[pc.M_F]
        if cc.controller_step(cp, cs, m[pc.M_X1], cur, force, m[pc.M_X2], sp_mode[k],
                              sp_pos[k], sp_cur[k], sp_dff[k], sp_hold[k], c) != 0:
            return 1
        out[0, k] = m[pc.M_X1]
        out[1, k] = m[pc.M_V1]
        out[2, k] = m[pc.M_X2]
        out[3, k] = m[pc.M_I]
        out[4, k] = m[pc.M_F]
        out[5, k] = m[pc.M_FH]
        out[6, k] = c[cc.O_POSITION_COMMAND]
        out[7, k] = c[cc.O_CURRENT_COMMAND]
        out[8, k] = c[cc.O_DFF]
        if not after:
            v = pc.measured_voltage(q, r, draws, c[cc.O_VOLTAGE])
            if math.isnan(v):
                return 1
            out[9, k] = v
        if want_truth:
            _truth(q, elements, x, k, truth)
        if k + 1 < n:
            if kind != NO_DRIVE and c[cc.O_DRIVE] != 0.0:
                ok = drive_step(q, elements, stuck, A, B, masses, counts, x, r, draws, vhist,
                                fhist, hammers, active, d, ds, dcounts, ddisc, dcl, fast, fA,
                                fb, fMz, fMi, fbound, fIz, fIi, c[cc.O_CURRENT_COMMAND], u,
                                x_new, z, z_new, m)
            else:
                v = c[cc.O_VOLTAGE]
                if kind != NO_DRIVE:
                    # off or a fault: the drive disabled (its law reset), 0 V
                    ds[0] = 0.0
                    ds[1] = 0.0
                    v = 0.0
                # one call site: the plant's step is compiled into this loop once
                ok = pc.plant_step(q, elements, stuck, A, B, masses, counts, disc, x, r,
                                   draws, vhist, fhist, hammers, active, v, u, x_new, m)
            if not ok:
                return 1
        if after:
            if k + 1 < n:
                v = pc.measured_voltage(q, r, draws, m[pc.M_V])
                if math.isnan(v):
                    return 1
                out[9, k] = v
            else:
                out[9, k] = out[9, k - 1] if k else 0.0
    return 0


def run(sim: PlantSimulator, ctrl: Controller, drive, profile, n: int, truth: bool
        ) -> Optional[Tuple[np.ndarray, Optional[np.ndarray]]]:
    """The closed loop compiled over ``n`` samples from the fresh ``sim``, ``ctrl`` and
    ``drive`` (none of which it changes): ``(signals, true_signals)``, rows in
    ``TRACE_SIGNALS`` and :meth:`PlantSimulator.true_signals` order; None where only the
    Python path can run it."""
    plant = pc.pack_plant(sim, n)
    if plant is None:
        return None
    dr = pack_drive(sim, drive)
    if dr is None:
        return None
    sp = setpoint_arrays(profile, np.arange(n) * sim.period)
    if sp is None:
        return None
    cp, cs = cc.pack_controller(ctrl)
    nx = len(plant["x"])
    # the loop's work arrays, made here: the kernels run without numba's runtime (nothing
    # allocated or reference-counted in the loop), each its own contiguous array
    work = (np.zeros(pc.N_M), np.zeros(cc.N_OUT), np.zeros(plant["B"].shape[1]), np.zeros(nx),
            np.zeros(nx + 1), np.zeros(nx + 1))
    out = np.empty((10, n))
    n_true = len(sim.true_signals())
    tr = np.empty((n_true if truth else 0, n))
    status = run_loop(cp, cs, plant["q"], plant["elements"], plant["stuck"], plant["A"],
                      plant["B"], plant["masses"], plant["counts"], plant["disc"], plant["x"],
                      plant["r"], plant["draws"], plant["vhist"], plant["fhist"],
                      plant["hammers"], plant["hammer_active"], dr["d"], dr["ds"],
                      dr["dcounts"], dr["ddisc"], dr["dcl"], dr["fast"], dr["fA"], dr["fb"],
                      dr["fMz"], dr["fMi"], dr["fbound"], dr["fIz"], dr["fIi"], *sp, out, tr,
                      bool(truth), work, voltage_after_drive(sim.params, drive))
    if status != 0:
        return None
    return out, (tr if truth else None)


def kernels_digest() -> str:
    """A digest of the plant's and the controller's kernel modules (their source)."""
    return hashlib.sha256(b"".join(Path(m.__file__).read_bytes() for m in (pc, cc))
                          ).hexdigest()


def drop_stale_cache(cache_dir: Optional[str], digest: str) -> bool:
    """Drop this module's cached kernels in ``cache_dir`` unless they were compiled against
    the kernel modules of ``digest``; True if dropped.

    numba stamps a cached function with its own source file only, and a cached loop holds
    the kernels it calls as they were when it was compiled: when the plant's or the
    controller's kernels change and this file does not (an edit, a rebuild that copies only
    what changed), the cached loop would run the old ones. So the cache carries the digest
    of both kernel modules (:func:`kernels_digest`) beside it."""
    if not cache_dir:
        return False
    stamp = Path(cache_dir) / f"{__name__.rsplit('.', 1)[-1]}.kernels"
    try:
        if stamp.read_text() == digest:
            return False
    except OSError:
        pass
    try:
        for f in Path(cache_dir).glob(f"{stamp.stem}.*.nb[ic]"):
            f.unlink(missing_ok=True)
        stamp.write_text(digest)
    except OSError:
        pass      # a cache we cannot write is not used either
    return True


drop_stale_cache(getattr(getattr(run_loop, "_cache", None), "_cache_path", None),
                 kernels_digest())

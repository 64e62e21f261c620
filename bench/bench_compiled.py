#!/usr/bin/env python3
"""Benchmark: the compiled closed loop against the Python one and against scipy's solve_ivp,
simulated seconds per wall second, as ratios measured in the same run.

Three integrations of the same closed loop (the paper's controller following a 5 Hz sine on
the paper's rig, linear, and with gear and mount backlash, the hard stops and stick-slip
friction):

* ``compiled``: :func:`tvc_estimator.model.closed_loop.simulate` (numba kernels);
* ``python``: the same with ``TVC_PURE_PYTHON=1`` (the nodes' Python cores);
* ``solve_ivp``: the controller stepped in Python each period, the plant's ODE with the same
  elements' forces integrated over the period by ``scipy.integrate.solve_ivp`` (LSODA,
  stiff-capable: the gear mesh is 2e9 N/m), the voltage held.

Each figure is the best of ``--repeat`` runs. The compile time of the kernels (a cold numba
cache, then a warm one) is measured in fresh processes. Not a test: it asserts nothing about
speed.

    source scripts/env.sh
    python bench/bench_compiled.py                 # one JSON line, then a table
    python bench/bench_compiled.py --no-compile-time --duration 5
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from scipy.integrate import solve_ivp

from tvc_common.errors import ArgumentParser, positive_float
from tvc_controller.controller import Controller
from tvc_controller.parameters import ControllerParameters, paper_controller_values
from tvc_controller.profiles import Profile
from tvc_estimator.model import closed_loop
from tvc_estimator.model.closed_loop import inputs_from, simulate
from tvc_plant_sim.parameters import PlantParameters, hammer_force_at_actuator
from tvc_plant_sim.simulator import PlantSimulator

CASES = {"linear": {},
         "nonlinear": dict(mount_backlash=50e-6, coulomb_friction=300.0, static_friction=400.0,
                           gear_backlash=20e-6)}
PROFILE = {"kind": "sine", "mode": "position", "amplitude": 1e-3, "frequency": 5.0}


def solve_ivp_loop(plant: PlantParameters, ctrl: ControllerParameters, prof: Profile,
                   duration: float) -> np.ndarray:
    """The closed loop with the plant integrated by solve_ivp each period; the resolver
    position at every sample."""
    sim = PlantSimulator(plant, ctrl.period)
    c = Controller(ctrl)
    A, B = sim._A, sim._B
    T = ctrl.period
    n = int(round(duration / T)) + 1
    x1 = np.empty(n)
    m = sim.last
    s = sim.structure
    for k in range(n):
        out = c.step(inputs_from(m), prof.setpoint(m.t))
        x1[k] = m.actuator_position
        if k + 1 == n:
            break
        v = max(-plant.voltage_limit, min(plant.voltage_limit, out.voltage))

        def rhs(t, x, v=v):
            u = np.zeros(s.n_inputs)
            u[0] = v
            if s.pendulum_body is not None:
                u[1] = hammer_force_at_actuator(sim.hammer_force(t), plant.d1, plant.d2)
            f = u[2:]
            net = sim._net_force_fn(x, u)
            for el in sim.elements:
                el.forces(x, f, net)
            return A @ x + B @ u

        sol = solve_ivp(rhs, (k * T, (k + 1) * T), sim.x, method="LSODA", rtol=1e-6,
                        atol=1e-10)
        sim.x = sol.y[:, -1]
        sim.step_index = k + 1
        sim.t = sim.step_index * T
        m = sim._measure(sim.t)
    return x1


def best_of(fn, repeat: int):
    """The shortest wall time and the shortest CPU time of ``repeat`` calls [s]."""
    best, best_cpu = float("inf"), float("inf")
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return best, best_cpu


def compile_times() -> dict:
    """Wall time of a first short simulation in a fresh process, with an empty numba cache
    (compilation) and again with the cache it left (loading)."""
    code = ("import time; t0 = time.perf_counter();"
            "from tvc_controller.parameters import ControllerParameters, "
            "paper_controller_values;"
            "from tvc_estimator.model.closed_loop import simulate;"
            "from tvc_plant_sim.parameters import PlantParameters;"
            "c = ControllerParameters.from_mapping(paper_controller_values());"
            "simulate(PlantParameters(coulomb_friction=1.0), c, None, 0.01);"
            "simulate(PlantParameters(), c.replace(current_loop='analog'), None, 0.01);"
            "print(time.perf_counter() - t0)")
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        env.pop(closed_loop.PURE_PYTHON_ENV, None)
        for name in ("cold_cache_s", "warm_cache_s"):
            res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                                 text=True, check=True)
            out[name] = float(res.stdout.strip().splitlines()[-1])
    return out


def main() -> int:
    ap = ArgumentParser(description=__doc__.split("\n\n")[0],
                        formatter_class=argparse.RawDescriptionHelpFormatter,
                        epilog="example: python bench/bench_compiled.py --duration 10")
    ap.add_argument("--duration", type=positive_float, default=10.0,
                    help="sim seconds for the compiled loop (default 10)")
    ap.add_argument("--python-duration", type=positive_float, default=0.5,
                    help="sim seconds for the Python loop (default 0.5)")
    ap.add_argument("--ivp-duration", type=positive_float, default=0.1,
                    help="sim seconds for the solve_ivp loop (default 0.1)")
    ap.add_argument("--repeat", type=int, default=3, help="best of this many (default 3)")
    ap.add_argument("--no-compile-time", action="store_true",
                    help="skip measuring the kernels' compile time")
    args = ap.parse_args()
    ctrl = ControllerParameters.from_mapping(paper_controller_values())
    prof = Profile.from_spec(PROFILE)
    os.environ.pop(closed_loop.PURE_PYTHON_ENV, None)
    simulate(PlantParameters(), ctrl, prof, 0.01)       # compile (or load) the kernels
    result = {"duration_sim_s": {"compiled": args.duration, "python": args.python_duration,
                                 "solve_ivp": args.ivp_duration}}
    for name, fields in CASES.items():
        plant = PlantParameters().with_(**fields)
        times = {"compiled": best_of(lambda: simulate(plant, ctrl, prof, args.duration),
                                     args.repeat)}
        os.environ[closed_loop.PURE_PYTHON_ENV] = "1"
        try:
            times["python"] = best_of(
                lambda: simulate(plant, ctrl, prof, args.python_duration), args.repeat)
        finally:
            os.environ.pop(closed_loop.PURE_PYTHON_ENV, None)
        times["solve_ivp"] = best_of(lambda: solve_ivp_loop(plant, ctrl, prof,
                                                            args.ivp_duration), 1)
        rate = {k: result["duration_sim_s"][k] / w for k, (w, _) in times.items()}
        # the machine is shared: CPU time is what the loop itself costs
        cpu_rate = {k: result["duration_sim_s"][k] / c for k, (_, c) in times.items()}
        # agreement of solve_ivp with the compiled loop (an independent integration)
        ref = simulate(plant, ctrl, prof, args.ivp_duration).signals["actuator_position"]
        ivp = solve_ivp_loop(plant, ctrl, prof, args.ivp_duration)
        result[name] = {
            "sim_s_per_wall_s": rate,
            "sim_s_per_cpu_s": cpu_rate,
            "compiled_vs_python": rate["compiled"] / rate["python"],
            "compiled_vs_solve_ivp": rate["compiled"] / rate["solve_ivp"],
            "solve_ivp_x1_rms_diff_rel": float(np.sqrt(np.mean((ivp - ref) ** 2))
                                               / max(np.sqrt(np.mean(ref ** 2)), 1e-30))}
    if not args.no_compile_time:
        result["compile"] = compile_times()
    result["load_average_1min"] = os.getloadavg()[0]
    print(json.dumps(result))
    print(f"{'case':<10} {'compiled':>10} {'python':>9} {'solve_ivp':>10} "
          f"{'x python':>9} {'x solve_ivp':>11}   (sim s per wall s; compiled per CPU s)")
    for name in CASES:
        r = result[name]
        s = r["sim_s_per_wall_s"]
        print(f"{name:<10} {s['compiled']:>10.1f} {s['python']:>9.2f} {s['solve_ivp']:>10.3f} "
              f"{r['compiled_vs_python']:>9.0f} {r['compiled_vs_solve_ivp']:>11.0f}   "
              f"({r['sim_s_per_cpu_s']['compiled']:.0f} per CPU s)")
    print(f"load average {result['load_average_1min']:.1f} on {os.cpu_count()} cores")
    if "compile" in result:
        c = result["compile"]
        print(f"kernels: {c['cold_cache_s']:.1f} s to compile (empty cache), "
              f"{c['warm_cache_s']:.1f} s to load (cached), each in a fresh process")
    return 0


if __name__ == "__main__":
    sys.exit(main())

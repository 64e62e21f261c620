#!/usr/bin/env python3
"""Benchmark: in-process closed loop, simulated seconds per wall second.

Reported as ratios against a reference measured in the same run: a bare loop of the same
number of zero-order-hold matrix-vector steps (``x = Ad @ x + Bd @ u``), the floor any Python
stepper of this plant pays. The loop is the compiled one (``TVC_PURE_PYTHON=1``: the Python
cores); its kernels are loaded before the timing. Not a test: it asserts nothing about speed.

    source scripts/env.sh                      # the built workspace on the path
    python bench/bench_inprocess.py            # prints one JSON line
"""
import json
import sys
import time

import numpy as np

from tvc_controller.parameters import ControllerParameters, paper_controller_values
from tvc_controller.profiles import Profile
from tvc_estimator.model.closed_loop import simulate, warm_up
from tvc_plant_sim.linear_model import linear_plant
from tvc_plant_sim.parameters import PlantParameters
from tvc_plant_sim.simulator import zoh_discretise


def bare_loop(n: int, period: float) -> float:
    lp = linear_plant(PlantParameters())
    Ad, Bd = zoh_discretise(lp.A, lp.B, period)
    x = np.zeros(Ad.shape[0])
    u = np.array([1.0, 0.0])
    t0 = time.perf_counter()
    for _ in range(n):
        x = Ad @ x + Bd @ u
    return time.perf_counter() - t0


def main() -> int:
    duration = float(sys.argv[1]) if len(sys.argv) > 1 else 2.0
    ctrl = ControllerParameters.from_mapping(paper_controller_values())
    prof = Profile.from_spec({"kind": "sine", "mode": "position", "amplitude": 1e-3,
                              "frequency": 5.0})
    n = int(round(duration / ctrl.period))
    warm_up()
    ref = bare_loop(n, ctrl.period)
    out = {"duration_sim_s": duration, "steps": n, "bare_zoh_loop_wall_s": ref}
    cases = {"linear": PlantParameters(),
             "nonlinear": PlantParameters(mount_backlash=50e-6, coulomb_friction=300.0,
                                          static_friction=400.0, gear_backlash=20e-6)}
    for name, plant in cases.items():
        t0 = time.perf_counter()
        simulate(plant, ctrl, prof, duration)
        wall = time.perf_counter() - t0
        out[name] = {"wall_s": wall, "sim_s_per_wall_s": duration / wall,
                     "steps_per_s": n / wall, "cost_vs_bare_zoh_loop": wall / ref}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())

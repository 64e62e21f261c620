#!/usr/bin/env python3
"""Monte-Carlo benchmark of the estimator: coverage of the stated 95 % intervals, and the
paper's methods against this tool's, on seeded in-process recordings.

Every recording carries the issue's sensor imperfections (current noise 0.5 % of 30 A rms plus
a 0.3 A offset, load-cell noise 0.2 % of 20 kN rms, a 12-bit resolver, a 5 um string pot).
For each experiment it reports the coverage (share of runs whose 95 % interval holds the
truth; the target is 0.90-0.98), and the bias and spread of each method.

    source scripts/env.sh                               # the built workspace on the path
    python bench/bench_estimator.py --runs 200          # ~8 min on 2 cores
    python bench/bench_estimator.py --runs 20 --experiments decrement resonance
"""
import argparse
import json
import sys
import time
from multiprocessing import Pool

import numpy as np

from tvc_controller.parameters import ControllerParameters, paper_controller_values
from tvc_controller.profiles import Profile
from tvc_estimator.experiments import protocols
from tvc_estimator.experiments.campaign import Run, analyse_friction, analyse_run
from tvc_estimator.model.closed_loop import simulate
from tvc_plant_sim.parameters import PlantParameters

NOISY = protocols.LIVE_SENSORS      # the sensor imperfections (module docstring)
C = ControllerParameters.from_mapping(paper_controller_values())


def _runs(truth, protos, seed):
    out = []
    for i, p in enumerate(protos):
        tr = simulate(truth.with_(**p.rig, seed=seed * 101 + i), C, Profile.from_spec(p.profile),
                      p.duration, hammer=p.hammer)
        tr.description = p.describe()
        out.append(Run(f"seed{seed}-{i}", tr))
    return out


def one(args):
    """One seeded recording of one experiment -> {method: (value, lo, hi)} and the truth."""
    experiment, seed = args
    rng = np.random.default_rng(seed)
    # the truth varies from run to run around the paper's rig
    truth = PlantParameters(**NOISY).with_(
        b1=PlantParameters().b1 * rng.uniform(0.8, 1.2),
        spring_rate=PlantParameters().spring_rate * rng.uniform(0.8, 1.2))
    res = {}
    try:
        if experiment == "friction":
            fr = analyse_friction(_runs(truth, protocols.friction_protocols(), seed), truth)
            e = fr["friction"].estimates["b1_plus_b2"]
            res["triangles (Fig. 7)"] = (e.value, *e.ci95, truth.b1 + truth.b2)
            e = fr["pendulum_damping_load_cell"].estimates["b2"]
            res["b2 from the load cell"] = (e.value, *e.ci95, truth.b2)
        elif experiment == "decrement":
            truth = truth.with_(b2=rng.uniform(100.0, 1500.0))      # an underdamped swing
            r = analyse_run(_runs(truth, [protocols.decrement_protocol()], seed)[0], truth)
            for tag, label in (("_two_peak", "two-peak (eq. 13, paper)"),
                               ("_all_peaks", "all peaks"), ("_fit", "damped-sine fit")):
                if "b2" + tag in r.estimates:
                    e = r.estimates["b2" + tag]
                    res[label] = (e.value, *e.ci95, truth.b2)
        elif experiment == "spring_braced":
            r = analyse_run(_runs(truth, [protocols.spring_braced_protocol()], seed)[0], truth)
            e = r.estimates["k"]
            res["braced"] = (e.value, *e.ci95, truth.spring_rate)
        elif experiment == "resonance":
            r = analyse_run(_runs(truth, [protocols.resonance_protocol()], seed)[0], truth,
                            {"m1": truth.m1, "m2": truth.m2, "b1": truth.b1, "b2": truth.b2})
            for name, label in (("k_eq16", "eq. 16"), ("k_eq20", "eq. 20 (paper's shortcut)")):
                e = r.estimates[name]
                res[label] = (e.value, *e.ci95, truth.spring_rate)
    except Exception as exc:   # a failed analysis is a result too: count it
        res["_error"] = str(exc)
    return experiment, seed, res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--experiments", nargs="+",
                    default=["friction", "decrement", "spring_braced", "resonance"])
    ap.add_argument("--json", default=None, help="write the table as JSON here")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    t0 = time.time()
    work = [(e, s) for e in args.experiments for s in range(args.runs)]
    with Pool(args.jobs) as pool:
        results = pool.map(one, work, chunksize=4)
    table = {}
    for experiment, seed, res in results:
        for method, row in res.items():
            if method == "_error":
                table.setdefault((experiment, "_errors"), []).append(row)
                continue
            table.setdefault((experiment, method), []).append(row)
    rows = []
    for (experiment, method), vals in sorted(table.items()):
        if method == "_errors":
            rows.append({"experiment": experiment, "method": "failed analyses", "n": len(vals),
                         "first": vals[0]})
            continue
        a = np.array(vals)
        rel = a[:, 0] / a[:, 3] - 1
        cover = np.mean((a[:, 1] <= a[:, 3]) & (a[:, 3] <= a[:, 2]))
        rows.append({"experiment": experiment, "method": method, "n": len(a),
                     "bias_percent": 100 * float(np.mean(rel)),
                     "spread_percent": 100 * float(np.std(rel)),
                     "rms_error_percent": 100 * float(np.sqrt(np.mean(rel ** 2))),
                     "coverage_95": float(cover)})
    print("| experiment | method | runs | bias % | spread % | rms error % | 95 % coverage |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        if "bias_percent" in r:
            print(f"| {r['experiment']} | {r['method']} | {r['n']} | {r['bias_percent']:+.3f} | "
                  f"{r['spread_percent']:.3f} | {r['rms_error_percent']:.3f} | "
                  f"{r['coverage_95']:.2f} |")
        else:
            print(f"| {r['experiment']} | {r['method']} | {r['n']} | {r['first'][:60]} | | | |")
    print(f"({time.time() - t0:.0f} s)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())

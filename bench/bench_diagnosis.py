#!/usr/bin/env python3
"""Blind benchmark of the mismatch diagnosis (tvc-diagnose) on concealed effects.

A seeded generator (``tvc_estimator.diagnosis.generator``) makes benchmark cases from the
nonlinear plant: nulls, every library effect alone over its magnitude range (concealed ..
clear, log-spaced), and pairs. The diagnosis sees only the recordings; the labels are kept
apart (written to ``--labels``) and used only to score:

* precision / recall of effect names, confusion matrix (truth -> found);
* parameter errors of matched effects;
* detection rate against magnitude and the tool's own detection floor per effect (the
  magnitude above which every single-effect case is detected);
* the targets at magnitudes >= 3x the floor: precision, recall, parameters within 20 %;
* false effects on null cases;
* held-out NRMSE before/after: every kept effect should cut the NRMSE by >= 10 % (on at
  least one closed-loop signal or subsystem relation, its strongest; ``fit.relations`` is
  the one-step NRMSE of each relation) and worsen none by > 2 %: checked on the contract's
  before/after of every case with effects (the independent check), and per effect on the
  tool's own marginal figures (``diagnostics.fit_gate``: all kept effects against all but
  that one; a self-consistency check of the gate, true unless the gate is broken). Effects
  that pass the statistical test but not that gate are reported apart (``below_fit_gate``),
  not as effects; the floors below are detection floors of *kept* effects.

Run (default plan: 6 nulls, 4 cases per effect, 8 pairs = 54 cases; measured 5 min on 2
quiet cores, 10 min on a loaded machine)::

    .venv/bin/python bench/bench_diagnosis.py --jobs 2 --json out/bench_diagnosis.json

More nulls only (false-positive rate): ``--nulls 16 --per-effect 0 --pairs 0 --seed 99``.
The main job's sensors (a noisy string pot as well): ``--pot-noise 5e-6``.

``--quick`` runs a handful of cases on the short suite (what CI's test does, larger).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
for _pkg in ("tvc_plant_sim", "tvc_controller", "tvc_estimator"):
    sys.path.insert(0, os.path.join(ROOT, "src", _pkg))

import numpy as np  # noqa: E402

from tvc_common.errors import ArgumentParser, nonnegative_float  # noqa: E402

#: contract parameters compared with the labels, per effect (relative error)
COMPARED = {
    "gear_backlash": ("width_m",), "mount_backlash": ("width_m",),
    "coulomb_friction": ("coulomb_N", "static_N"),
    "asymmetric_friction": ("viscous_pos_Ns_per_m", "viscous_neg_Ns_per_m"),
    "saturation": ("voltage_limit_V", "current_limit_A"), "time_delay": ("delay_s",),
    "unmodeled_mode": ("frequency_hz", "damping_ratio"), "gravity_spring": ("k2_N_per_m",),
    "nonlinear_stiffness": ("k3_N_per_m3",), "force_offset": ("offset_N",),
}


def plan(seed: int, per_effect: int, nulls: int, pairs: int, quick: bool):
    from tvc_estimator.diagnosis.generator import EFFECTS

    rng = np.random.default_rng(seed)
    cases = []
    names = sorted(EFFECTS)
    if quick:
        cases = [{"effects": [], "q": []},
                 {"effects": ["mount_backlash"], "q": [0.8]},
                 {"effects": ["coulomb_friction"], "q": [0.8]},
                 {"effects": ["force_offset"], "q": [0.8]},
                 {"effects": ["gear_backlash", "coulomb_friction"], "q": [0.8, 0.8]}]
    else:
        for _ in range(nulls):
            cases.append({"effects": [], "q": []})
        for name in names:
            qs = (np.arange(per_effect) + rng.uniform(0.1, 0.9, per_effect)) / per_effect
            for q in qs:
                cases.append({"effects": [name], "q": [float(q)]})
        for _ in range(pairs):
            pair = sorted(rng.choice(names, size=2, replace=False).tolist())
            cases.append({"effects": pair, "q": rng.uniform(0.5, 1.0, 2).tolist()})
    for i, c in enumerate(cases):
        c["seed"] = seed * 10000 + i
        c["case"] = f"case_{i:03d}"
    return cases


def run_case(item):
    """Generate one case, diagnose it blind, return the contract and the labels apart."""
    from tvc_estimator.diagnosis import generator as G

    suite = G.CI_SUITE if item.get("short") else G.SUITE
    mags = [G.draw_magnitude(G.EFFECTS[n], None, q) for n, q in zip(item["effects"],
                                                                     item["q"])]
    t0 = time.perf_counter()
    sensors = dict(G.SENSORS, position_noise=item["pot_noise"]) if item.get("pot_noise") \
        else None
    traces, labels = G.make_case(item["seed"], item["effects"], mags, suite=suite,
                                 sensors=sensors)
    t_gen = time.perf_counter() - t0
    plant, ctrl = G.model_parameters()
    out = diagnose_blind(traces, plant, ctrl)
    return {"case": item["case"], "seed": item["seed"], "labels": labels, "t_generate": t_gen,
            **out}


def diagnose_blind(traces, plant, ctrl, **kwargs):
    """Run ``diagnose`` on the recordings alone: the contract (None when it crashed), the
    fit gate's per-effect figures, the effects below the gate, the selection's trials, the
    error (a crash is reported as a miss, not a stop) and the wall time ``t_diagnose``."""
    from tvc_estimator.diagnosis.report import diagnose

    t0 = time.perf_counter()
    try:
        diag = diagnose(traces, plant, ctrl, **kwargs)
        contract = diag.contract(with_diagnostics=False)
        gate = diag.diagnostics.get("fit_gate", {}).get("effects", {})
        below = [e["name"] for e in diag.diagnostics.get("below_fit_gate", [])]
        trials = [t.summary() for t in diag.selection.trials] if diag.selection else []
        err = None
    except Exception as exc:  # the benchmark reports a crash as a miss, not a stop
        import traceback

        contract, trials, err = None, [], f"{type(exc).__name__}: {exc}\n" \
                                           f"{traceback.format_exc(limit=4)}"
        gate, below = {}, []
    return {"contract": contract, "error": err, "t_diagnose": time.perf_counter() - t0,
            "trials": trials, "gate": gate, "below_gate": below}


def _rel_err(found, truth):
    if found is None or truth is None:
        return None
    if truth == 0:
        return None if found is None else abs(found)
    return abs(found - truth) / abs(truth)


def score(rows, names=None):
    """Score diagnosed cases against their labels (see the module docstring).

    ``rows``: per case ``case``, ``labels`` (``effects``: name, magnitude, parameters),
    ``contract`` (None: crashed), optionally ``gate`` and ``below_gate``. ``names``: the
    effects a case can hide (default: the generator's library; the reference rig passes
    its own).
    """
    if names is None:
        from tvc_estimator.diagnosis.generator import EFFECTS

        names = EFFECTS
    names = sorted(names)
    confusion = {n: {} for n in names + ["none"]}
    tp = fp = fn = 0
    null_false, null_cases, unexplained = 0, 0, 0
    param_rows = []
    detect = {n: [] for n in names}
    nrmse_rows = []
    for row in rows:
        lab = row["labels"]
        truth = {e["name"]: e for e in lab["effects"]}
        con = row["contract"] or {"effects": [], "fit": {"before": {}, "after": {}},
                                  "verdict": "error"}
        found = {}
        for e in con["effects"]:
            if e["name"] == "unexplained":
                unexplained += 1
                continue
            found.setdefault(e["name"], e)
        tps = set(truth) & set(found)
        tp += len(tps)
        fp += len(set(found) - set(truth))
        fn += len(set(truth) - set(found))
        row["tp"], row["fp"], row["fn"] = sorted(tps), sorted(set(found) - set(truth)), \
            sorted(set(truth) - set(found))
        if not truth:
            null_cases += 1
            null_false += len(found)
            key = "none"
            for f in found or ["none"]:
                confusion[key][f] = confusion[key].get(f, 0) + 1
        for n, e in truth.items():
            for f in (found or {"none": None}):
                confusion[n][f] = confusion[n].get(f, 0) + 1
            if len(truth) == 1:
                detect[n].append((e["magnitude"], n in found, row["case"]))
            if n in found:
                for pname in COMPARED.get(n, ()):
                    tv = e["parameters"].get(pname)
                    fv = found[n]["parameters"].get(pname, {}).get("value")
                    if tv is None or (pname == "static_N" and fv is None):
                        continue
                    ci = found[n]["parameters"].get(pname, {}).get("ci95")
                    param_rows.append({"case": row["case"], "effect": n, "param": pname,
                                       "truth": tv, "found": fv, "ci95": ci,
                                       "rel_err": _rel_err(fv, tv),
                                       "in_ci": bool(ci and ci[0] <= tv <= ci[1]),
                                       "magnitude": e["magnitude"]})
                if n == "asymmetric_friction":
                    p = found[n]["parameters"]
                    a_f = (p["viscous_pos_Ns_per_m"]["value"] - p["viscous_neg_Ns_per_m"][
                        "value"]) / (p["viscous_pos_Ns_per_m"]["value"] + p[
                            "viscous_neg_Ns_per_m"]["value"])
                    a_t = e["plant"]["friction_asymmetry"]
                    param_rows.append({"case": row["case"], "effect": n, "param": "asymmetry",
                                       "truth": a_t, "found": a_f, "ci95": None,
                                       "rel_err": _rel_err(a_f, a_t), "in_ci": None,
                                       "magnitude": e["magnitude"]})
        fb, fa = con["fit"].get("before", {}), con["fit"].get("after", {})
        red = {s: (fb[s] - fa[s]) / fb[s] for s in fb if s in fa and fb[s]}
        rels = con["fit"].get("relations", {})
        rb, ra = rels.get("before", {}), rels.get("after", {})
        red_rel = {s: (rb[s] - ra[s]) / rb[s] for s in rb if s in ra and rb[s]}
        kept_gate = {k: v for k, v in (row.get("gate") or {}).items() if v.get("kept")}
        per_effect_ok = []
        for v in kept_gate.values():
            both = list(v["reduction"].values()) + list(v.get("relation_reduction", {}).values())
            per_effect_ok.append(bool(both) and max(both) >= 0.10 and min(both) >= -0.02)
        nrmse_rows.append({"case": row["case"], "found": sorted(found),
                           "truth": sorted(truth), "before": fb, "after": fa,
                           "reduction": red,
                           "relation_reduction": red_rel,
                           "best_reduction": max(list(red.values()) + list(red_rel.values()),
                                                 default=0.0),
                           "worst_worsening": -min(list(red.values()) + list(red_rel.values()),
                                                   default=0.0),
                           "per_effect_ok": per_effect_ok,
                           "below_gate": row.get("below_gate", [])})
    # floors: the magnitude above which every single-effect case of that effect is detected
    floors = {}
    for n, pts in detect.items():
        pts.sort()
        if not pts:
            continue
        last_miss = max((m for m, ok, _ in pts if not ok), default=None)
        if last_miss is None:
            floors[n] = {"floor": pts[0][0], "bound": "<=", "tested": len(pts)}
            continue
        above = [m for m, ok, _ in pts if m > last_miss]
        if not above:
            floors[n] = {"floor": None, "bound": "> max tested", "tested": len(pts),
                         "last_miss": last_miss}
        else:
            floors[n] = {"floor": math.sqrt(last_miss * above[0]), "bound": "~",
                         "tested": len(pts), "last_miss": last_miss}
    # targets at >= 3x floor
    def above3(row):
        ok = True
        for e in row["labels"]["effects"]:
            fl = floors.get(e["name"], {}).get("floor")
            if fl is None or e["magnitude"] < 3 * fl:
                ok = False
        return ok and row["labels"]["effects"]

    tp3 = fp3 = fn3 = 0
    for row in rows:
        if above3(row):
            tp3 += len(row["tp"])
            fp3 += len(row["fp"])
            fn3 += len(row["fn"])
    cases3 = {r["case"] for r in rows if above3(r)}
    p3 = [p for p in param_rows if p["case"] in cases3 and p["rel_err"] is not None]
    within = [p["rel_err"] <= 0.2 for p in p3]
    nr3 = [r for r in nrmse_rows if r["case"] in cases3 and r["found"]]
    def gate_ok(r):
        return r["best_reduction"] >= 0.10 and r["worst_worsening"] <= 0.02

    nr_ok = [gate_ok(r) for r in nr3]
    nr_all = [gate_ok(r) for r in nrmse_rows if r["found"]]
    per_eff = [ok for r in nrmse_rows for ok in r["per_effect_ok"]]
    worse = [r["worst_worsening"] <= 0.02 for r in nrmse_rows if r["found"]]
    below = {}
    for r in nrmse_rows:
        for n in r["below_gate"]:
            below[n] = below.get(n, 0) + 1

    def pr_(t, f, n):
        return (t / (t + f) if t + f else None, t / (t + n) if t + n else None)

    prec, rec = pr_(tp, fp, fn)
    prec3, rec3 = pr_(tp3, fp3, fn3)
    return {
        "overall": {"precision": prec, "recall": rec, "tp": tp, "fp": fp, "fn": fn,
                    "unexplained_reports": unexplained},
        "at_3x_floor": {"precision": prec3, "recall": rec3, "tp": tp3, "fp": fp3, "fn": fn3,
                        "cases": len(cases3),
                        "params_within_20pct": (sum(within) / len(within)) if within else None,
                        "params_compared": len(within),
                        "nrmse_down_10pct_and_none_up_2pct":
                            (sum(nr_ok) / len(nr_ok)) if nr_ok else None},
        "nrmse_gate": {"cases_with_effects": len(nr_all),
                       "contract_down_10pct_and_none_up_2pct":
                           (sum(nr_all) / len(nr_all)) if nr_all else None,
                       "kept_effects": len(per_eff),
                       "per_effect_marginal_ok": (sum(per_eff) / len(per_eff)) if per_eff
                       else None,
                       "below_gate_reports": below},
        "null": {"cases": null_cases, "false_effects": null_false},
        "no_signal_worse_than_2pct": (sum(worse) / len(worse)) if worse else None,
        "floors": floors,
        "detection": {n: [{"magnitude": m, "detected": ok, "case": c} for m, ok, c in pts]
                      for n, pts in detect.items()},
        "confusion": confusion,
        "parameters": param_rows,
        "nrmse": nrmse_rows,
    }


def print_table(res, rows, wall, effects=None):
    """Print the scores; ``effects``: name -> spec with ``magnitude_name`` (default: the
    generator's library)."""
    if effects is None:
        from tvc_estimator.diagnosis.generator import EFFECTS as effects

    o, a = res["overall"], res["at_3x_floor"]
    f = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    print(f"cases {len(rows)}  wall {wall:.0f} s  "
          f"diagnose mean {np.mean([r['t_diagnose'] for r in rows]):.1f} s/case  "
          f"errors {sum(1 for r in rows if r['error'])}")
    print(f"overall: precision {f(o['precision'])} recall {f(o['recall'])} "
          f"(tp {o['tp']} fp {o['fp']} fn {o['fn']}; unexplained reports "
          f"{o['unexplained_reports']})")
    print(f">=3x floor ({a['cases']} cases): precision {f(a['precision'])} recall "
          f"{f(a['recall'])}; params within 20 %: {f(a['params_within_20pct'])} of "
          f"{a['params_compared']}; NRMSE -10 % & none +2 %: "
          f"{f(a['nrmse_down_10pct_and_none_up_2pct'])}")
    g = res["nrmse_gate"]
    print(f"NRMSE gate, all {g['cases_with_effects']} cases with effects: contract before/after "
          f"-10 % & none +2 %: {f(g['contract_down_10pct_and_none_up_2pct'])}; per kept effect "
          f"(marginal, {g['kept_effects']}): {f(g['per_effect_marginal_ok'])}; significant but "
          f"below the gate: {g['below_gate_reports'] or 'none'}")
    print(f"null: {res['null']['false_effects']} false effects on {res['null']['cases']} "
          f"cases; kept effects worsening no signal > 2 %: "
          f"{f(res['no_signal_worse_than_2pct'])}")
    print("\nfloors (detection of single effects against magnitude):")
    print(f"  {'effect':22s} {'unit':8s} {'floor':>10s}  detected/tested   magnitudes "
          f"(x = missed, g = significant but below the fit gate)")
    for n, fl in res["floors"].items():
        spec = effects[n]
        pts = res["detection"][n]
        below = {r["case"]: set(r["below_gate"]) for r in res["nrmse"]}
        mags = " ".join(
            f"{p['magnitude']:.3g}"
            f"{'' if p['detected'] else ('g' if n in below.get(p['case'], ()) else 'x')}"
            for p in pts)
        flv = "-" if fl["floor"] is None else f"{fl['floor']:.3g}"
        print(f"  {n:22s} {spec.magnitude_name[:8]:8s} {fl['bound']:>2s}{flv:>8s}  "
              f"{sum(p['detected'] for p in pts)}/{len(pts)}  {mags}")
    print("\nconfusion (truth -> found):")
    for t, row in res["confusion"].items():
        if row:
            print(f"  {t:22s} " + ", ".join(f"{k}:{v}" for k, v in sorted(row.items())))
    print("\nparameter errors (matched effects): median rel. error, share within 20 %:")
    by = {}
    for p in res["parameters"]:
        if p["rel_err"] is not None:
            by.setdefault((p["effect"], p["param"]), []).append(p["rel_err"])
    for (e, pn), errs in sorted(by.items()):
        print(f"  {e:22s} {pn:22s} median {np.median(errs):.3f}  within20 "
              f"{np.mean(np.asarray(errs) <= 0.2):.2f}  n={len(errs)}")
    print("\nNRMSE before -> after (held-out), cases with kept effects:")
    for r in res["nrmse"]:
        if not r["found"]:
            continue
        tr = " ".join(f"{s[:10]}:{-v:+.0%}" for s, v in r["reduction"].items())
        tr += "  relations " + " ".join(f"{s[:10]}:{-v:+.0%}"
                                        for s, v in r["relation_reduction"].items() if v)
        print(f"  {r['case']} truth {','.join(r['truth']) or '-':40s} found "
              f"{','.join(r['found']):40s} NRMSE change {tr}")


def main(argv=None) -> int:
    ap = ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--per-effect", type=int, default=4, help="single-effect cases per effect")
    ap.add_argument("--nulls", type=int, default=6)
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="5 cases on the short suite")
    ap.add_argument("--pot-noise", type=nonnegative_float, default=0.0, metavar="M",
                    help="string-pot noise rms [m] added to the sensors (the main job's "
                         "rig: 5e-6)")
    ap.add_argument("--json", default=None, help="write results (with per-case rows) here")
    ap.add_argument("--labels", default=None, help="write the labels here (never read)")
    args = ap.parse_args(argv)
    items = plan(args.seed, args.per_effect, args.nulls, args.pairs, args.quick)
    for it in items:
        it["short"] = bool(args.quick)
        it["pot_noise"] = args.pot_noise
    t0 = time.perf_counter()
    rows = []
    if args.jobs > 1:
        import multiprocessing as mp

        with mp.get_context("fork").Pool(args.jobs) as pool:
            for k, row in enumerate(pool.imap_unordered(run_case, items)):
                rows.append(row)
                _progress(k, len(items), row)
    else:
        for k, item in enumerate(items):
            row = run_case(item)
            rows.append(row)
            _progress(k, len(items), row)
    rows.sort(key=lambda r: r["case"])
    wall = time.perf_counter() - t0
    res = score(rows)
    print_table(res, rows, wall)
    if args.labels:
        with open(args.labels, "w") as fh:
            json.dump({r["case"]: r["labels"] for r in rows}, fh, indent=1)
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        out = {"wall_s": wall, "settings": vars(args), "results": res,
               "cases": [{k: v for k, v in r.items()} for r in rows]}
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1, default=float)
    return 0


def _progress(k, n, row):
    lab = ",".join(f"{e['name']}={e['magnitude']:.3g}" for e in row["labels"]["effects"]) \
        or "null"
    found = ",".join(e["name"] for e in (row["contract"] or {}).get("effects", [])) or "-"
    error = "  ERROR " + row["error"].splitlines()[0] if row["error"] else ""
    print(f"[{k + 1}/{n}] {row['case']} truth {lab:45s} found {found:40s} "
          f"{row['t_diagnose']:.1f} s{error}",
          file=sys.stderr, flush=True)


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Blind benchmark of the mismatch diagnosis (tvc-diagnose) on the independent reference rig.

``bench/bench_diagnosis.py`` scores the diagnosis on the suite's own generator (the model it
re-simulates: a regression check). This one draws every case from ``bench.reference_rig``, a
second simulator of the rig (RK4, analog current loop, a 5 kHz loop logged at 1 kHz, LuGre
friction, parameters drawn +/-5 % per seed), through its command line, as a test stand would
hand over a campaign: bags, ``rig.json`` (the build sheet) and ``rig.yaml`` (the as-built
model transcribed from it, nominal values only). Per case, in a fresh process:

1. ``python -m bench.reference_rig --out DIR/case_i --seed S (--null | --effect E
   --magnitude M) [--only R ...]``; the labels go to ``DIR/case_i_labels``;
2. the recordings read with ``load_recording(path, **READ_OPTIONS)``, the model with
   ``load_models(rig.yaml)`` (what ``tvc-diagnose --params rig.yaml`` does), ``diagnose``
   in-process, timed (wall and CPU) with the process's peak memory (``getrusage``);
3. only then the labels read, for the scoring.

Scoring is bench_diagnosis.py's (:func:`bench_diagnosis.score`, imported): precision / recall
of effect names, confusion, parameter errors of matched effects (its ``COMPARED``), detection
floors and the targets at >= 3x the floor, held-out NRMSE before/after. Added here: the null
target (no false effect *and* verdict ``consistent``), the NRMSE cut on a signal or relation
the hidden effect touches (:data:`TOUCHES`, from where it enters the rig's physics), and the
cost per case against issue 10's target (a whole campaign in < 60 s and < 500 MB).

Names and parameters: the rig hides effects by the contract's names (:data:`EFFECTS` of
``bench.reference_rig.campaign``), so names compare directly. Parameters compared: backlash
``width_m``; Coulomb ``coulomb_N`` and ``static_N`` (the rig's LuGre also has a Stribeck
velocity and bristles, which the contract does not: not compared); ``offset_N`` (signed, in
the load cell on both sides); mode ``frequency_hz`` and ``damping_ratio`` (its ``mass_ratio``
is the rig's magnitude, not compared); saturation: the rig cuts a share of its peak drive
voltage (magnitude ``share_cut``), i.e. an amplifier limit ``voltage_limit_V`` = 30 V (1 -
share), compared with the contract's ``voltage_limit_V``; a contract ``current_limit_A`` has
no counterpart (the rig's current limit is the sheet's 30 A, no effect). The rig's ``where``
differs for the force offset (``sensors``; the contract's library says ``transmission``);
scoring is by name.

Run (default plan: 4 nulls, 3 cases per effect = 22 cases)::

    .venv/bin/python bench/bench_reference_diagnosis.py --jobs 1 --json out/bench_ref.json

A cheaper one on three recordings::

    .venv/bin/python bench/bench_reference_diagnosis.py --nulls 2 --per-effect 1 \\
        --effects coulomb_friction,force_offset --recordings braced,ring_down,step \\
        --json out/bench_ref.json

``--rescore OUT.json`` scores the stored cases again (no diagnosis).
``--scheduler tcp://HOST:PORT`` runs the cases on a Dask cluster's workers instead of
``--jobs`` local processes (:mod:`tvc_common.batch`; workers started with this workspace and
the repository root on their PYTHONPATH): the same contracts (each case has its own seed);
the peak memory is then the worker's so far, not the case's alone.
``--quick``: 1 null and 2 effect cases on braced, ring_down and step (unless --recordings).
``--recordings shows``: each effect case on the experiments it shows in (:data:`SHOWS_IN`),
nulls on all of those of the plan's effects.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from bench.bench_diagnosis import diagnose_blind, print_table, score  # noqa: E402
from bench.reference_rig.asbuilt import MODEL_FILE  # noqa: E402
from bench.reference_rig.campaign import EFFECTS, PEAK_VOLTAGE  # noqa: E402
from tvc_common.batch import BatchError, Failed, run_batch  # noqa: E402
from tvc_common.output import atomic_write_text, write_json  # noqa: E402
from tvc_common.progress import Progress  # noqa: E402

#: Where each hidden effect enters the rig (model.py, sensors.py): the contract's closed-loop
#: signals and subsystem relations it changes. A kept effect should cut the held-out NRMSE
#: of one of these by >= 10 %.
TOUCHES = {
    "coulomb_friction": ("actuator_position", "motor_current", "current_command",
                         "actuator_mechanics"),
    "gear_backlash": ("actuator_position", "motor_current", "load_force", "actuator_mechanics"),
    "mount_backlash": ("load_force", "pendulum_position", "transmission"),
    "force_offset": ("load_force", "current_command", "transmission"),
    "saturation": ("motor_voltage", "motor_current", "actuator_position", "motor_electrics"),
    "unmodeled_mode": ("pendulum_position", "load_force", "pendulum"),
}

#: The rig's experiments (its own names, as ``--only`` takes them) each effect shows in:
#: reversals and slow motion for friction and play, small forces for the mount's play, the
#: fastest triangle for the voltage limit (its back emf is the campaign's peak voltage),
#: hammer blows and the sweep for a mode, everything for an offset.
SHOWS_IN = {
    "coulomb_friction": ("triangle", "step", "stepped_sine"),
    "gear_backlash": ("triangle", "ring_down", "step"),
    "mount_backlash": ("triangle", "braced", "ring_down"),
    "force_offset": ("braced", "triangle", "step"),
    "saturation": ("triangle_45mms", "stepped_sine", "step"),
    "unmodeled_mode": ("ring_down", "sweep"),
}

QUICK_RECORDINGS = ("braced", "ring_down", "step")

#: Issue 10's cost target for a whole campaign (about 75 s of recordings at 1 kHz).
TARGET_SECONDS, TARGET_MB = 60.0, 500.0

#: Parameters that cannot be compared, per effect (reported with the table).
NOT_COMPARED = {
    "coulomb_friction": "the rig's Stribeck velocity and LuGre bristles (no contract field)",
    "saturation": f"current_limit_A (the rig limits the voltage: {PEAK_VOLTAGE:g} V (1 - "
                  "share_cut)); compared: voltage_limit_V",
    "unmodeled_mode": "mass_ratio (the rig's magnitude; optional in the contract)",
}


def magnitude(name: str, q: float) -> float:
    """The magnitude at quantile ``q`` of the effect's range, log-spaced (concealed .. clear)."""
    e = EFFECTS[name]
    return math.exp(math.log(e.low) + q * (math.log(e.high) - math.log(e.low)))


def plan(seed: int, per_effect: int, nulls: int, effects, quick: bool, recordings):
    """The cases: nulls, then each effect at ``per_effect`` stratified magnitudes (seeded)."""
    rng = np.random.default_rng(seed)
    names = sorted(effects)
    if quick:
        cases = [{"effect": None, "q": None}] + [{"effect": n, "q": 0.8} for n in names[:2]]
    else:
        cases = [{"effect": None, "q": None} for _ in range(nulls)]
        for name in names:
            qs = (np.arange(per_effect) + rng.uniform(0.1, 0.9, per_effect)) / max(per_effect, 1)
            cases += [{"effect": name, "q": float(q)} for q in qs]
    if quick and not recordings:
        recordings = list(QUICK_RECORDINGS)
    union = sorted({r for n in names for r in SHOWS_IN[n]})
    for i, c in enumerate(cases):
        c["seed"] = seed * 10000 + i
        c["case"] = f"case_{i:03d}"
        c["magnitude"] = None if c["effect"] is None else magnitude(c["effect"], c["q"])
        if recordings == ["shows"]:
            c["only"] = list(SHOWS_IN[c["effect"]]) if c["effect"] else union
        else:
            c["only"] = list(recordings or [])
    return cases


def rig_command(item, out: str, labels: str):
    """The reference rig's command line for one case."""
    cmd = [sys.executable, "-m", "bench.reference_rig", "--out", out, "--labels", labels,
           "--seed", str(item["seed"]), "--quiet"]
    if item["effect"] is None:
        cmd.append("--null")
    else:
        cmd += ["--effect", item["effect"], "--magnitude", repr(item["magnitude"])]
    for name in item["only"]:
        cmd += ["--only", name]
    return cmd


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0   # Linux: kB


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def run_case(item):
    """Generate one campaign with the rig, diagnose it blind, then read its labels."""
    from tvc_estimator.diagnosis.prepared import READ_OPTIONS
    from tvc_estimator.model.paper_params import load_models
    from tvc_estimator.recording.reader import load_recording

    base = item["keep"] or tempfile.mkdtemp(prefix="bench_ref_")
    out = os.path.join(base, item["case"])
    lab_dir = out + "_labels"
    for d in (out, lab_dir):
        shutil.rmtree(d, ignore_errors=True)
    row = {"case": item["case"], "seed": item["seed"], "only": item["only"],
           "contract": None, "error": None, "t_diagnose": 0.0, "trials": [], "gate": {},
           "below_gate": []}
    t0 = time.perf_counter()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [ROOT] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    gen = subprocess.run(rig_command(item, out, lab_dir), cwd=ROOT, env=env,
                         capture_output=True, text=True)
    row["t_generate"] = time.perf_counter() - t0
    if gen.returncode != 0:
        row["error"] = f"reference rig failed: {gen.stderr.strip().splitlines()[-1:]}"
        row["labels"] = {"effects": [], "verdict": "error"}
        return row
    mb0, cpu0 = _peak_mb(), _cpu_s()
    t0 = time.perf_counter()
    try:
        plant, ctrl, _ = load_models(os.path.join(out, MODEL_FILE), require_plant=True)
        recs = [(name, load_recording(os.path.join(out, name), **READ_OPTIONS))
                for name in sorted(os.listdir(out)) if os.path.isdir(os.path.join(out, name))]
    except Exception as exc:  # an unreadable campaign is a miss, reported, not a stop
        recs, row["error"] = None, f"reading: {type(exc).__name__}: {exc}"
    row["t_read"] = time.perf_counter() - t0
    if recs is not None:
        row.update(diagnose_blind(recs, plant, ctrl))
        row["recordings"] = [name for name, _ in recs]
    row["cpu_diagnose"] = _cpu_s() - cpu0
    row["peak_mb"] = _peak_mb()
    row["peak_mb_before_read"] = mb0
    # the truth, read only now that the diagnosis is done
    with open(os.path.join(lab_dir, "labels.json"), encoding="utf-8") as fh:
        row["labels"] = json.load(fh)
    row["recorded_s"] = float(sum(row["labels"]["recordings"][n]["duration"]
                                  for n in row.get("recordings", [])))
    if not item["keep"]:
        shutil.rmtree(base, ignore_errors=True)
    return row


def reference_score(rows):
    """bench_diagnosis's scores on the rig's effect names, and this benchmark's additions."""
    res = score(rows, names=EFFECTS)
    nulls = [r for r in rows if not r["labels"]["effects"]]
    consistent = sum(1 for r in nulls if (r["contract"] or {}).get("verdict") == "consistent")
    res["null"].update({"consistent": consistent,
                        "unexplained": sum(1 for r in nulls for e in (r["contract"] or {})
                                           .get("effects", []) if e["name"] == "unexplained")})
    touched = []
    by_case = {n["case"]: n for n in res["nrmse"]}
    for r in rows:
        eff = r["labels"]["effects"]
        if len(eff) != 1 or eff[0]["name"] not in r.get("tp", []):
            continue
        n = by_case[r["case"]]
        reds = {**n["reduction"], **n["relation_reduction"]}
        on = {s: v for s, v in reds.items() if s in TOUCHES[eff[0]["name"]]}
        best = max(on.values(), default=None)
        touched.append({"case": r["case"], "effect": eff[0]["name"], "best_touched": best,
                        "signal": max(on, key=on.get) if on else None,
                        "ok": best is not None and best >= 0.10})
    res["nrmse_touched"] = touched
    cost = [{"case": r["case"], "recordings": len(r.get("recordings", [])),
             "recorded_s": r.get("recorded_s"), "t_read": r.get("t_read"),
             "t_diagnose": r["t_diagnose"], "cpu_diagnose": r.get("cpu_diagnose"),
             "peak_mb": r.get("peak_mb")} for r in rows]
    res["cost"] = cost
    res["not_compared"] = NOT_COMPARED
    return res


def _f(v, fmt="{:.2f}"):
    return "-" if v is None else fmt.format(v)


def _count(share, n):
    return "-" if share is None else f"{round(share * n)}"


def markdown(res, rows, settings) -> str:
    """The summary table (the README's), the per-case table and the floors."""
    o, a, n = res["overall"], res["at_3x_floor"], res["null"]
    g = res["nrmse_gate"]
    tch = res["nrmse_touched"]
    lines = [f"Reference rig, seed {settings['seed']}, {len(rows)} cases "
             f"({n['cases']} nulls), recordings: {settings['recordings'] or 'all'}.", "",
             "| | reference rig | target |", "| --- | --- | --- |",
             f"| precision / recall, all cases | {_f(o['precision'])} / {_f(o['recall'])} "
             f"(tp {o['tp']}, fp {o['fp']}, fn {o['fn']}) | |",
             f"| precision / recall at >= 3x the floor | {_f(a['precision'])} / "
             f"{_f(a['recall'])} ({a['cases']} cases) | 0.90 / 0.90 |",
             f"| parameters within 20 % (>= 3x floor) | "
             f"{_count(a['params_within_20pct'], a['params_compared'])} of "
             f"{a['params_compared']} | all |",
             f"| NRMSE -10 % on a touched signal (matched single effects) | "
             f"{sum(t['ok'] for t in tch)} of {len(tch)} | all |",
             f"| contract NRMSE -10 % & none +2 % (cases with effects) | "
             f"{_count(g['contract_down_10pct_and_none_up_2pct'], g['cases_with_effects'])} "
             f"of {g['cases_with_effects']} | |",
             f"| nulls: false effects / `consistent` | {n['false_effects']} false, "
             f"{n['unexplained']} unexplained in {n['cases']}; {n['consistent']} of "
             f"{n['cases']} consistent | 0 / all |",
             f"| errors (crashes) | {sum(1 for r in rows if r['error'])} | 0 |", "",
             "| case | truth | found | verdict | recordings (s) | read s | diagnose s (CPU) "
             "| peak MB |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r, c in zip(rows, res["cost"]):
        truth = ",".join(f"{e['name']}={e['magnitude']:.3g}" for e in r["labels"]["effects"])
        con = r["contract"] or {}
        found = ",".join(e["name"] for e in con.get("effects", [])) or "-"
        lines.append(f"| {r['case']} | {truth or 'null'} | {found} | "
                     f"{con.get('verdict', 'error')} | {c['recordings']} "
                     f"({_f(c['recorded_s'], '{:.1f}')}) | {_f(c['t_read'], '{:.1f}')} | "
                     f"{_f(c['t_diagnose'], '{:.0f}')} ({_f(c['cpu_diagnose'], '{:.0f}')}) | "
                     f"{_f(c['peak_mb'], '{:.0f}')} |")
    lines += ["", f"Cost target (issue 10): a whole campaign in < {TARGET_SECONDS:g} s and "
                  f"< {TARGET_MB:g} MB on 2 cores.", "",
              "| effect | floor | detected / tested | magnitudes (x: missed, g: significant "
              "but below the fit gate) |", "| --- | --- | --- | --- |"]
    below = {r["case"]: set(r["below_gate"]) for r in res["nrmse"]}
    for name, fl in res["floors"].items():
        pts = res["detection"][name]
        mags = " ".join(
            f"{p['magnitude']:.3g}"
            f"{'' if p['detected'] else ('g' if name in below.get(p['case'], ()) else 'x')}"
            for p in pts)
        lines.append(f"| {name} ({EFFECTS[name].magnitude_name}) | {fl['bound']} "
                     f"{_f(fl['floor'], '{:.3g}')} | {sum(p['detected'] for p in pts)}/"
                     f"{len(pts)} | {mags} |")
    lines += ["", "Not compared: " + "; ".join(f"{k}: {v}" for k, v in NOT_COMPARED.items())]
    return "\n".join(lines) + "\n"


def _progress_line(k, n, row):
    lab = ",".join(f"{e['name']}={e['magnitude']:.3g}" for e in row["labels"]["effects"]) \
        or "null"
    con = row["contract"] or {}
    found = ",".join(e["name"] for e in con.get("effects", [])) or "-"
    error = "  ERROR " + row["error"].splitlines()[0] if row["error"] else ""
    return (f"[{k + 1}/{n}] {row['case']} truth {lab:30s} found {found:40s} "
            f"{con.get('verdict', 'error'):11s} {row['t_diagnose']:.0f} s "
            f"{row.get('peak_mb') or 0:.0f} MB{error}")


def _parse(argv):
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="example:\n  .venv/bin/python bench/bench_reference_diagnosis.py --nulls 2 "
               "--per-effect 1 --effects coulomb_friction,force_offset --recordings "
               "braced,ring_down,step --json out/bench_ref.json\n  "
               ".venv/bin/python bench/bench_reference_diagnosis.py --quick",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--nulls", type=int, default=4)
    ap.add_argument("--per-effect", type=int, default=3, help="cases per effect")
    ap.add_argument("--effects", default=None,
                    help=f"comma list (default all: {','.join(sorted(EFFECTS))})")
    ap.add_argument("--recordings", default=None,
                    help="comma list of recordings or experiments of the rig (its --only), or "
                         "'shows' (each effect's experiments); default all")
    ap.add_argument("--jobs", type=int, default=1, help="cases in parallel (processes)")
    ap.add_argument("--scheduler", metavar="ADDRESS", default=None,
                    help="run the cases on this Dask distributed scheduler's workers "
                         "(tcp://host:port) instead of --jobs local processes")
    ap.add_argument("--quiet", action="store_true",
                    help="no progress on stderr (one line per finished case; on a terminal "
                         "also cases done, elapsed and time left)")
    ap.add_argument("--quick", action="store_true",
                    help="1 null + 2 effect cases on braced, ring_down, step")
    ap.add_argument("--json", default=None, help="write results and per-case rows here")
    ap.add_argument("--markdown", default=None, help="write the tables here (default: beside "
                    "--json, .md)")
    ap.add_argument("--keep", default=None, metavar="DIR",
                    help="keep each case's campaign and labels under DIR")
    ap.add_argument("--rescore", default=None, metavar="JSON",
                    help="score the cases stored in an earlier --json again (no diagnosis)")
    args = ap.parse_args(argv)
    args.effects = [e for e in (args.effects or ",".join(sorted(EFFECTS))).split(",") if e]
    bad = [e for e in args.effects if e not in EFFECTS]
    if bad:
        ap.error(f"--effects: unknown {', '.join(bad)} (the rig's: {', '.join(sorted(EFFECTS))})")
    args.recordings = [r for r in (args.recordings or "").split(",") if r]
    return args


def main(argv=None) -> int:
    args = _parse(argv)
    if args.rescore:
        with open(args.rescore, encoding="utf-8") as fh:
            stored = json.load(fh)
        return _report(stored["cases"], stored["wall_s"], stored["settings"], args)
    items = plan(args.seed, args.per_effect, args.nulls, args.effects, args.quick,
                 args.recordings)
    keep = os.path.abspath(args.keep) if args.keep else None
    if keep:
        os.makedirs(keep, exist_ok=True)
    for it in items:
        it["keep"] = keep
    t0 = time.perf_counter()
    progress = Progress(len(items), label="cases", parallel=max(1, args.jobs),
                        quiet=args.quiet)
    # by this module's name, not __main__'s: what a worker (spawned or a cluster's) imports
    import bench.bench_reference_diagnosis as this
    finished = []

    def row_of(i, r):
        if isinstance(r, Failed):   # the worker died under it: a row with its error
            it = items[i]
            return {"case": it["case"], "seed": it["seed"], "only": it["only"],
                    "contract": None, "error": f"worker: {r.error}", "t_diagnose": 0.0,
                    "trials": [], "gate": {}, "below_gate": [],
                    "labels": {"effects": [], "verdict": "error"}}
        return r

    def log(i, r):
        progress.log(_progress_line(len(finished), len(items), row_of(i, r)))
        finished.append(i)

    # a fresh process per case: the peak memory is that case's, as one tvc-diagnose run's
    try:
        with progress:
            rows = [row_of(i, r) for i, r in enumerate(run_batch(
                this.run_case, items, jobs=args.jobs, scheduler=args.scheduler,
                progress=progress, names=[it["case"] for it in items], on_result=log,
                fresh=True))]
    except BatchError as exc:    # no scheduler there, or no worker: nothing ran
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return _report(rows, time.perf_counter() - t0, dict(vars(args)), args)


def _report(rows, wall, settings, args) -> int:
    """Score, print, and write the JSON (``--json``) and the markdown tables."""
    res = reference_score(rows)
    print_table(res, rows, wall, effects=EFFECTS)
    md = markdown(res, rows, settings)
    print("\n" + md)
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        write_json(args.json, {"wall_s": wall, "settings": settings, "results": res,
                               "cases": rows})
    md_path = args.markdown or (os.path.splitext(args.json)[0] + ".md" if args.json else None)
    if md_path:
        atomic_write_text(md_path, md)
    return 0


if __name__ == "__main__":
    sys.exit(main())

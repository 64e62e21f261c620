#!/usr/bin/env python3
"""Coverage of the estimator's 95 % intervals on the independent reference rig (issue 11).

An interval is honest when it holds the truth about as often as it says: a 95 % interval in
about 95 % of campaigns. On data from our own plant the intervals carry only the noise the
model knows; a foreign rig adds systematic errors (unsettled legs, discretisation, sensor
resolution). This benchmark draws N seeded null campaigns from ``bench.reference_rig`` (a
second simulator of the rig, drawn +/-5 % per seed) and, per campaign, in a fresh process:

1. ``python -m bench.reference_rig --out DIR/case_i --seed S --null --quiet``: bags, and
   ``rig.yaml`` (the as-built model, gravity spring on); the labels go to ``DIR/case_i_labels``;
2. the estimator run in-process as ``tvc-estimate DIR/case_i/*/ --params DIR/case_i/rig.yaml``
   does (:func:`~tvc_estimator.experiments.campaign.load_runs`,
   :func:`~tvc_estimator.experiments.campaign.estimate_campaign`; the rig's experiment names
   are recognised without a mapping file);
3. only then the labels read (``expected_estimates``).

Per estimate (:data:`COMPARED`: the estimator's name -> the label's): the median relative
error, the median interval half-width (relative), and the coverage, the share of campaigns
whose 95 % interval holds the label, with its Clopper-Pearson 95 % interval.

Run (20 campaigns, two at a time)::

    .venv/bin/python bench/bench_reference_estimator.py --campaigns 20 --jobs 2 \\
        --json out/bench_ref_est.json

``--scheduler tcp://HOST:PORT`` runs the campaigns on a Dask cluster's workers instead
(:mod:`tvc_common.batch`; started with this workspace and the repository root on their
PYTHONPATH): the same rows, each campaign seeded by its own seed.

``--rescore A.json [B.json ...]`` scores the stored rows again, pooled (no generation, no
estimation). ``--keep DIR`` keeps the campaigns; ``--reuse DIR`` estimates kept campaigns again
(after a change to the estimator) without generating them.
"""

from __future__ import annotations

import argparse
import json
import os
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
from scipy import stats  # noqa: E402

from bench.reference_rig.asbuilt import MODEL_FILE  # noqa: E402
from tvc_common.batch import BatchError, Failed, run_batch  # noqa: E402
from tvc_common.output import atomic_write_text, write_json  # noqa: E402
from tvc_common.progress import Progress  # noqa: E402

#: The estimator's parameter -> the label (``expected_estimates``) it estimates. The load
#: cell's b2 is the attached one (the friction runs'), the decrement's the detached free
#: swing's; eq. 16's spring rate is the braced one's, through the resonance.
COMPARED = {
    "b1_plus_b2": "b1_plus_b2",
    "b1": "b1",
    "b2_load_cell": "b2_attached",
    "b2_decrement": "b2_free_swing",
    "spring_rate": "spring_rate",
    "spring_rate_eq16": "spring_rate",
}


def rig_command(seed: int, out: str, labels: str):
    """The reference rig's command line for one null campaign."""
    return [sys.executable, "-m", "bench.reference_rig", "--out", out, "--labels", labels,
            "--seed", str(seed), "--null", "--quiet"]


def estimate_blind(out: str):
    """The estimator on one campaign directory, as ``tvc-estimate DIR/*/ --params
    DIR/rig.yaml``: the parameters (name -> value, std, ci95) and the report's errors."""
    from tvc_estimator.experiments.campaign import estimate_campaign, load_runs
    from tvc_estimator.model.paper_params import load_models

    model_file = os.path.join(out, MODEL_FILE)
    prior, _, _ = load_models(model_file)
    with open(model_file, encoding="utf-8") as fh:
        params_text = fh.read()
    paths = [os.path.join(out, n) for n in sorted(os.listdir(out))
             if os.path.isdir(os.path.join(out, n))]
    runs, unreadable = load_runs(paths)
    campaign = estimate_campaign(runs, prior, None, params_text)
    params = {k: {"value": v["value"], "std": v["std"], "ci95": list(v["ci95"])}
              for k, v in campaign.report.parameters.items()}
    return params, list(unreadable) + list(campaign.report.errors)


def run_case(item):
    """Generate one null campaign, estimate it blind, then read its labels."""
    base = item["keep"] or tempfile.mkdtemp(prefix="bench_ref_est_")
    out = os.path.join(base, item["case"])
    lab_dir = out + "_labels"
    for d in (out, lab_dir):
        shutil.rmtree(d, ignore_errors=True)
    row = {"case": item["case"], "seed": item["seed"], "error": None, "params": {},
           "run_errors": []}
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [ROOT] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    t0 = time.perf_counter()
    gen = subprocess.run(rig_command(item["seed"], out, lab_dir), cwd=ROOT, env=env,
                         capture_output=True, text=True)
    row["t_generate"] = time.perf_counter() - t0
    if gen.returncode != 0:
        row["error"] = f"reference rig failed: {gen.stderr.strip().splitlines()[-1:]}"
        row["labels"] = {}
        return row
    t0 = time.perf_counter()
    try:
        row["params"], row["run_errors"] = estimate_blind(out)
    except Exception as exc:  # a crash is a row with its error, not a stop of the bench
        row["error"] = f"estimation: {type(exc).__name__}: {exc}"
    row["t_estimate"] = time.perf_counter() - t0
    # the truth, read only now that the estimation is done
    with open(os.path.join(lab_dir, "labels.json"), encoding="utf-8") as fh:
        row["labels"] = json.load(fh)["expected_estimates"]
    if not item["keep"]:
        shutil.rmtree(base, ignore_errors=True)
    return row


def clopper_pearson(k: int, n: int, level: float = 0.95):
    """The exact binomial interval of a share ``k / n``."""
    a = 1.0 - level
    lo = 0.0 if k == 0 else float(stats.beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(stats.beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def score(rows):
    """Per compared estimate: campaigns with it, median relative error (signed and
    absolute), median relative half-width, z = error / std, and the coverage."""
    res = {}
    for name, label in COMPARED.items():
        got = [(r["params"][name], r["labels"][label]) for r in rows
               if name in r.get("params", {}) and label in r.get("labels", {})]
        if not got:
            res[name] = {"label": label, "n": 0}
            continue
        rel = np.array([(p["value"] - t) / t for p, t in got])
        half = np.array([(p["ci95"][1] - p["ci95"][0]) / 2 / abs(t) for p, t in got])
        z = np.array([(p["value"] - t) / p["std"] if p["std"] > 0 else np.inf
                      for p, t in got])
        held = sum(1 for p, t in got if p["ci95"][0] <= t <= p["ci95"][1])
        lo, hi = clopper_pearson(held, len(got))
        res[name] = {"label": label, "n": len(got), "held": held, "coverage": held / len(got),
                     "coverage_ci95": [lo, hi],
                     "median_rel_error": float(np.median(rel)),
                     "median_abs_rel_error": float(np.median(np.abs(rel))),
                     "median_rel_halfwidth": float(np.median(half)),
                     "median_abs_z": float(np.median(np.abs(z)))}
    return res


def markdown(res, rows) -> str:
    """The coverage table (the README's)."""
    lines = [f"{len(rows)} null campaigns of the reference rig (seeds "
             f"{rows[0]['seed']}..{rows[-1]['seed']}), prior rig.yaml; "
             f"{sum(1 for r in rows if r['error'])} crashed.", "",
             "| estimate | label | campaigns | median error | median \\|error\\| | "
             "median half-width | median \\|z\\| | coverage (95 % CI) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, s in res.items():
        if not s["n"]:
            lines.append(f"| {name} | {s['label']} | 0 | - | - | - | - | - |")
            continue
        lo, hi = s["coverage_ci95"]
        lines.append(
            f"| {name} | {s['label']} | {s['n']} | {100 * s['median_rel_error']:+.2g} % | "
            f"{100 * s['median_abs_rel_error']:.2g} % | "
            f"{100 * s['median_rel_halfwidth']:.2g} % | "
            f"{s['median_abs_z']:.2f} | {s['held']}/{s['n']} = {s['coverage']:.0%} "
            f"({lo:.0%}-{hi:.0%}) |")
    return "\n".join(lines) + "\n"


def _progress_line(k, n, row):
    err = f"  ERROR {row['error']}" if row["error"] else ""
    return (f"[{k + 1}/{n}] {row['case']} seed {row['seed']}: generate "
            f"{row.get('t_generate', 0):.0f} s, estimate {row.get('t_estimate', 0):.0f} s, "
            f"{len(row['params'])} estimates{err}")


def _parse(argv):
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="example:\n  .venv/bin/python bench/bench_reference_estimator.py --campaigns 20 "
               "--jobs 2 --json out/bench_ref_est.json\n  "
               ".venv/bin/python bench/bench_reference_estimator.py --rescore "
               "out/bench_ref_est.json",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--campaigns", type=int, default=20, help="null campaigns (default 20)")
    ap.add_argument("--seed", type=int, default=1, help="first campaign's seed (default 1); "
                                                        "campaign i has seed + i")
    ap.add_argument("--jobs", type=int, default=1, help="campaigns in parallel (processes)")
    ap.add_argument("--scheduler", metavar="ADDRESS", default=None,
                    help="run the campaigns on this Dask distributed scheduler's workers "
                         "(tcp://host:port) instead of --jobs local processes")
    ap.add_argument("--quiet", action="store_true",
                    help="no progress on stderr (one line per finished campaign; on a terminal "
                         "also campaigns done, elapsed and time left)")
    ap.add_argument("--json", default=None, help="write the scores and per-campaign rows here")
    ap.add_argument("--markdown", default=None, help="write the table here (default: beside "
                    "--json, .md)")
    ap.add_argument("--keep", default=None, metavar="DIR",
                    help="keep each campaign and its labels under DIR")
    ap.add_argument("--reuse", default=None, metavar="DIR",
                    help="estimate the campaigns already kept under DIR (by --keep) instead of "
                         "generating them")
    ap.add_argument("--rescore", default=None, metavar="JSON", nargs="+",
                    help="score the rows stored in earlier --json files again, pooled (e.g. "
                         "two runs of different --seed)")
    args = ap.parse_args(argv)
    if args.campaigns < 1:
        ap.error("--campaigns must be at least 1")
    return args


def reuse_case(item):
    """Estimate a kept campaign again (after a change to the estimator), labels after."""
    out = os.path.join(item["reuse"], item["case"])
    row = {"case": item["case"], "seed": item["seed"], "error": None, "params": {},
           "run_errors": [], "t_generate": 0.0}
    t0 = time.perf_counter()
    try:
        row["params"], row["run_errors"] = estimate_blind(out)
    except Exception as exc:  # a crash is a row with its error, not a stop of the bench
        row["error"] = f"estimation: {type(exc).__name__}: {exc}"
    row["t_estimate"] = time.perf_counter() - t0
    with open(out + "_labels/labels.json", encoding="utf-8") as fh:
        row["labels"] = json.load(fh)["expected_estimates"]
    return row


def main(argv=None) -> int:
    args = _parse(argv)
    if args.rescore:
        rows, wall, settings = [], 0.0, []
        for path in args.rescore:
            with open(path, encoding="utf-8") as fh:
                stored = json.load(fh)
            rows += stored["cases"]
            wall += stored["wall_s"]
            settings.append(stored["settings"])
        rows.sort(key=lambda r: r["seed"])
        return _report(rows, wall, {"pooled": settings}, args)
    keep = os.path.abspath(args.keep) if args.keep else None
    reuse = os.path.abspath(args.reuse) if args.reuse else None
    if keep:
        os.makedirs(keep, exist_ok=True)
    items = [{"case": f"case_{i:03d}", "seed": args.seed + i, "keep": keep, "reuse": reuse}
             for i in range(args.campaigns)]
    if reuse:
        missing = [it["case"] for it in items if not os.path.isdir(os.path.join(reuse,
                                                                                it["case"]))]
        if missing:
            print(f"error: --reuse {args.reuse}: no campaign {missing[0]} (keep them first "
                  "with --keep)", file=sys.stderr)
            return 2
    t0 = time.perf_counter()
    progress = Progress(len(items), label="campaigns", parallel=max(1, args.jobs),
                        quiet=args.quiet)
    # by this module's name, not __main__'s: what a worker (spawned or a cluster's) imports
    import bench.bench_reference_estimator as this
    finished = []

    def row_of(i, r):
        if isinstance(r, Failed):   # the worker died under it: a row with its error
            return {"case": items[i]["case"], "seed": items[i]["seed"], "params": {},
                    "run_errors": [], "labels": {}, "error": f"worker: {r.error}"}
        return r

    def log(i, r):
        progress.log(_progress_line(len(finished), len(items), row_of(i, r)))
        finished.append(i)

    # a fresh process per campaign (as a user's run of the tools)
    try:
        with progress:
            rows = [row_of(i, r) for i, r in enumerate(run_batch(
                this.reuse_case if reuse else this.run_case, items, jobs=args.jobs,
                scheduler=args.scheduler, progress=progress, names=[it["case"] for it in items],
                on_result=log, fresh=True))]
    except BatchError as exc:    # no scheduler there, or no worker: nothing ran
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return _report(rows, time.perf_counter() - t0, dict(vars(args)), args)


def _report(rows, wall, settings, args) -> int:
    """Score, print, and write the JSON (``--json``) and the markdown table."""
    res = score(rows)
    md = markdown(res, rows)
    print(md + f"\nwall {wall:.0f} s")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        write_json(args.json, {"wall_s": wall, "settings": settings, "results": res,
                               "cases": rows})
    md_path = args.markdown or (os.path.splitext(args.json)[0] + ".md" if args.json else None)
    if md_path:
        atomic_write_text(md_path, md)
    return 1 if any(r["error"] for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())

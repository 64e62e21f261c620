"""Command line: write one campaign of the reference rig as bags, the truth apart.

    python -m bench.reference_rig --out DIR --seed N [--effect NAME [--magnitude X]] [--null]
        [--jobs N | --scheduler tcp://HOST:PORT]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from typing import List, Optional, Sequence

import numpy as np

from tvc_common.errors import ArgumentParser, finite_float, nonnegative_float, positive_float
from tvc_common.output import write_json
from tvc_common.progress import Progress
from tvc_estimator.recording.bag import write_bag

from .asbuilt import MODEL_FILE, write_model_file
from .campaign import EFFECTS, SUITE_NAMES, campaign_plan, make_campaign, rig_sheet
from .controller import ControllerBuild, Gains
from .integrate import MIN_SUBSTEPS
from .sensors import LOGGED_TOPICS, SensorSpec

EXAMPLES = """\
examples:
  python -m bench.reference_rig --out out/refrig/null_1 --seed 1 --null
  python -m bench.reference_rig --out out/refrig/gear_2 --seed 2 --effect gear_backlash \\
      --magnitude 20e-6
  python -m bench.reference_rig --out out/refrig/blind_3 --seed 3       (effect drawn, or none)
  python -m bench.reference_rig --out out/refrig/q --seed 4 --null --names suite \\
      --topic-rate /tvc/string_pot=500 --jitter 20e-6 --current-loop digital
  python -m bench.reference_rig --out out/refrig/c_5 --seed 5 --null --jobs 2
  python -m bench.reference_rig --out out/refrig/d_5 --seed 5 --null \\
      --scheduler tcp://127.0.0.1:8786     (a Dask cluster's workers; the same bags)

Writes OUT/<recording>/ (one rosbag2 bag per recording, the topic contract of docs/topics.md),
OUT/rig.json (the rig's build sheet: controller implementation, sensor datasheets, nominal
values), OUT/rig.yaml (the as-built model file transcribed from it, for tvc-diagnose --params)
and LABELS/labels.json (the truth: drawn parameters, hidden effect and magnitude,
sensor offsets). LABELS defaults to OUT_labels beside OUT; tools under test never read it.
Effects: """ + ", ".join(EFFECTS) + ". Experiments (this rig's names -> the suite's): " + \
    ", ".join(f"{k} -> {v}" for k, v in SUITE_NAMES.items()) + "."


def _parse(argv: Optional[Sequence[str]]) -> argparse.Namespace:
    ap = ArgumentParser(
        prog="python -m bench.reference_rig",
        description="Simulate one test campaign on an independent model of the paper's rig "
                    "(RK4 at >= 10x the 5 kHz loop, analog current loop, 1 kHz logging, "
                    "linear parameters a few percent off nominal) and write it as bags.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="directory for the bags (must not exist, or "
                    "be empty)")
    ap.add_argument("--seed", type=int, required=True, help="campaign seed (every draw)")
    ap.add_argument("--effect", choices=sorted(EFFECTS), help="hide this effect")
    ap.add_argument("--magnitude", type=finite_float, help="its magnitude (SI; default drawn "
                    "log-uniformly in the effect's range)")
    ap.add_argument("--null", action="store_true", help="no hidden effect (a null rig)")
    ap.add_argument("--labels", help="directory for labels.json (default OUT_labels)")
    ap.add_argument("--names", choices=("foreign", "suite"), default="foreign",
                    help="experiment names in the descriptions (default foreign)")
    ap.add_argument("--spread", type=nonnegative_float, default=0.05,
                    help="linear parameters uniform within +/- this share (default 0.05)")
    ap.add_argument("--current-loop", choices=("analog", "digital"), default="analog")
    ap.add_argument("--loop-rate", type=positive_float, default=5000.0, help="control rate [Hz]")
    ap.add_argument("--log-rate", type=positive_float, default=1000.0, help="logging rate [Hz]")
    ap.add_argument("--topic-rate", action="append", default=[], metavar="TOPIC=HZ",
                    help="logging rate of one topic (repeatable; 0 leaves it out)")
    ap.add_argument("--jitter", type=nonnegative_float, default=0.0,
                    help="logger stamp jitter, rms [s]")
    ap.add_argument("--substeps", type=int, default=None,
                    help=f"RK4 steps per control period (>= {MIN_SUBSTEPS}; default 10, "
                         "20 with the digital current loop)")
    ap.add_argument("--only", action="append", metavar="NAME",
                    help="only this recording or experiment (repeatable)")
    ap.add_argument("--jobs", type=int, default=1,
                    help="worker processes for the recordings (default 1; same data)")
    ap.add_argument("--scheduler", metavar="ADDRESS",
                    help="run the recordings on this Dask distributed scheduler's workers "
                         "(tcp://host:port; they need this workspace on their PYTHONPATH; "
                         "same data)")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.null and args.effect:
        ap.error("--null and --effect exclude each other")
    if args.magnitude is not None and not args.effect:
        ap.error("--magnitude needs --effect")
    return args


def _topic_rates(items: List[str]) -> dict:
    rates = {}
    for item in items:
        topic, sep, hz = item.partition("=")
        if not sep or topic not in LOGGED_TOPICS:
            raise ValueError(f"--topic-rate {item!r}: expected TOPIC=HZ with TOPIC one of "
                             f"{', '.join(LOGGED_TOPICS)}")
        rates[topic] = float(hz)
    return rates


def _size(path: str) -> int:
    total = 0
    for root, _, files in os.walk(path):
        total += sum(os.path.getsize(os.path.join(root, f)) for f in files)
    return total


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = _parse(argv)
    out = os.path.abspath(args.out)
    labels_dir = os.path.abspath(args.labels or out.rstrip(os.sep) + "_labels")
    if os.path.commonpath([out, labels_dir]) == out:
        print("error: --labels must not be inside --out (tools read --out)", file=sys.stderr)
        return 2
    if os.path.exists(out) and os.listdir(out):
        print(f"error: {args.out} exists and is not empty", file=sys.stderr)
        return 2
    try:
        rates = _topic_rates(args.topic_rate)
        build = ControllerBuild(loop_rate=args.loop_rate,
                                current_loop=args.current_loop).validate()
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    substeps = args.substeps or (MIN_SUBSTEPS if build.current_loop == "analog" else 20)
    spec = SensorSpec(log_rate=args.log_rate, topic_rates=rates, jitter=args.jitter)
    effect = args.effect
    if not args.null and effect is None:
        # blind: the seed chooses between a null rig and each effect
        choices = [None] + sorted(EFFECTS)
        effect = choices[int(np.random.default_rng([args.seed, 7]).integers(len(choices)))]

    if not args.quiet:
        n = len(campaign_plan(build=build))
        print(f"reference rig, seed {args.seed}: {n} recordings -> {args.out}", flush=True)
    plans = [p for p in campaign_plan(build=build)
             if not args.only or p.name in args.only or p.experiment in args.only]
    # on a terminal: recordings done, elapsed and time left (weighed by simulated seconds)
    status = Progress(len(plans), label="recordings", work=sum(p.duration for p in plans),
                      parallel=max(1, args.jobs), quiet=args.quiet)

    def progress(plan, samples, wall):
        status.log(f"  {plan.name:24s} {plan.duration:6.2f} s  {samples['t'].size:6d} stamps  "
                   f"{wall:6.1f} s wall", file=sys.stdout)

    t0 = time.perf_counter()
    try:
        with status:
            result = make_campaign(args.seed, effect, args.magnitude, spread=args.spread,
                                   names=args.names, build=build, spec=spec,
                                   substeps=substeps, only=args.only, progress=progress,
                                   jobs=args.jobs, scheduler=args.scheduler, status=status,
                                   keep_going=True)
    except ValueError as exc:      # tvc_common.batch.BatchError too: no scheduler, no worker
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    if result.failed and not result.recordings:
        for name, line in result.failed.items():
            print(f"error: recording {name}: {line}", file=sys.stderr)
        return 2
    sim_wall = time.perf_counter() - t0
    os.makedirs(out, exist_ok=True)
    for name, samples, desc in result.recordings:
        path = os.path.join(out, name)
        if os.path.exists(path):
            shutil.rmtree(path)
        write_bag(path, samples, desc)
    sheet = rig_sheet(build, spec, Gains())
    write_json(os.path.join(out, "rig.json"), sheet)
    write_model_file(os.path.join(out, MODEL_FILE), sheet)
    os.makedirs(labels_dir, exist_ok=True)
    labels_path = os.path.join(labels_dir, "labels.json")
    labels = dict(result.labels, out=out)
    write_json(labels_path, labels)
    wall = time.perf_counter() - t0
    if not args.quiet:
        dur = sum(d["duration"] for d in labels["recordings"].values())
        print(f"{len(result.recordings)} bags, {dur:.1f} s of recordings, "
              f"{_size(out) / 1e6:.1f} MB in {args.out}; labels {labels_path}; "
              f"{sim_wall:.1f} s simulating, {wall:.1f} s in all")
    # a recording that failed: the others are written, the campaign is not whole
    for name, line in result.failed.items():
        print(f"error: recording {name}: {line} (the other recordings are written)",
              file=sys.stderr)
    return 1 if result.failed else 0


if __name__ == "__main__":
    sys.exit(main())

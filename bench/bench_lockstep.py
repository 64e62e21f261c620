#!/usr/bin/env python3
"""Lockstep throughput: plant + controller processes vs a bare two-process rclpy ping-pong.

Not a test. Run from the workspace root after ``colcon build`` (the nodes and the parameters
file, ``config/paper.yaml`` of tvc_plant_sim, come from ``install/``)::

    .venv/bin/python bench/bench_lockstep.py [--duration 2.0] [--pings 5000] [--repeat 3]
                                             [--recorder]

Prints one JSON line::

    {"pingpong_per_s": ..., "pingpong_raw_per_s": ..., "lockstep_steps_per_s": ...,
     "ratio": lockstep / pingpong, "composed_steps_per_s": ...,
     "lockstep_recorded_steps_per_s": ..., "composed_recorded_steps_per_s": ..., ...}

``lockstep``: plant and controller processes; ``composed``: both nodes in one process
(``tvc_estimator.ros.composed``); ``*_recorded``: with the recorder process writing the bag.

Each figure is the best of ``--repeat`` runs (this machine is shared; the best run is the
least disturbed). The ping-pong is what the lockstep reduces to: one Vector3Stamped each
way per step, the same QoS (reliable, keep last 1000), the same EventsExecutor loop, typed
messages (``pingpong_per_s``) and serialized ones (``pingpong_raw_per_s``, what the nodes
use). Every run is in its own leased ROS_DOMAIN_ID with LOCALHOST discovery.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
for _pkg in ("tvc_common", "tvc_plant_sim", "tvc_controller", "tvc_estimator"):
    _p = os.path.join(ROOT, "src", _pkg)
    if _p not in sys.path:
        sys.path.insert(0, _p)

from tvc_common.errors import ArgumentParser, positive_float  # noqa: E402


# --------------------------------------------------------------------------- ping-pong roles
def _role(role: str, n: int, raw: bool) -> int:
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    writer_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                            reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL)
    reader_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                            reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.VOLATILE)
    rclpy.init()
    node = Node(f"bench_{role}")
    ex = EventsExecutor()
    ex.add_node(node)
    out_topic, in_topic = ("/bench/ping", "/bench/pong") if role == "ping" else \
        ("/bench/pong", "/bench/ping")
    pub = node.create_publisher(Vector3Stamped, out_topic, writer_qos)
    state = {"k": 0, "done": False, "seen": False}
    msg = Vector3Stamped()

    def stamp(k: int) -> None:
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(k * 250000, 1_000_000_000)

    def on_pong(m) -> None:
        k = state["k"] + 1
        state["k"] = k
        if k >= n:
            state["done"] = True
            return
        stamp(k)
        msg.vector.x = float(k)
        pub.publish(msg)

    def on_ping(m) -> None:
        if raw:
            pub.publish(m)           # bytes in, bytes out
        else:
            msg.header.stamp = m.header.stamp
            msg.vector.x = m.vector.x
            pub.publish(msg)

    sub = node.create_subscription(Vector3Stamped, in_topic,
                                   on_pong if role == "ping" else on_ping, reader_qos,
                                   raw=raw and role == "pong")
    try:
        if role == "ping":
            t_end = time.monotonic() + 30
            while (pub.get_subscription_count() < 1 or sub.get_publisher_count() < 1) and \
                    time.monotonic() < t_end:
                ex.spin_once(timeout_sec=0.01)
            time.sleep(0.2)
            t0 = time.perf_counter()
            stamp(0)
            pub.publish(msg)
            while not state["done"]:
                ex.spin_once(timeout_sec=1.0)
            dt = time.perf_counter() - t0
            print(json.dumps({"per_s": n / dt}), flush=True)
            pub.wait_for_all_acked()
        else:
            t_end = time.monotonic() + 60
            while time.monotonic() < t_end:
                ex.spin_once(timeout_sec=0.1)
                count = sub.get_publisher_count()
                if count:
                    state["seen"] = True
                elif state["seen"]:
                    break
    finally:
        node.destroy_node()
        rclpy.shutdown()
    return 0


# --------------------------------------------------------------------------- runs
def pingpong(n: int, raw: bool, work: str) -> float:
    from tvc_estimator.ros.domain import allocate_domain_id, isolated_env
    from tvc_estimator.ros.processes import ProcessGroup

    with allocate_domain_id() as lease:
        env = isolated_env(lease.domain_id, os.path.join(work, "ros_log"))
        with ProcessGroup(env, work) as group:
            cmd = [sys.executable, os.path.abspath(__file__), "--role"]
            extra = ["--pings", str(n)] + (["--raw"] if raw else [])
            group.start_command("pong", cmd + ["pong"] + extra)
            group.start_command("ping", cmd + ["ping"] + extra)
            group.wait("ping", 120)
            group.wait("pong", 30)
            line = group.stdout("ping").strip().splitlines()[-1]
            return float(json.loads(line)["per_s"])


def lockstep(duration: float, recorder: bool, work: str, composed: bool = False) -> float:
    from tvc_common.config import config_file
    from tvc_estimator.ros.runner import run_lockstep

    params = config_file("tvc_plant_sim", "paper.yaml")
    profile = {"kind": "sine", "mode": "position", "amplitude": 0.00254, "frequency": 5.0}
    bag = os.path.join(work, "bag") if recorder else None
    res = run_lockstep(params, duration, profile=profile, bag=bag, work_dir=work,
                       timeout=300, composed=composed)
    return res.steps_per_s


def main() -> int:
    ap = ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--role", choices=("ping", "pong"), help=argparse.SUPPRESS)
    ap.add_argument("--raw", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--pings", type=int, default=5000, help="round trips per ping-pong run")
    ap.add_argument("--duration", type=positive_float, default=2.0, help="sim s per lockstep run")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each kind (best kept)")
    ap.add_argument("--recorder", action="store_true", help="also time runs with the recorder")
    args = ap.parse_args()
    if args.role:
        return _role(args.role, args.pings, args.raw)

    import tempfile

    from tvc_estimator.ros.processes import stale_install_files, workspace_env
    os.environ.update(workspace_env())      # the built workspace, as the nodes see it
    stale = stale_install_files()
    if stale:
        print(f"warning: install/ is older than src/ ({len(stale)} files, e.g. {stale[0]}): "
              "run colcon build", file=sys.stderr)
    results = {"pingpong": [], "pingpong_raw": [], "lockstep": [], "lockstep_recorded": [],
               "composed": [], "composed_recorded": []}
    with tempfile.TemporaryDirectory(prefix="tvc_bench_") as tmp:
        for i in range(args.repeat):          # interleaved: the same machine load for each
            d = os.path.join(tmp, str(i))
            results["pingpong"].append(pingpong(args.pings, False, d + "pp"))
            results["pingpong_raw"].append(pingpong(args.pings, True, d + "ppr"))
            results["lockstep"].append(lockstep(args.duration, False, d + "ls"))
            results["composed"].append(lockstep(args.duration, False, d + "cs", True))
            if args.recorder:
                results["lockstep_recorded"].append(lockstep(args.duration, True, d + "lr"))
                results["composed_recorded"].append(lockstep(args.duration, True, d + "cr",
                                                             True))
    best = {k: max(v) for k, v in results.items() if v}
    out = {
        "pingpong_per_s": round(best["pingpong"], 1),
        "pingpong_raw_per_s": round(best["pingpong_raw"], 1),
        "lockstep_steps_per_s": round(best["lockstep"], 1),
        "ratio": round(best["lockstep"] / best["pingpong"], 3),
        "ratio_raw": round(best["lockstep"] / best["pingpong_raw"], 3),
        "runs": {k: [round(x, 1) for x in v] for k, v in results.items() if v},
        "lockstep_sim_s": args.duration, "pings": args.pings,
    }
    out["composed_steps_per_s"] = round(best["composed"], 1)
    if "lockstep_recorded" in best:
        out["lockstep_recorded_steps_per_s"] = round(best["lockstep_recorded"], 1)
        out["composed_recorded_steps_per_s"] = round(best["composed_recorded"], 1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())

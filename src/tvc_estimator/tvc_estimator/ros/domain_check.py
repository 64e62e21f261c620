"""Who else is in a ROS domain: the check a run makes before it starts its nodes.

``python -m tvc_estimator.ros.domain_check [--seconds S]`` joins the domain of its
environment (``ROS_DOMAIN_ID``, discovery range as set) with one node of its own and, for up
to ``S`` wall seconds (stopping at the first find), lists every other ROS node and every
publisher or subscription on the contract's topics (:data:`tvc_common.contract.TOPICS`)
that is not its own. It prints one JSON line ``{"nodes": [...], "endpoints": [...],
"seconds": s}`` and exits 0 (an empty domain), 3 (foreign participants found) or 2 (rclpy
could not start).

The runner's own check before a run (:func:`tvc_estimator.ros.domain.domain_users`) is
instant and needs no rclpy, but sees only Fast DDS participants on this machine; this one
sees every participant discovery reaches, by name, but an idle one only when it next
announces itself (Fast DDS: every 3 s; measured here 0.3-2.8 s), so give it ``--seconds 3``
for a full look.
"""

from __future__ import annotations

import json
import os
import sys
import time
from typing import Any, Dict, List, Optional

import rclpy

from tvc_common.contract import TOPICS
from tvc_common.errors import ArgumentParser, positive_float

__all__ = ["FOREIGN_EXIT", "foreign_participants", "main"]

#: exit code when foreign participants were found
FOREIGN_EXIT = 3
#: wall seconds between two looks at the graph
POLL = 0.05
#: wall seconds to keep looking after a first named find: a node's name arrives after its
#: participant and endpoints (rmw's discovery info topic), so the report can name it
SETTLE = 0.3
#: what rmw gives as an endpoint's node before the discovery info has named it
UNKNOWN_NODE = "_NODE_NAME_UNKNOWN_"


def foreign_participants(seconds: float) -> Dict[str, Any]:
    """The other nodes of the domain and the endpoints on the contract's topics, seen within
    ``seconds`` (returns :data:`SETTLE` s after the first find whose nodes are named, else
    at ``seconds`` with what was seen, unnamed endpoints included)."""
    context = rclpy.Context()
    rclpy.init(context=context)
    name = f"tvc_domain_check_{os.getpid()}"
    node = rclpy.create_node(name, context=context, enable_rosout=False,
                             start_parameter_services=False)
    try:
        found: Dict[str, Any] = {"nodes": [], "endpoints": []}
        deadline = time.monotonic() + seconds
        settled = None
        while True:
            found["nodes"] = sorted(
                f"{ns.rstrip('/')}/{n}" for n, ns in node.get_node_names_and_namespaces()
                if n != name)
            found["endpoints"] = sorted(
                f"{kind} {topic} ({info.node_namespace.rstrip('/')}/{info.node_name})"
                for topic in TOPICS
                for kind, infos in (("publisher", node.get_publishers_info_by_topic(topic)),
                                    ("subscription",
                                     node.get_subscriptions_info_by_topic(topic)))
                for info in infos)
            now = time.monotonic()
            # settle once the finds have names: on a loaded machine the discovery info
            # topic that names a node can come seconds after its endpoints
            named = found["nodes"] and not any(UNKNOWN_NODE in e for e in found["endpoints"])
            if settled is None and named:
                settled = now + SETTLE
            if now >= deadline or (settled is not None and now >= settled):
                found["seconds"] = round(now - deadline + seconds, 3)
                return found
            time.sleep(POLL)
    finally:
        node.destroy_node()
        context.shutdown()


def main(argv: Optional[List[str]] = None) -> int:
    """The command line; see the module docstring."""
    parser = ArgumentParser(
        prog="python -m tvc_estimator.ros.domain_check",
        description="List the ROS nodes and the contract's endpoints in this domain that are "
                    "not this check's own. Exit 0: none; 3: some; 2: rclpy failed.",
        epilog="example: ROS_DOMAIN_ID=42 ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST "
               "python -m tvc_estimator.ros.domain_check --seconds 1")
    parser.add_argument("--seconds", type=positive_float, default=1.0,
                        help="how long to look at most (wall s; default 1)")
    args = parser.parse_args(argv)
    try:
        found = foreign_participants(args.seconds)
    except Exception as exc:  # rcl errors (a bad domain id, security setup) are one line
        print(f"domain_check: cannot join the domain: {str(exc).splitlines()[0]}",
              file=sys.stderr)
        return 2
    print(json.dumps(found, sort_keys=True))
    return FOREIGN_EXIT if found["nodes"] or found["endpoints"] else 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env bash
# Set up (idempotent) and run the main job: the model report and the demonstration over ROS 2
# (plant and controller as separate processes, recorded to a bag). Plots land in out/demo.
#   usage: scripts/demo.sh [tvc-demo args, e.g. --in-process]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. scripts/env.sh
exec tvc-demo --out out/demo "$@"

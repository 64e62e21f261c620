#!/usr/bin/env bash
# Set up (idempotent) and run the whole test suite: unit tests of the pure cores and the rclpy
# integration tests (each isolates itself on its own ROS_DOMAIN_ID, localhost only).
#   usage: scripts/test.sh [pytest args]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. scripts/env.sh
exec python -m pytest -q -p no:cacheprovider "$@"

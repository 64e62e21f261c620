#!/usr/bin/env bash
# Set up (idempotent), lint (ruff), and run the whole test suite: unit tests of the pure cores and the rclpy
# integration tests (each isolates itself on its own ROS_DOMAIN_ID, localhost only).
#   usage: scripts/test.sh [pytest args]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. scripts/env.sh
# lint first (ruff.toml): one line per finding, and the suite does not start on a finding
ruff check --no-cache --quiet .
exec python -m pytest -q -p no:cacheprovider "$@"

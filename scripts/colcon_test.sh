#!/usr/bin/env bash
# Set up (idempotent), then the packages' own tests the ROS way: `colcon test` runs pytest in
# each package (src/<pkg>/pytest.ini; junit results in build/<pkg>/pytest.xml), and
# `colcon test-result` sums them up. The integration tests across nodes (top-level test/)
# belong to no package: scripts/test.sh runs them with everything else.
#   usage: scripts/colcon_test.sh [colcon test args, e.g. --pytest-args -m "not slow"]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
rc=0
colcon --log-base log test --base-paths src --event-handlers console_direct- \
  --return-code-on-test-failure "$@" || rc=$?
colcon --log-base log test-result --verbose || rc=$((rc ? rc : 1))
exit "$rc"

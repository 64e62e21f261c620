#!/usr/bin/env bash
# Set up everything, idempotently: a venv with the pinned dependencies (ROS 2 Jazzy wheels
# included) and the colcon workspace built into install/. Safe to run again.
#   usage: scripts/setup.sh          then: source scripts/env.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.requirements.sha
want=$(sha256sum requirements.txt | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  .venv/bin/python -m pip install -q --disable-pip-version-check -r requirements.txt
  echo "$want" > "$stamp"
fi
# colcon reads colcon.meta from the workspace root; --base-paths keeps it to src/.
mkdir -p log
( . .venv/bin/activate && colcon --log-base log build --base-paths src \
    --event-handlers console_direct- > log/colcon-build.txt 2>&1 ) || {
  mkdir -p log; echo "setup: colcon build failed; see log/colcon-build.txt" >&2; exit 1; }
# the report-page test opens report.html in a headless browser: Debian's chromium
if ! command -v chromium >/dev/null 2>&1; then
  { DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium \
    || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; }
  } >log/apt-chromium.txt 2>&1 || echo "setup: apt-get install chromium failed (see" \
    "log/apt-chromium.txt); the report-page test needs it" >&2
fi
echo "setup: ok (venv .venv, workspace install/); activate with: source scripts/env.sh"

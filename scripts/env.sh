# Source me: the venv and the built workspace (ros2-run lookups, the tvc-* tools on PATH).
_tvc_root=$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")/.." && pwd)
. "$_tvc_root/.venv/bin/activate"
. "$_tvc_root/install/setup.sh"
unset _tvc_root

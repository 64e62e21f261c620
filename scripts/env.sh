# Source me: the venv and the built workspace (ros2-run lookups, the tvc-* tools on PATH).
# colcon's setup scripts read unset variables, so relax `set -u` while they run.
_tvc_root=$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")/.." && pwd)
case $- in *u*) _tvc_u=1; set +u ;; *) _tvc_u= ;; esac
. "$_tvc_root/.venv/bin/activate"
. "$_tvc_root/install/setup.sh"
[ -n "$_tvc_u" ] && set -u
unset _tvc_root _tvc_u

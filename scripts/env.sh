# Source me: the venv and the built workspace (ros2-run lookups, the tvc-* tools on PATH),
# and the isolation defaults of nodes started by hand: discovery and data stay on this machine
# (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, what Jazzy's rcl reads; the deprecated
# ROS_LOCALHOST_ONLY is unset), on domain 42 (tvc_estimator.ros.domain.INTERACTIVE_DOMAIN_ID:
# not ROS's default 0, never leased by the runner). TVC_DOMAIN_ID=N picks another domain.
# colcon's setup scripts read unset variables, so relax `set -u` while they run.
_tvc_root=$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")/.." && pwd)
case $- in *u*) _tvc_u=1; set +u ;; *) _tvc_u= ;; esac
. "$_tvc_root/.venv/bin/activate"
. "$_tvc_root/install/setup.sh"
[ -n "$_tvc_u" ] && set -u
unset _tvc_root _tvc_u ROS_LOCALHOST_ONLY
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${TVC_DOMAIN_ID:-42}"

# Source me: `source scripts/env.sh` (bash or zsh). Sets up ROS 2 Jazzy from the project venv,
# the colcon install of ros_ws, localhost-only discovery and the FastDDS profile.
# Variables you may set first: GSDRIVE_VENV (default <repo>/.venv), ROS_DOMAIN_ID.
if [ -n "${BASH_SOURCE:-}" ]; then _gsd_src=${BASH_SOURCE[0]}; else _gsd_src=${(%):-%x}; fi
GSDRIVE_ROOT=$(cd "$(dirname "$_gsd_src")/.." && pwd)
export GSDRIVE_ROOT
export GSDRIVE_VENV=${GSDRIVE_VENV:-$GSDRIVE_ROOT/.venv}
if [ ! -x "$GSDRIVE_VENV/bin/python" ]; then
  echo "gsdrive env: no venv at $GSDRIVE_VENV; run 'make build' first" >&2
  return 1 2>/dev/null || exit 1
fi
case ":${PATH}:" in *":$GSDRIVE_VENV/bin:"*) ;; *) export PATH="$GSDRIVE_VENV/bin:$PATH" ;; esac
case ":${AMENT_PREFIX_PATH:-}:" in
  *":$GSDRIVE_VENV:"*) ;;
  *) export AMENT_PREFIX_PATH="$GSDRIVE_VENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}" ;;
esac
if [ -f "$GSDRIVE_ROOT/ros_ws/install/setup.sh" ]; then
  # colcon's setup.sh does not add the venv to AMENT_PREFIX_PATH: it was exported above.
  # It reads unset variables, so lift `set -u` around it (and restore it).
  case $- in *u*) _gsd_nounset=1; set +u ;; *) _gsd_nounset=0 ;; esac
  COLCON_CURRENT_PREFIX="$GSDRIVE_ROOT/ros_ws/install" . "$GSDRIVE_ROOT/ros_ws/install/setup.sh"
  [ "$_gsd_nounset" = 1 ] && set -u
  unset _gsd_nounset
fi
# The repository root, so `training` and `bench` import from any working directory.
case ":${PYTHONPATH:-}:" in
  *":$GSDRIVE_ROOT:"*) ;;
  *) export PYTHONPATH="$GSDRIVE_ROOT${PYTHONPATH:+:$PYTHONPATH}" ;;
esac
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export FASTRTPS_DEFAULT_PROFILES_FILE="$GSDRIVE_ROOT/scripts/fastdds_profile.xml"
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-0}
# Large tensor buffers stay with the process instead of going back to the OS every iteration.
export MALLOC_MMAP_THRESHOLD_=${MALLOC_MMAP_THRESHOLD_:-1073741824}
export MALLOC_TRIM_THRESHOLD_=${MALLOC_TRIM_THRESHOLD_:-1073741824}
unset _gsd_src

#!/usr/bin/env bash
# Run the whole test suite with the project's ROS settings (called by `make test`).
# Extra arguments go to pytest. Leaked FastDDS shared-memory segments are cleaned at exit.
set -uo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
# shellcheck source=/dev/null
source "$here/scripts/env.sh"
# A domain of our own, so parallel runs and other ROS users on this machine do not mix.
export ROS_DOMAIN_ID=${GSDRIVE_TEST_DOMAIN_ID:-$(( 100 + $$ % 100 ))}
cleanup() { "$GSDRIVE_VENV/bin/fastdds" shm clean >/dev/null 2>&1 || true; }
trap cleanup EXIT
cd "$here"
python -m pytest "$@"

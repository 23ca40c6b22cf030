#!/usr/bin/env bash
# Create or update the project venv from requirements.txt (idempotent; called by `make`).
# Usage: scripts/bootstrap_venv.sh VENV_DIR
set -euo pipefail
venv=${1:-.venv}
here=$(cd "$(dirname "$0")/.." && pwd)
py=${PYTHON:-python3}

if [ ! -x "$venv/bin/python" ]; then
  echo "[bootstrap] creating $venv with $($py --version)"
  "$py" -m venv "$venv"
fi
# (This machine's pip config names local index folders that may not exist; drop that noise.)
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$here/requirements.txt" \
  2> >(grep -v 'is ignored: it is neither a file nor a directory' >&2)

# The rosidl wheels export CMake files that name the wheel builder's interpreter; point them
# at this venv's Python headers and numpy so rosidl builds of gsdrive_interfaces work.
py_inc=$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')
np_inc=$("$venv/bin/python" -c 'import numpy; print(numpy.get_include())')
{ grep -rlZ --include='*.cmake' '/opt/python/cp311-cp311' "$venv/share" 2>/dev/null || true; } \
  | xargs -0 -r sed -i \
      -e "s#/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include#${np_inc}#g" \
      -e "s#/opt/python/cp311-cp311/include/python3.11#${py_inc}#g"
echo "[bootstrap] $venv ready"

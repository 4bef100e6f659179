#!/usr/bin/env bash
# Make the peers' own virtual environment: benchmarks/peers/.venv with GTSAM 4.3 from PyPI,
# numpy, h5py and gnssmocap itself (editable, for preprocessing, metrics and the result format).
# GTSAM is a benchmark tool, not a dependency of the package: nothing outside this folder uses it.
#
#   bash benchmarks/peers/setup.sh            # create or update
#   PYTHON=python3.11 bash benchmarks/peers/setup.sh
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
venv="$here/.venv"
"${PYTHON:-python3}" -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --upgrade pip
"$venv/bin/python" -m pip install --quiet "gtsam==4.3.*" numpy h5py pytest
"$venv/bin/python" -m pip install --quiet -e "$repo"
"$venv/bin/python" - <<'PY'
import importlib.metadata as md, gtsam, numpy, h5py, gnssmocap, casadi
print(f"gtsam {md.version('gtsam')}, numpy {numpy.__version__}, h5py {h5py.__version__}, casadi {casadi.__version__}")
PY
echo "peers venv ready: $venv"

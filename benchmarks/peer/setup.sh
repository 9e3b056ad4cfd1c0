#!/usr/bin/env bash
# Install the peer code (PySPH 1.0b2) in its own virtual environment, benchmarks/peer/.venv-pysph.
# It is not a dependency of jisph. pysph 1.0b2 builds from source (about 3 minutes on 2 cores)
# and needs numpy<2, cython<3.1, cyarray, compyle and mako installed first, then
# `pip install --no-build-isolation pysph==1.0b2`. Idempotent: does nothing if already installed.
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
VENV="$HERE/.venv-pysph"
PY="${PYTHON:-python3.11}"

if [ -x "$VENV/bin/python" ] && "$VENV/bin/python" - <<'PYEOF' 2>/dev/null
import importlib.metadata as m, sys
sys.exit(0 if m.version("pysph") == "1.0b2" else 1)
PYEOF
then
    echo "pysph 1.0b2 already installed in $VENV"
    exit 0
fi

if [ ! -x "$VENV/bin/python" ]; then
    "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install --upgrade pip
"$VENV/bin/python" -m pip install "numpy<2" "cython<3.1" cyarray compyle mako setuptools wheel
"$VENV/bin/python" -m pip install --no-build-isolation "pysph==1.0b2"
"$VENV/bin/python" -c "import pysph, importlib.metadata as m; print('pysph', m.version('pysph'), 'in', '$VENV')"

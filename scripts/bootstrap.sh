#!/usr/bin/env bash
# Idempotent setup: a virtual environment in .venv with torch (the local CPU build, installed
# first so nothing pulls a CUDA build), ROS 2 Jazzy wheels and this package with its extras.
# A second run with setup.py unchanged only checks a stamp and returns in about a second.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PY=${PYTHON:-python3}
EXTRAS=${EXTRAS:-ros,inference,training,data,test}
STAMP="$VENV/.offroad_vla_stamp"
want="$(cat setup.py package.xml scripts/bootstrap.sh | sha256sum | cut -d' ' -f1) $EXTRAS"

if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$want" ] && [ -x "$VENV/bin/python" ]; then
  exit 0
fi
echo "[bootstrap] setting up $VENV (extras: $EXTRAS)"
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null 2>&1 || true
if ! "$VENV/bin/python" -c 'import torch' >/dev/null 2>&1; then
  echo "[bootstrap] installing torch==2.13.0 (CPU build)"
  "$VENV/bin/python" -m pip install -q torch==2.13.0
fi
echo "[bootstrap] installing offroad_vla_planner[$EXTRAS]"
"$VENV/bin/python" -m pip install -q -e ".[$EXTRAS]"
"$VENV/bin/python" -m pip check
echo "$want" > "$STAMP"
echo "[bootstrap] done"

#!/usr/bin/env bash
# Makes validation/.venv with the plotting packages of analyze.py (from PyPI).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
python3 -m venv "$here/.venv"
"$here/.venv/bin/pip" install -q -r "$here/requirements.txt"

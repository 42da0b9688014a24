#!/usr/bin/env bash
# One-command install on a fresh Debian-like machine: system packages (when root), a virtual
# environment at .venv/, and saaf in editable mode with torch pinned to the local CPU build.
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
# dev: test tools; ray: saaf fit-many (an 81 MB wheel, about 250 MB installed).
EXTRAS=${SAAF_EXTRAS:-dev,ray}

if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
  # wordnet-base: WordNet for the offline labeller; chromium: headless browser for report tests.
  pkgs="wordnet-base chromium chromium-driver"
  missing=""
  for p in $pkgs; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
  if [ -n "$missing" ]; then
    echo "[install] apt-get install$missing"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $missing >/dev/null
  fi
else
  echo "[install] not root: skipping system packages (wordnet-base, chromium); install them yourself"
fi

if [ ! -x .venv/bin/python ]; then
  echo "[install] creating .venv"
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
# torch is pinned in the same resolver run so that no dependency pulls a CUDA build.
.venv/bin/python -m pip install -q "torch==2.13.0" -e ".[${EXTRAS}]"
# robosuite's textured meshes for synthetic scenes (optional: procedural stand-ins are used without them).
.venv/bin/python scripts/fetch_assets.py || echo "[install] robosuite assets not fetched: synthetic scenes will use procedural stand-ins"
echo "[install] done: activate with 'source .venv/bin/activate', then run 'saaf --help'"

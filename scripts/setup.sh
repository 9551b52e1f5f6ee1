#!/usr/bin/env bash
# Installs everything jaxkart needs on a fresh Debian 12 machine (run as root or with sudo):
# the game's assets and a headless X server with Mesa, then a virtual environment in .venv.
set -euo pipefail
cd "$(dirname "$0")/.."

SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo"
APT_PACKAGES=(
  xvfb                        # the virtual X server each environment starts for itself
  libgl1-mesa-dri             # Mesa software rendering (softpipe)
  "supertuxkart-data=1.4+dfsg-2"  # the SuperTuxKart 1.4 assets matching pysupertuxkart2 0.4.0
  ffmpeg                      # MP4 videos of evaluation runs
  procps                      # pgrep, used by the collection tests
  libtcmalloc-minimal4        # tcmalloc, preloaded by training and benchmarks (jaxkart.malloc)
)
missing=()
for pkg in "${APT_PACKAGES[@]}"; do
  name="${pkg%%=*}"
  dpkg-query -W -f='${Status}' "$name" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if [ "${#missing[@]}" -gt 0 ]; then
  echo "setup: installing Debian packages: ${missing[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

PYTHON="${PYTHON:-python3}"
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip 2>&1 | grep -v "^WARNING: Location" || true
.venv/bin/python -m pip install -q -e ".[dev,torch]" 2>&1 | grep -v "^WARNING: Location" || true
.venv/bin/python -c "import jaxkart, pystk2, jax, flax, optax, orbax.checkpoint, grain, torch, transformers" \
  || { echo "setup: the Python packages did not install; see the pip messages above" >&2; exit 1; }
echo "setup: done (.venv ready)"

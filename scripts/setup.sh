#!/usr/bin/env bash
# Installs everything jaxkart needs on a fresh Debian 12 or 13 machine (run as root or with sudo):
# the game's assets and a headless X server with Mesa, then a virtual environment in .venv.
set -euo pipefail
cd "$(dirname "$0")/.."

SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo"
APT_PACKAGES=(
  xvfb                        # the virtual X server each environment starts for itself
  libgl1-mesa-dri             # Mesa software rendering (llvmpipe)
  ffmpeg                      # MP4 videos of evaluation runs
  procps                      # pgrep, used by the collection tests
  libtcmalloc-minimal4        # tcmalloc, preloaded by training and benchmarks (jaxkart.malloc)
)
# The SuperTuxKart 1.4 assets that pysupertuxkart2 0.4.0 is built on: Debian 12 has exactly
# 1.4+dfsg-2; another release (Debian 13) may carry another 1.4 build, or only a newer line.
ASSETS=supertuxkart-data
installed_assets="$(dpkg-query -W -f='${Status} ${Version}' "$ASSETS" 2>/dev/null \
  | sed -n 's/^install ok installed //p' || true)"
if [[ "$installed_assets" != 1.4* ]]; then
  $SUDO apt-get update -qq
  version="$(apt-cache madison "$ASSETS" 2>/dev/null | awk -F'|' '{gsub(/ /, "", $2); print $2}' \
    | grep -E '^1\.4' | head -n 1 || true)"
  if [ -z "$version" ]; then
    found="$(apt-cache madison "$ASSETS" 2>/dev/null | awk -F'|' '{gsub(/ /, "", $2); print $2}' \
      | tr '\n' ' ')"
    echo "setup: error: $ASSETS 1.4 (the assets pysupertuxkart2 0.4.0 needs) is not in this" \
         "machine's apt sources (found: ${found:-none}); add Debian 12 (bookworm) main to" \
         "/etc/apt/sources.list.d and rerun, or point JAXKART_STK_DATA at a 1.4 data directory" >&2
    exit 1
  fi
  APT_PACKAGES+=("$ASSETS=$version")
fi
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

# The venv's Python: 3.11 (pysupertuxkart2 0.4.0 ships cp311 wheels only).
if [ -z "${PYTHON:-}" ]; then
  PYTHON="$(command -v python3.11 || true)"
  [ -n "$PYTHON" ] || { echo "setup: error: python3.11 not found (pysupertuxkart2 0.4.0 has" \
    "wheels for CPython 3.11 only): install it, or set PYTHON=/path/to/python3.11" >&2; exit 1; }
fi
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip 2>&1 | grep -v "^WARNING: Location" || true
.venv/bin/python -m pip install -q -e ".[dev,torch]" 2>&1 | grep -v "^WARNING: Location" || true
.venv/bin/python -c "import jaxkart, pystk2, jax, flax, optax, orbax.checkpoint, grain, torch, transformers" \
  || { echo "setup: the Python packages did not install; see the pip messages above" >&2; exit 1; }
echo "setup: done (.venv ready)"

#!/usr/bin/env bash
# Installs everything the pipeline needs into ./.venv, plus the system libraries for offscreen
# rendering (EGL / OSMesa). Safe to run again: it only does what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}

# 1. System libraries for MuJoCo's offscreen rendering (Mesa's EGL and OSMesa).
need_libs() { ! ldconfig -p 2>/dev/null | grep -q "libEGL.so.1" || ! ldconfig -p 2>/dev/null | grep -q "libOSMesa.so"; }
if need_libs; then
  if command -v apt-get >/dev/null 2>&1; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    echo "[setup] installing EGL/OSMesa system libraries"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends \
      libegl1 libgles2 libgl1 libosmesa6 libgl1-mesa-dri >/dev/null
  else
    echo "[setup] warning: no apt-get; install EGL or OSMesa (Mesa) yourself for offscreen rendering" >&2
  fi
fi

# 2. The virtual environment.
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv"
  "$PYTHON" -m venv .venv
fi
PIP=".venv/bin/python -m pip"

# 3. torch: a CPU build unless asked for CUDA (DATAGEN_TORCH_CUDA=1), never a surprise multi-GB
#    CUDA download. A wheel in pip's find-links (a local wheel folder) is used when present.
TORCH_SPEC=${DATAGEN_TORCH_SPEC:-torch==2.13.0}
if ! .venv/bin/python -c "import torch" >/dev/null 2>&1; then
  if [ "${DATAGEN_TORCH_CUDA:-0}" = "1" ]; then
    $PIP install "$TORCH_SPEC"
  elif TORCH_TMP=$(mktemp -d) && $PIP download -q --no-deps --no-index -d "$TORCH_TMP" "$TORCH_SPEC" >/dev/null 2>&1; then
    # A CPU wheel in pip's find-links (a local wheel folder): install that file, its
    # dependencies from the ordinary index.
    echo "[setup] torch from a local wheel"
    $PIP install -q "$TORCH_TMP"/torch-*.whl
    rm -rf "$TORCH_TMP"
  else
    $PIP install "$TORCH_SPEC" --index-url https://download.pytorch.org/whl/cpu
  fi
fi

# 4. The project (editable, so conf/ and the assets are read in place) and test tools.
$PIP install -q -e ".[dev]"
touch .venv/.installed
echo "[setup] ready: .venv"

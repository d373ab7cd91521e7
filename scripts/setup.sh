#!/usr/bin/env bash
# Set up .venv with dtpipe and everything its tests need, on Debian/Ubuntu with Python 3.11+.
#
#   TORCH_SPEC        torch requirement to install if the venv has none (default torch==2.13.0).
#                     Already installed a CUDA build into the venv? It is kept as it is.
#   TORCH_INDEX_URL   extra index for torch, e.g. https://download.pytorch.org/whl/cu126 or .../cpu
#   PYTHON            interpreter for the venv (default: python3.11, else python3)
#   VENV              venv folder (default: .venv)
#   BLENDER           1: install Debian's blender (about 1 GB) for the test that imports twin.fbx
#                     with Blender's own importer; without it that test skips (CI sets it)
#   CHROMIUM          1: install Debian's chromium for the tests that open report.html in a real
#                     browser; without it they skip (CI sets it)
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${VENV:-.venv}
PYTHON=${PYTHON:-$(command -v python3.11 || command -v python3)}
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}

say() { printf '\033[1m[setup]\033[0m %s\n' "$*"; }

if [ "$(id -u)" = 0 ]; then SUDO=""; elif command -v sudo >/dev/null; then SUDO="sudo"; else SUDO="false"; fi
export DEBIAN_FRONTEND=noninteractive
# apt waits for a lock another apt holds (an unattended upgrade, a second set-up) instead of failing.
apt_install() { $SUDO apt-get -o DPkg::Lock::Timeout=600 install -y -q "$@" >/dev/null 2>&1 || { $SUDO apt-get -o DPkg::Lock::Timeout=600 update -q >/dev/null && $SUDO apt-get -o DPkg::Lock::Timeout=600 install -y -q "$@" >/dev/null; }; }

# open3d links against libusb-1.0 at import time.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    say "installing the system library libusb-1.0-0 (needed by open3d)"
    [ "$SUDO" = false ] && { echo "libusb-1.0-0 is missing and there is no sudo: ask an admin to run 'apt-get install libusb-1.0-0'" >&2; exit 1; }
    apt_install libusb-1.0-0
fi

"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' || { echo "dtpipe needs Python >= 3.11; set PYTHON=..." >&2; exit 1; }
if [ ! -x "$VENV/bin/python" ]; then
    say "creating $VENV with $("$PYTHON" --version)"
    if ! "$PYTHON" -m venv "$VENV" 2>/dev/null; then  # Debian/Ubuntu ship venv separately
        rm -rf "$VENV"
        v=$("$PYTHON" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
        say "installing python$v-venv"
        apt_install "python$v-venv"
        "$PYTHON" -m venv "$VENV"
    fi
fi
PIP=("$VENV/bin/python" -m pip --disable-pip-version-check)
"${PIP[@]}" install -q --upgrade pip

# torch first, so that installing dtpipe keeps the build chosen here (CPU or CUDA) instead of
# resolving a new one. On the project's CI machines torch==2.13.0 is a CPU wheel on local disk.
if "$VENV/bin/python" -c 'import torch' 2>/dev/null; then
    say "keeping torch $("$VENV/bin/python" -c 'import torch; print(torch.__version__)')"
else
    say "installing $TORCH_SPEC"
    "${PIP[@]}" install -q "$TORCH_SPEC" ${TORCH_INDEX_URL:+--extra-index-url "$TORCH_INDEX_URL"}
fi

say "installing dtpipe (editable) with its test dependencies"
if ! "${PIP[@]}" install -q -e ".[dev,dask,lzf]"; then
    say "python-lzf did not build (no C compiler?): PCD binary_compressed will use dtpipe's Python LZF"
    "${PIP[@]}" install -q -e ".[dev,dask]"
fi

# The Khronos glTF-Validator (npm), which the tests run on every GLB dtpipe writes, and three.js,
# whose GLTFLoader they open it with as a web viewer would; into the venv, so nothing outside it
# changes. Without Node.js the tests that need them say so and skip.
# esbuild bundles three.js with dtpipe's viewer (dtpipe/viewer/viewer.js) into viewer.min.js, which
# `dtpipe report` inlines into report.html.
NODE_PACKAGES=(gltf-validator@2.0.0-dev.3.10 three@0.187.0 esbuild@0.28.2)
if ! command -v npm >/dev/null && [ "$SUDO" != false ]; then
    say "installing Node.js and npm (for the glTF validator and three.js the tests run)"
    apt_install nodejs npm || true
fi
if command -v npm >/dev/null; then
    say "installing ${NODE_PACKAGES[*]} into $VENV/node"
    npm install -s --prefix "$VENV/node" --no-audit --no-fund "${NODE_PACKAGES[@]}" >/dev/null
    say "bundling the report's 3D viewer (three.js + dtpipe/viewer/viewer.js)"
    NODE_PATH="$VENV/node/node_modules" "$VENV/node/node_modules/.bin/esbuild" dtpipe/viewer/viewer.js --bundle \
        --minify --format=iife --log-level=warning --outfile=dtpipe/viewer/viewer.min.js
else
    say "no npm: report.html will show a static picture of the twin; the glTF validator and three.js tests will skip"
fi
if [ "${BLENDER:-0}" = 1 ] && ! command -v blender >/dev/null; then
    say "installing Debian's blender (for the FBX read-back test)"
    if [ "$SUDO" = false ] || ! apt_install blender; then say "blender did not install: the Blender FBX test will skip"; fi
fi
if [ "${CHROMIUM:-0}" = 1 ] && ! command -v chromium >/dev/null; then
    say "installing Debian's chromium (for the report's browser tests)"
    if [ "$SUDO" = false ] || ! apt_install chromium; then say "chromium did not install: the browser tests will skip"; fi
fi
"$VENV/bin/dtpipe" --version
touch "$VENV/.dtpipe-setup"

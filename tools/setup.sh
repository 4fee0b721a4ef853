#!/usr/bin/env bash
# Installs what a fresh Debian 12 machine lacks to build and test dimer on lavapipe.
# Idempotent: packages already present are skipped by apt/pip.
set -euo pipefail
SUDO=""
if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi
PKGS="mesa-vulkan-drivers libvulkan1 vulkan-validationlayers vulkan-tools libshaderc-dev glslang-dev spirv-tools python3 python3-pip"
missing=""
for p in $PKGS; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
if [ -n "$missing" ]; then
  echo "setup: installing apt packages:$missing"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends $missing
fi
# numpy is the independent reference for the GEMM benchmark; numpy, scipy (cKDTree), trimesh and
# scikit-image are the references of tools/eval_ref.py and tools/lpips_ref.py (tests/eval.rs).
if ! python3 -c "import numpy, scipy, trimesh, skimage" >/dev/null 2>&1; then
  echo "setup: installing numpy scipy trimesh scikit-image"
  python3 -m pip install -q numpy scipy trimesh scikit-image || python3 -m pip install -q --break-system-packages numpy scipy trimesh scikit-image
fi
echo "setup: done"

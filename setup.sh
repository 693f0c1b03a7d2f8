#!/usr/bin/env bash
# Set up needlesim on a fresh Debian machine: system libraries, a venv in .venv, the package.
#   bash setup.sh          the simulator
#   bash setup.sh --dev    plus the test and lint tools, and what the viewer screenshot test needs
set -euo pipefail
cd "$(dirname "$0")"
dev=0; [[ ${1:-} == --dev ]] && dev=1

# Offscreen MuJoCo rendering uses Mesa's EGL on the CPU; the Rerun viewer screenshot
# (tests only) needs a virtual X screen and Mesa's software Vulkan driver.
pkgs=(libegl1 libgl1-mesa-dri libglx-mesa0)
((dev)) && pkgs+=(xvfb xauth mesa-vulkan-drivers libvulkan1)
missing=()
for p in "${pkgs[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if ((${#missing[@]})); then
  if [[ $(id -u) == 0 ]]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "setup.sh: please install: ${missing[*]} (apt-get install)" >&2
  fi
fi

[[ -x .venv/bin/python ]] || python3 -m venv .venv
.venv/bin/pip install -q --upgrade pip
if ((dev)); then .venv/bin/pip install -q -e '.[dev]'; else .venv/bin/pip install -q -e .; fi
# The kernel compiled ahead of time (numba pycc, ~90 s here: 6 part pairs): a run then loads neither
# numba nor its cache (~0.6 s). Built only when the build there is not current (a fresh
# checkout, an edit of the kernel's source, an upgrade). Without it (no C compiler)
# needlesim JIT-compiles instead, once, then from numba's cache.
if .venv/bin/python -c "import sys; from needlesim import _compiled; sys.exit(_compiled.load()[0] is None)" 2>/dev/null; then
  echo "setup.sh: the ahead-of-time kernel is current"
else
  echo "setup.sh: compiling the kernel ahead of time (once, about 90 s: each built-in estimator x controller)"
  .venv/bin/python -m needlesim.loop.aot || echo "setup.sh: no ahead-of-time kernel; numba's JIT serves" >&2
fi
echo "setup.sh: ready (.venv)"

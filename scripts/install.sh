#!/usr/bin/env bash
# Sets up a fresh Debian/Ubuntu machine for bench: system packages (Vulkan driver for
# ManiSkill3 on CPU, EGL for MuJoCo's offscreen frames), a virtualenv in .venv, torch (the
# CPU build when one is on disk), the locked dependencies (requirements.lock) and the project with
# its dev tools. Safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
VENV=${VENV:-.venv}
SUDO=""
if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi

install_system_packages() {
  command -v apt-get >/dev/null || { echo "install.sh: no apt-get; install a Vulkan driver (Mesa >= 23 lavapipe) by hand" >&2; return; }
  # Vulkan for ManiSkill3; EGL and OpenGL (Mesa's software driver) for MuJoCo's offscreen frames (obs_mode=rgb)
  local pkgs="mesa-vulkan-drivers libvulkan1 vulkan-tools libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0"
  local target=""
  if [ -f /etc/debian_version ] && grep -q '^12' /etc/debian_version; then
    # Debian 12's Mesa 22.3 lacks what SAPIEN needs; Mesa 25 is in bookworm-backports.
    if [ -f /etc/apt/sources.list.d/debian.sources ]; then
      $SUDO sed -i 's/^Suites: bookworm bookworm-updates$/Suites: bookworm bookworm-updates bookworm-backports/' \
        /etc/apt/sources.list.d/debian.sources
    elif ! grep -rqs bookworm-backports /etc/apt/sources.list /etc/apt/sources.list.d/; then
      echo "deb http://deb.debian.org/debian bookworm-backports main" | $SUDO tee /etc/apt/sources.list.d/backports.list >/dev/null
    fi
    target="-t bookworm-backports"
  fi
  $SUDO apt-get update -qq
  # shellcheck disable=SC2086
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $target $pkgs >/dev/null
  if ! "$PYTHON" -c 'import venv, ensurepip' 2>/dev/null; then
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq python3-venv >/dev/null
  fi
}

if [ "${BENCH_SKIP_APT:-0}" != 1 ]; then install_system_packages; fi

[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
# torch first and pinned: a bare or open-ended torch requirement can pull a multi-GB CUDA build.
"$VENV/bin/python" -m pip install -q "torch==${BENCH_TORCH_VERSION:-2.13.0}"
# Everything else from the lock (exact versions and their hashes: a study's runs all see the same
# physics); scripts/lock.sh regenerates it. BENCH_UNLOCKED=1 takes pyproject.toml's ranges instead.
if [ "${BENCH_UNLOCKED:-0}" = 1 ]; then
  "$VENV/bin/python" -m pip install -q -e ".[dev]"
else
  "$VENV/bin/python" -m pip install -q --require-hashes -r requirements.lock
  "$VENV/bin/python" -m pip install -q --no-deps -e .
fi
echo "install.sh: ready ($VENV/bin/bench)"

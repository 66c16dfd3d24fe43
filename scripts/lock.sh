#!/usr/bin/env bash
# Regenerates requirements.lock: every dependency of bench (and its dev tools) pinned with its
# hashes, resolved against torch ${BENCH_TORCH_VERSION:-2.13.0}, which install.sh installs on its own
# first (its CPU and CUDA builds are different files, so torch stays out of the hashed lock).
# Run after changing pyproject.toml's dependencies; commit the result. Takes several minutes.
set -euo pipefail
cd "$(dirname "$0")/.."
TOOLS=${TOOLS:-.lock-tools}
[ -x "$TOOLS/bin/pip-compile" ] || { python3 -m venv "$TOOLS" && "$TOOLS/bin/pip" install -q "pip-tools==7.7.0"; }
constraint=$(mktemp)
trap 'rm -f "$constraint"' EXIT
echo "torch==${BENCH_TORCH_VERSION:-2.13.0}" > "$constraint"
CUSTOM_COMPILE_COMMAND="scripts/lock.sh" "$TOOLS/bin/pip-compile" -q --extra dev --generate-hashes \
  --unsafe-package torch --strip-extras --no-emit-index-url --no-emit-find-links \
  -c "$constraint" --output-file requirements.lock pyproject.toml
echo "lock.sh: requirements.lock written"

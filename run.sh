#!/usr/bin/env bash
# The main job: sets up .venv on first use, then trains on localhost.
# Extra arguments go to `l2c train` (see `./run.sh --help`).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
bash scripts/ensure_env.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
exec .venv/bin/l2c train "$@"

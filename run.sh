#!/usr/bin/env bash
# The main job: sets up .venv on first use, then trains on localhost with every
# role in its own process over Zenoh (peer mode on loopback, no router):
# `l2c up`. Extra arguments go to it (see `./run.sh --help`), e.g.
#   ./run.sh --run demo --steps 20000
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
bash scripts/ensure_env.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
exec .venv/bin/l2c up "$@"

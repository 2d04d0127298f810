#!/usr/bin/env bash
# Creates .venv on first use and installs the project into it (idempotent: again only when
# pyproject.toml changed). torch is installed first and pinned: the CPU wheel on disk; an
# unpinned torch would pull a multi-GB CUDA build. pip's output goes to .venv/install.log.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
STAMP="$VENV/.l2c-installed"
if [[ ! -x "$VENV/bin/python" ]]; then
    python3 -m venv "$VENV"
fi
if [[ ! -f "$STAMP" || "$ROOT/pyproject.toml" -nt "$STAMP" ]]; then
    echo "setting up $VENV (torch 2.13.0 CPU, zenoh, mujoco, ...; about a minute the first time)" >&2
    LOG="$VENV/install.log"
    if ! { "$VENV/bin/pip" install --upgrade pip \
           && "$VENV/bin/pip" install torch==2.13.0 \
           && "$VENV/bin/pip" install -e "$ROOT[test]"; } > "$LOG" 2>&1; then
        tail -n 40 "$LOG" >&2
        echo "installation failed; the whole log is in $LOG" >&2
        exit 1
    fi
    touch "$STAMP"
fi

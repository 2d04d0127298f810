"""`l2c train`: the one-process (serial) trainer behind the CLI.

The CLI builds ``deploy.serial.config.SerialConfig`` from command-line flags (help text from the field
docstrings): the run's own settings (``--env``, ``--total-steps``, ``--eval-*``, ``--run-dir``, ...) and the learning
settings in ``train`` (``--train-*``, the same as ``l2c up``'s), where ``--preset`` puts its values; then calls
``run(config)``.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from deploy.cli.command import Command
from deploy.config import save
from deploy.report.train import tensorboard_note, write_report
from deploy.serial.config import SerialConfig, read_serial_file
from deploy.serial.trainer import SerialTrainer


def run(config: SerialConfig) -> int:
    """Train until config.total_steps; on Ctrl-C save a checkpoint (resume with resume=True).

    The run folder gets config.toml, metrics.csv, TensorBoard events, checkpoint.pt and report/
    (summary.json with finished / interrupted / failed, learning_curve.png). Prints the evaluation
    history as one JSON line at the end. Returns the exit status.
    """
    run_dir = Path(config.run_dir)
    try:
        trainer = SerialTrainer(config)
    except (ValueError, ImportError, AttributeError, TypeError) as err:  # e.g. a discrete action space
        print(f"l2c train: error: {err}", file=sys.stderr)
        return 2
    with trainer:  # its envs are closed however the run ends
        save(config, run_dir / "config.toml")
        print(tensorboard_note(run_dir), file=sys.stderr)
        started = time.monotonic()
        status, code = "failed", 1
        try:
            history = trainer.train()
            status, code = "finished", 0
        except KeyboardInterrupt:
            path = trainer.save_checkpoint()
            print(f"interrupted at env step {trainer.env_step}; checkpoint saved to {path}")
            status, code = "interrupted", 130
            return code
        finally:
            summary = write_report(run_dir, status, trainer.env_step, trainer.episode, time.monotonic() - started)
    last = history[-1] if history else {}
    print(json.dumps({"command": "train", "status": summary["status"], "env_steps": trainer.env_step,
                      "episodes": trainer.episode, "run_dir": config.run_dir, "last_eval": last}))
    return code


COMMAND = Command(config=SerialConfig, run=run, preset_section=("train",), read_config=read_serial_file)
"""What `l2c train` is to the CLI."""

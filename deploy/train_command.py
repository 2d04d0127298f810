"""`l2c train`: the one-process (serial) trainer behind the CLI.

The CLI builds ``Config`` from command-line flags (help text from the field docstrings; the
fields ``agent`` and ``critic`` are nested dataclasses ``AgentConfig`` and ``CriticConfig``)
and calls ``run(config)``. ``preset(name)`` gives the named starting points ("default",
"paper"); ``PRESETS`` lists them.
"""

from __future__ import annotations

import json

from deploy.run_config import PRESETS, TrainConfig, preset
from deploy.serial_trainer import SerialTrainer

Config = TrainConfig

__all__ = ["Config", "PRESETS", "preset", "run"]


def run(config: TrainConfig) -> int:
    """Train until config.total_steps; on Ctrl-C save a checkpoint (resume with resume=True).

    Prints the evaluation history as one JSON line at the end. Returns the exit status.
    """
    trainer = SerialTrainer(config)
    try:
        history = trainer.train()
    except KeyboardInterrupt:
        path = trainer.save_checkpoint()
        print(f"interrupted at env step {trainer.env_step}; checkpoint saved to {path}")
        return 130
    last = history[-1] if history else {}
    print(json.dumps({"command": "train", "env_steps": trainer.env_step,
                      "episodes": trainer.episode, "run_dir": config.run_dir,
                      "last_eval": last}))
    return 0

"""``l2c critic``: the central critic's process (critic, target critic, replay buffer)."""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from common.checkpoint import FATAL_EXIT, CheckpointError
from common.device import DeviceUnavailable, resolve_device
from critic.node import CriticNode, CriticNodeSettings
from deploy.build.role_config import CriticRunConfig, read_role_file
from deploy.build.roles import actor_copies, agent_layout, make_critic
from deploy.build.seeds import sampling_seed
from deploy.cli.command import Command
from protocol.keys import Role
from protocol.layout import image_shape_of
from protocol.node import NodeRuntime


def run(config: CriticRunConfig) -> int:
    torch.set_num_threads(config.train.torch_threads)
    c = config.train
    try:
        device = resolve_device(c.device, "--train-device")
    except DeviceUnavailable as err:  # the same on every restart: not restarted by l2c up
        logging.getLogger("l2c").error("l2c critic: %s", err)
        return FATAL_EXIT
    settings = CriticNodeSettings(
        team=config.team,
        lockstep=config.lockstep,
        seed=sampling_seed(c.seed),
        learning_starts=c.learning_starts,
        updates_per_step=c.updates_per_step,
        timeout_s=config.timeout_s,
        groups=config.groups,
        checkpoint_path=str(Path(config.run_dir) / "checkpoints" / "critic.pt"),
        checkpoint_every=config.checkpoint_every,
        max_transitions=config.max_transitions,
        update_wire_dtype=c.update_wire_dtype,
        actors_learn_at=c.actors_learn_at,
        actor_sync_every=c.actor_sync_every,
        actor_sync_key_every=c.actor_sync_key_every,
    )
    try:
        with NodeRuntime(config.run, Role.CRITIC, "main", config.bus, announce_on_enter=False) as node:
            return CriticNode(node, settings, lambda layouts: make_critic(c, layouts, device),
                              lambda layouts: actor_copies(c, config.team, layouts, device),
                              lambda agent, spaces: agent_layout(c, config.team, agent, spaces.vector_dim,
                                                                 image_shape_of(spaces.image_shape),
                                                                 spaces.action_dim)).run()
    except CheckpointError as err:
        logging.getLogger("l2c").error("%s: not restarting (fix or move the file away)", err)
        return FATAL_EXIT


COMMAND = Command(config=CriticRunConfig, run=run, preset_section=("train",), read_config=read_role_file)
"""What `l2c critic` is to the CLI."""

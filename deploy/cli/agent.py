"""``l2c agent --id uav1``: one agent's process (encoder, actor, target actor, image buffer)."""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from agents.node import AgentNode, AgentNodeSettings
from common.checkpoint import FATAL_EXIT, CheckpointError
from common.device import DeviceUnavailable, resolve_device
from deploy.build.role_config import AgentRunConfig, read_role_file
from deploy.build.roles import make_agent_learner, make_sent_store
from deploy.build.seeds import episode_seed
from deploy.cli.command import Command
from protocol.keys import Role
from protocol.node import NodeRuntime

log = logging.getLogger("l2c.agent")


def run(config: AgentRunConfig) -> int:
    torch.set_num_threads(config.train.torch_threads)
    try:
        device = resolve_device(config.train.device, "--train-device")
    except DeviceUnavailable as err:  # the same on every restart: not restarted by l2c up
        logging.getLogger("l2c").error("l2c agent: %s", err)
        return FATAL_EXIT
    settings = AgentNodeSettings(
        agent_id=config.id, team=config.team, lockstep=config.lockstep,
        learning_starts=config.train.learning_starts, encoder_every=config.train.encoder_every,
        timeout_s=config.timeout_s, groups=config.groups,
        checkpoint_path=str(Path(config.run_dir) / "checkpoints" / f"agent-{config.id}.pt"),
        checkpoint_every=config.checkpoint_every, update_wire_dtype=config.train.update_wire_dtype,
        feature_dtype=config.train.feature_dtype,
        actors_learn_at=config.train.actors_learn_at, actor_sync_every=config.train.actor_sync_every,
        message_dropout=config.train.message_dropout)
    try:
        with NodeRuntime(config.run, Role.AGENT, config.id, config.bus, announce_on_enter=False) as node:
            return AgentNode(node, settings,
                             lambda spaces: make_agent_learner(config.train, config.team, config.id, spaces, device),
                             # Actors trained at the critic: it never asks for what this agent sent.
                             (lambda learner: make_sent_store(config.train, learner, config.groups))
                             if config.train.actors_learn_at == "agents" else None,
                             reset_seed=episode_seed).run()
    except CheckpointError as err:
        logging.getLogger("l2c").error("%s: not restarting (fix or move the file away)", err)
        return FATAL_EXIT


COMMAND = Command(config=AgentRunConfig, run=run, preset_section=("train",), read_config=read_role_file)
"""What `l2c agent` is to the CLI."""

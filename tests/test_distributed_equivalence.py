"""Deterministic lockstep: the distributed roles learn exactly what the one-process trainer learns.

Simulator, the agents and the critic run as nodes on real loopback Zenoh (threads of this
process, each with its own session); after the same K env steps their actor and critic
parameters must equal the serial trainer's, to float tolerance. The two-agent task (one seeker, one
observer) and teams of three (two seekers and an observer; a seeker and two observers) are covered.
"""

from __future__ import annotations

import dataclasses
import json
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from fakes import RUN, NodeThread

from agents.config import AgentConfig
from agents.node import AgentNode, AgentNodeSettings
from common import checkpoint as common_checkpoint
from common.checkpoint import load_checkpoint
from common.device import resolve_device
from critic.config import CriticConfig
from critic.node import CriticNode, CriticNodeSettings
from deploy.build.learn_config import LearnConfig
from deploy.build.roles import actor_copies, make_agent_learner, make_critic, make_sent_store
from deploy.build.seeds import episode_seed
from deploy.serial import trainer as serial_trainer
from deploy.serial.config import SerialConfig
from deploy.serial.trainer import SerialTrainer
from protocol import keys
from protocol.bus import BadInputLog, BusConfig, Inbox, open_session
from protocol.keys import Role
from protocol.ports import free_port
from simulator.config import SimConfig
from simulator.node import SimNode, SimNodeConfig

K = 60
EPISODES = {"max_episode_steps": 25, "success_radius_m": 9.0, "min_start_distance_m": 9.5}
"""Short episodes with a wide success radius: the K steps cross a truncation (step 25) and a termination."""
CHECKPOINT_AT = 31
"""Mid-episode, at a weight sending of the actors at the critic (10, 17, 24, 31, ...)."""


def training(observation: str, seekers: int = 1, observers: int = 1) -> SerialConfig:
    return SerialConfig(
        env_kwargs=json.dumps({"observation": observation, "reward": "shaped", "seekers": seekers,
                               "observers": observers, **EPISODES}),
        total_steps=K,
        eval_every=0,
        checkpoint_every=0,
        progress=False,
        log_every=1000,
        train=LearnConfig(
            learning_starts=10,
            seed=3,
            encoder_every=4,
            # the default keypoint encoder, its pre-training burst from step 20 (on a thread, in use from step 30)
            # and its later updates
            agent=AgentConfig(hidden=32, hidden_layers=1, feature_dim=8, conv_channels=8, conv_layers=3,
                              encoder_batch=8, encoder_pretrain_updates=3, encoder_pretrain_step=20,
                              encoder_pretrain_lag=10),
            critic=CriticConfig(hidden=32, hidden_layers=1, batch_size=16, replay_capacity=1000),
        ),
    )


CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


def _keep_each_checkpoint(monkeypatch: pytest.MonkeyPatch, module: Any, counter: str) -> None:
    """``module``'s checkpoints go to ``<path>.<state[counter]>``, so a later one does not overwrite them."""
    save = module.save_checkpoint
    monkeypatch.setattr(module, "save_checkpoint",
                        lambda path, state, *rest: save(f"{path}.{state[counter]}", state, *rest))


def _assert_states_close(mine: Any, theirs: Any, where: str = "", skip: tuple[str, ...] = (), **tolerance) -> None:
    """Two checkpointed states (nested dicts and lists of tensors, arrays and numbers) agree, but for ``skip``."""
    if where.endswith(skip):
        return
    if isinstance(mine, dict):
        assert mine.keys() == theirs.keys(), where
        for k in mine:
            _assert_states_close(mine[k], theirs[k], f"{where}.{k}", skip, **tolerance)
    elif isinstance(mine, list | tuple):
        assert len(mine) == len(theirs), where
        for i, (a, b) in enumerate(zip(mine, theirs, strict=True)):
            _assert_states_close(a, b, f"{where}[{i}]", skip, **tolerance)
    elif isinstance(mine, torch.Tensor):
        torch.testing.assert_close(mine, theirs, **tolerance, msg=lambda m: f"{where}: {m}")
    elif isinstance(mine, np.ndarray):
        np.testing.assert_allclose(mine, theirs, err_msg=where, **tolerance)
    else:
        assert mine == theirs, where


LINK = {"message_loss": 0.3, "message_outage": 4}
"""The lossy link of the cases with ``link`` (SimConfig fields), under a message dropout and with message ages on."""


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=CUDA)])
@pytest.mark.parametrize(("observation", "wire", "actors", "message_gradient", "reconstruction", "relabel", "link",
                          "team"), [
    ("ground_truth", "float32", "agents", "critic", 0.0, False, False, "1x1"),
    ("camera", "float32", "agents", "critic", 0.0, False, False, "1x1"),
    ("ground_truth", "float16", "agents", "critic", 0.0, False, False, "1x1"),
    ("ground_truth", "float16", "critic", "critic", 0.0, False, False, "1x1"),
    ("ground_truth", "float16", "critic", "listeners", 0.0, False, False, "1x1"),
    ("ground_truth", "float32", "agents", "critic", 10.0, False, False, "1x1"),
    ("ground_truth", "float16", "critic", "critic", 10.0, True, False, "1x1"),
    # ... given what their listeners know (AgentConfig.message_code_given_listeners)
    pytest.param("ground_truth", "float16", "critic", "critic", "given", True, False, "1x1", id="code-given"),
    ("ground_truth", "float32", "agents", "critic", 0.0, False, True, "1x1"),
    ("ground_truth", "float16", "critic", "listeners", 0.0, True, True, "1x1"),
    ("ground_truth", "float16", "critic", "listeners", 0.0, True, "hold", "1x1"),
    # teams of three: seekers x observers
    ("ground_truth", "float32", "agents", "critic", 0.0, False, False, "2x1"),
    ("ground_truth", "float16", "critic", "listeners", 0.0, False, False, "1x2")])
def test_distributed_lockstep_equals_serial_trainer(tmp_path, monkeypatch, observation: str, wire: str, actors: str,
                                                    message_gradient: str, reconstruction: float | str, relabel: bool,
                                                    link: bool | str, team: str, device: str) -> None:
    """float16 on the wire: the serial trainer rounds actions and Q-gradients as the wire does, so the
    parameters still agree (without that rounding they drift apart after the first actor round). Actors
    trained at the critic: its copies learn what the serial trainer's learn, and the agents act with the weights
    sent every 7 transitions, rounded as the wire rounds them; and so with the messages learning through their
    listeners there, with the messages coding their speakers' observations (at the agents, and at the critic
    with the replay's messages relabelled). The critic's checkpoint mid-run holds the serial trainer's state after
    the same step: it is saved once the step is done, never halfway. With ``link``: the simulator's lossy link and
    the message dropout lose the same messages at the agent nodes as in the serial trainer (agents.link), the
    critic stores those transitions, and the ages of the heard messages are part of every observation; with ``link``
    "hold" the listeners also hold the last heard message in a lost one's slot (``AgentConfig.message_hold``), and
    the critic relabels the held slots from the observations they were sent from. With ``reconstruction`` "given" the
    copies' message decoders also read their listeners' own observations of the batch rows."""
    seekers, observers = (int(n) for n in team.split("x"))
    run = training(observation, seekers, observers)
    sim_link = LINK if link else {}
    if link:
        run.env_kwargs = json.dumps({**json.loads(run.env_kwargs), **LINK})
        run.train.message_dropout = 0.2
        run.train.agent.message_age_steps = 5
        run.train.agent.message_hold = link == "hold"
    sim_config = SimConfig(observation=observation, reward="shaped", seed=3, seekers=seekers, observers=observers,
                           **EPISODES, **sim_link)
    names = list(sim_config.agent_names)
    config = run.train  # the learning settings the serial trainer and every role share
    config.update_wire_dtype = wire
    config.actors_learn_at = actors
    config.critic.message_gradient = message_gradient
    config.critic.relabel_messages = relabel
    # "given": weight 10, the decoder also reading the listeners' own observations
    config.agent.message_reconstruction = 10.0 if reconstruction == "given" else reconstruction
    config.agent.message_code_given_listeners = reconstruction == "given"
    config.actor_sync_every = 7
    run.run_dir = str(tmp_path / "serial")
    config.device = device  # the serial trainer's; the roles get theirs as their commands give it
    run.checkpoint_every = CHECKPOINT_AT
    _keep_each_checkpoint(monkeypatch, serial_trainer, "env_step")
    _keep_each_checkpoint(monkeypatch, common_checkpoint, "transitions")  # the critic's CheckpointFile
    on = resolve_device(device)
    # GPU kernels may sum in another order from one call to the next: a little more slack there.
    tolerance = {"rtol": 1e-5, "atol": 1e-6} if device == "cpu" else {"rtol": 1e-4, "atol": 1e-5}
    serial = SerialTrainer(run)
    serial.train()

    hub = free_port()
    # Learners seed torch's global generator while they build; build them one at a time.
    build_lock = threading.Lock()

    def agent_node(agent: str):
        settings = AgentNodeSettings(
            agent_id=agent,
            team=names,
            lockstep=True,
            learning_starts=config.learning_starts,
            encoder_every=config.encoder_every,
            update_wire_dtype=config.update_wire_dtype,
            actors_learn_at=actors,
            actor_sync_every=config.actor_sync_every,
            message_dropout=config.message_dropout,
        )

        def make(spaces):
            with build_lock:
                return make_agent_learner(config, names, agent, spaces, on)

        return NodeThread(
            Role.AGENT,
            agent,
            lambda rt: AgentNode(rt, settings, make,
                                 (lambda learner: make_sent_store(config, learner)) if actors == "agents" else None,
                                 reset_seed=episode_seed),
            connect=[f"tcp/127.0.0.1:{hub}"],
        )

    def make_critic_locked(layouts):
        with build_lock:
            return make_critic(config, layouts, on)

    def make_copies_locked(layouts):
        with build_lock:
            return actor_copies(config, names, layouts, on)

    critic_settings = CriticNodeSettings(
        team=names,
        seed=config.seed,
        learning_starts=config.learning_starts,
        updates_per_step=config.updates_per_step,
        max_transitions=K,  # the critic stops after K: lockstep agents then freeze, waiting for it
        update_wire_dtype=config.update_wire_dtype,
        actors_learn_at=actors,
        actor_sync_every=config.actor_sync_every,
        checkpoint_path=str(tmp_path / "critic.pt"),
        checkpoint_every=CHECKPOINT_AT,
    )
    sim_stop = threading.Event()
    sim = SimNode(
        SimNodeConfig(
            run=RUN,
            bus=BusConfig(listen=[f"tcp/127.0.0.1:{hub}"]),
            timeout_s=60,
            sim=dataclasses.replace(sim_config, seed=config.seed),
        ),
        stop=sim_stop,
        episode_seed=episode_seed,
    )
    sim_thread = threading.Thread(target=sim.run, daemon=True)
    sim_thread.start()
    critic = NodeThread(
        Role.CRITIC,
        "main",
        lambda rt: CriticNode(rt, critic_settings, make_critic_locked, make_copies_locked),
        connect=[f"tcp/127.0.0.1:{hub}"],
    )
    agents = {a: agent_node(a) for a in names}
    done = threading.Event()
    with open_session(BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{hub}"])) as watcher:
        progress = Inbox(
            watcher,
            keys.data_key(RUN, keys.CRITIC_PROGRESS, "main"),
            keys.CRITIC_PROGRESS.schema,
            BadInputLog("watcher"),
            RUN,
        )
        outcomes = Inbox(watcher, keys.data_key(RUN, keys.OUTCOME, keys.ENV_ID), keys.OUTCOME.schema,
                         BadInputLog("watcher"), RUN)
        critic.start()
        for node in agents.values():
            node.start()
        final = None
        while final is None:
            got = progress.get(timeout=120)
            assert got is not None, "the distributed run stalled"
            if got.message.transitions == K:
                final = got.message
        # The last round's Q-gradients may still be in flight to the agents.
        for _ in range(600):
            if all(n.node.gradients_applied == final.gradients for n in agents.values()):
                done.set()
                break
            done.wait(0.05)
        applied = {a: n.node.gradients_applied for a, n in agents.items()}
        assert done.is_set(), f"agents applied {applied} of {final.gradients} Q-gradients ({final})"
        progress.undeclare()
        ends = {(o.message.step, o.message.terminated, o.message.truncated) for o in outcomes.drain()
                if o.message.terminated or o.message.truncated}
        outcomes.undeclare()
    # The ground-truth run of the two-agent task crosses a truncation (step 25) and a termination (step 36); the
    # camera policy's episodes differ and end by the time limit (steps 25 and 51), as the teams of three do.
    assert any(trunc for _, _, trunc in ends), ends
    if observation == "ground_truth" and team == "1x1":
        assert any(term for _, term, _ in ends), ends
    sim_stop.set()
    for node in (critic, *agents.values()):
        node.stop()
    sim_thread.join(timeout=30)

    assert critic.node.transitions == serial.env_step == K
    lost = sum(n.node.counters["link_lost"] for n in agents.values())
    assert (lost > 0) == bool(link) and critic.node.counters["unheard_skipped"] == 0
    if link:  # the critic stored what the serial trainer stored, the lost messages' zeros and the ages with them
        assert all(n.node.learner.spec.age_dim == 1 for n in agents.values())
        frames = serial.replay.filled
        assert critic.node.replay.filled == frames and critic.node.replay.num_valid == serial.replay.num_valid == K
        for mine, theirs in zip(critic.node.replay.obs, serial.replay.obs, strict=True):
            for a, b in zip(mine, theirs, strict=True):
                np.testing.assert_allclose(a[:frames], b[:frames], rtol=1e-5, atol=1e-6)
        held = 0
        for i, spec in enumerate(serial.specs):  # a held slot: an older message (not zeros) with an age above 0
            stored = np.concatenate([np.asarray(a[:frames], np.float32) for a in serial.replay.obs[i]], axis=1)
            start = spec.own_obs_dim
            slot, age = stored[:, start:start + spec.received_dim], stored[:, start + spec.received_dim]
            held += int(np.sum(np.any(slot != 0, axis=1) & (age > 0)))
        assert (held > 0) == (link == "hold"), held
        assert all(n.node.learner.spec.message_hold == (link == "hold") for n in agents.values())
        assert all(copy.spec.message_hold == (link == "hold") for copy in critic.node.copies)  # from the agents' specs
    # What travelled: a float16 Q-gradient takes 2 bytes a value, a float32 one 4, plus a header of ~120 B.
    bytes_per_value = {"float32": 4, "float16": 2}[wire]
    streams = {rates.key.split("/")[-1] for rates in critic.runtime.meter.rates()}
    for rates in critic.runtime.meter.rates():
        if rates.key.endswith("/q_gradient"):
            values = 16 * critic.node.action_dims[names.index(rates.key.split("/")[3])]  # M=16 rows
            assert values * bytes_per_value < rates.size_mean < values * bytes_per_value + 160, rates
        if rates.key.endswith("/actor_weights"):
            # Deltas on the sending before, the first on the initial weights both ends built (protocol.weights_delta):
            # less than the weights' own bytes on average, and the agents act with the very values sent (below).
            values = critic.node.copies[names.index(rates.key.split("/")[3])].actor_weights_size()
            assert rates.size_mean < values * bytes_per_value, rates
    assert critic.node.critic.updates == serial.critic.updates > 0
    node_saved = load_checkpoint(tmp_path / f"critic.pt.{CHECKPOINT_AT}")
    serial_saved = load_checkpoint(Path(run.run_dir) / f"checkpoint.pt.{CHECKPOINT_AT}")
    assert node_saved["transitions"] == CHECKPOINT_AT and node_saved["rounds_left"] == 0
    _assert_states_close(node_saved["critic"], serial_saved["critic"], "critic", **tolerance)
    if actors == "critic":
        # The copies have also taken in what the agents act on next, which the serial trainer's take in as it acts.
        norm = ("actor.norm.mean", "actor.norm.var", "actor.norm.count")
        _assert_states_close(node_saved["actor_copies"], serial_saved["actor_copies"], "copies", skip=norm,
                             **tolerance)
        for mine, theirs in zip(node_saved["actor_copies"], serial_saved["actor_copies"], strict=True):
            if "norm.count" in mine["actor"]:
                assert mine["actor"]["norm.count"] == theirs["actor"]["norm.count"] + 1
    for mine, theirs in zip(critic.node.critic.qs.parameters(), serial.critic.qs.parameters(), strict=True):
        torch.testing.assert_close(mine, theirs, **tolerance)
    if reconstruction == "given":  # the decoders that read the listeners' observations were checkpointed above
        assert all(copy.message_code_given for copy in critic.node.copies)
        assert all(copy.message_code_given for copy in serial.copies)
    if actors == "critic":
        # No update round crossed the bus; the weights went out at 10, 17, ..., 59 transitions.
        assert "actor_weights" in streams and not streams & {"batch_request", "q_gradient"}, streams
        assert final.gradients == 8
        for i, agent in enumerate(names):
            copy, reference = critic.node.copies[i], serial.copies[i]
            assert copy.actor_updates == reference.actor_updates > 0
            # The copy has taken in the observation the agents act on next too (the serial copy will as it acts).
            _assert_states_close(copy.actor.state_dict(), reference.actor.state_dict(), "actor",
                                 skip=("norm.mean", "norm.var", "norm.count"), **tolerance)
            _assert_states_close(copy.target_actor.state_dict(), reference.target_actor.state_dict(), "target",
                                 **tolerance)
            if copy.actor.norm is not None:
                assert copy.state_dict()["actor"]["norm.count"] == reference.state_dict()["actor"]["norm.count"] + 1
            acting, serial_acting = agents[agent].node.learner, serial.agents[i]
            assert acting.actor_updates == 0
            # The parameters are the last sending's; the running statistics are the agent's own, which also took in
            # what it acted on past the serial run's end (it need not wait for the critic between sendings).
            for a, b in zip(acting.actor.parameters(), serial_acting.actor.parameters(), strict=True):
                torch.testing.assert_close(a, b, **tolerance)
            if acting.actor.norm is not None:
                assert acting.actor.norm.count >= serial_acting.actor.norm.count > 1
        return
    assert "actor_weights" not in streams, streams
    for i, agent in enumerate(names):
        distributed, reference = agents[agent].node.learner, serial.agents[i]
        assert distributed.actor_updates == reference.actor_updates > 0
        for mine, theirs in zip(distributed.actor.parameters(), reference.actor.parameters(), strict=True):
            torch.testing.assert_close(mine, theirs, **tolerance)
        for mine, theirs in zip(
            distributed.target_actor.parameters(), reference.target_actor.parameters(), strict=True
        ):
            torch.testing.assert_close(mine, theirs, **tolerance)
        assert (distributed.message_decoder is None) == (reference.message_decoder is None) == (reconstruction == 0)
        if reference.message_decoder is not None:
            for mine, theirs in zip(distributed.message_decoder.parameters(), reference.message_decoder.parameters(),
                                    strict=True):
                torch.testing.assert_close(mine, theirs, **tolerance)
        assert distributed.encoder_updates == reference.encoder_updates
        if reference.encoder is not None:
            assert reference.encoder_updates > 0
            for mine, theirs in zip(distributed.encoder.parameters(), reference.encoder.parameters(), strict=True):
                torch.testing.assert_close(mine, theirs, **tolerance)

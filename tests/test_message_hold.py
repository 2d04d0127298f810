"""AgentConfig.message_hold: a lost message's slot keeps the last message heard from that peer in the episode."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from agents import AgentConfig, AgentLearner, AgentSpec
from agents.messages import Hearing
from common.checkpoint import checkpoint_problem, layout_record
from critic.config import CriticConfig
from critic.replay import ReplayBuffer
from critic.rounds import fresh_rows, held_sources, relabel_messages, sample_batch
from deploy.build.learn_config import LearnConfig
from deploy.build.policies import load_team
from deploy.build.roles import agent_layout
from deploy.cli import command_config
from deploy.serial.config import SerialConfig
from deploy.serial.trainer import SerialTrainer
from protocol.codec import decode, encode
from protocol.layout import AgentLayout, age_columns
from protocol.schemas import AgentSpecMessage

torch.set_num_threads(1)


# ------------------------------------------------------------------------------ what a listener hears
def test_a_held_slot_keeps_the_last_heard_message_until_a_new_one_comes() -> None:
    hearing = Hearing(["uav2", "ugv"], size=2, age_steps=4, hold=True)
    np.testing.assert_allclose(hearing.start(), [0, 0, 0, 0, 1, 1])  # nothing heard yet: zeros, the oldest age
    one, two = np.array([0.5, -0.5], np.float32), np.array([0.25, 0.75], np.float32)
    np.testing.assert_allclose(hearing.hear(1, {"uav2": one}), [0.5, -0.5, 0, 0, 0, 1])
    sent = two.copy()
    np.testing.assert_allclose(hearing.hear(2, {"ugv": sent}), [0.5, -0.5, 0.25, 0.75, 0.25, 0])  # uav2 held
    sent[:] = 9.0  # the caller's array changes: what was heard does not
    np.testing.assert_allclose(hearing.hear(3, {}), [0.5, -0.5, 0.25, 0.75, 0.5, 0.25])  # both held, older
    np.testing.assert_allclose(hearing.hear(4, {"uav2": two}), [0.25, 0.75, 0.25, 0.75, 0, 0.5])  # a fresh one
    np.testing.assert_allclose(hearing.hear(9, {}), [0.25, 0.75, 0.25, 0.75, 1, 1])  # held however old
    np.testing.assert_allclose(hearing.start(), [0, 0, 0, 0, 1, 1])  # a new episode forgets
    np.testing.assert_allclose(hearing.hear(1, {}), [0, 0, 0, 0, 1, 1])
    # Off, the same steps give zeros for a lost message.
    plain = Hearing(["uav2", "ugv"], size=2, age_steps=4)
    plain.start()
    plain.hear(1, {"uav2": one})
    np.testing.assert_allclose(plain.hear(2, {}), [0, 0, 0, 0, 0.25, 1])


def test_holding_without_ages_is_refused_naming_both_fields() -> None:
    with pytest.raises(ValueError, match="message_hold.*message_age_steps"):
        AgentConfig(message_hold=True)
    with pytest.raises(ValueError, match="age_steps"):
        Hearing(["uav2"], size=2, age_steps=0, hold=True)
    with pytest.raises(ValueError, match="message_hold.*age_dim"):
        AgentLayout("uav1", 3, None, 2, 4, 4, age_dim=0, message_hold=True)
    assert AgentConfig(message_hold=True, message_age_steps=3).message_hold


@pytest.mark.parametrize("command", ["train", "up", "agent", "critic"])
def test_every_command_takes_the_flag_and_refuses_it_without_ages(command: str, capsys) -> None:
    on = command_config([command, "--train-agent-message-hold", "--train-agent-message-age-steps", "5"])[1].train
    assert on.agent.message_hold and on.agent.message_age_steps == 5
    with pytest.raises(SystemExit):
        command_config([command, "--train-agent-message-hold", "--train-agent-message-age-steps", "0"])
    assert "message_hold=True: needs message_age_steps > 0" in capsys.readouterr().err


def test_the_layout_carries_hold_only_when_on_and_across_the_wire() -> None:
    team = ["uav1", "uav2", "ugv"]
    aged, held = (agent_layout(LearnConfig(agent={"message_age_steps": 5, "message_hold": h}), team, "uav1", 5, None,
                               2) for h in (False, True))
    assert held.message_hold and not aged.message_hold and held.obs_dim == aged.obs_dim  # nothing more in o_i
    # A checkpoint of a run without hold records no message_hold, and fits; one trained with it does not fit a run
    # without it (nor the other way round): a policy trained holding is run holding.
    assert "message_hold" not in layout_record(aged) and layout_record(held)["message_hold"] is True
    assert checkpoint_problem(layout_record(aged), layout_record(held)) is not None
    back = decode(encode(held.spec_message("r")))
    assert isinstance(back, AgentSpecMessage) and back.message_hold
    assert AgentLayout.from_spec_message(back).message_hold and AgentLayout.from_spec_message(back).age_dim == 2
    assert not AgentLayout.from_spec_message(decode(encode(aged.spec_message("r")))).message_hold
    # The age columns of the message slots: after the received messages, one per speaking peer in team order.
    layouts = [agent_layout(LearnConfig(agent={"message_age_steps": 5}), team, a, 5, None, 2) for a in team]
    assert age_columns(layouts) == [13, 14, 13, 14, 13, 14]  # 5 state + 2 x 4 messages, then the ages


# ------------------------------------------------------------------------------ the critic's relabelling
# The vector task's two UAVs, with ages (A = 3) and hold: each hears the other.
A = 3
SPECS = [AgentSpec("uav1", vector_dim=6, image_shape=None, action_dim=2, received_dim=3, message_dim=4,
                   feature_dim=0, age_dim=1, message_hold=True),
         AgentSpec("uav2", vector_dim=4, image_shape=None, action_dim=0, received_dim=4, message_dim=3,
                   feature_dim=0, age_dim=1, message_hold=True)]


def _episodes(speakers, capacity: int = 200, length: int = 12, episodes: int = 3, loss: float = 0.6):
    """A replay of episodes whose messages were sent by ``speakers``, heard through ``Hearing`` with hold: each
    message lost with probability ``loss`` (the same steps for the same speakers' seeds)."""
    rng = np.random.default_rng(0)
    replay = ReplayBuffer(capacity, [[(s.obs_dim, "float32")] for s in SPECS], [s.ext_action_dim for s in SPECS])
    hearings = [Hearing(["uav2"], 3, A, hold=True), Hearing(["uav1"], 4, A, hold=True)]
    for _ in range(episodes):
        tails = [h.start() for h in hearings]
        actions: list[np.ndarray] = []
        for t in range(length):
            obs = [np.concatenate([rng.normal(size=s.vector_dim).astype(np.float32), tails[i]])
                   for i, s in enumerate(SPECS)]
            if t == 0:
                replay.start_episode(obs)
            else:
                replay.add(actions, 0.0, t == length - 1, obs)
            actions = [speakers[i].act(obs[i], explore=False) for i in range(2)]
            sent = {"uav1": actions[0][2:], "uav2": actions[1][0:]}
            lost = rng.random(2) < loss
            tails = [h.hear(t + 1, {p: sent[p] for p in h.peers if not lost[i]})
                     for i, h in enumerate(hearings)]
    return replay


def _speakers() -> tuple[list[AgentLearner], list[AgentLearner]]:
    """Today's actors (deaf to what they hear, so that a message computed from a stored observation, which holds the
    old code's messages, is what they would have sent all along) and yesterday's."""
    config = AgentConfig(hidden=16, message_age_steps=A, message_hold=True)
    today = [AgentLearner(s, config, seed=i, actor_only=True) for i, s in enumerate(SPECS)]
    yesterday = [AgentLearner(s, config, seed=10 + i) for i, s in enumerate(SPECS)]
    with torch.no_grad():
        for learner in today + yesterday:
            learner.actor.out.weight.mul_(300.0)  # messages of order one, not the fresh head's 1e-3
        for learner in today:
            learner.actor.body[0].weight[:, learner.spec.vector_dim:] = 0.0
    return today, yesterday


def test_held_slots_are_relabelled_from_the_observation_their_message_was_sent_from() -> None:
    today, yesterday = _speakers()
    replay, reference = _episodes(yesterday), _episodes(today)  # the same steps, had today's actors spoken
    frames = np.flatnonzero(replay.valid)
    stale = replay.gather(frames, previous=True)
    stale.held = held_sources(replay, stale, SPECS)
    fixed = relabel_messages(stale, today)
    truth = reference.gather(frames, previous=True)
    for i, spec in enumerate(SPECS):
        np.testing.assert_allclose(fixed.obs[i], truth.obs[i], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(fixed.next_obs[i], truth.next_obs[i], rtol=1e-6, atol=1e-6)
        k = spec.vector_dim
        slot, age = stale.obs[i][:, k:-1], stale.obs[i][:, -1]
        held = np.any(slot != 0, axis=1) & (age > 0)
        assert held.sum() > 5 and (age[held] == 1).any()  # held slots, some older than A steps
        assert not np.allclose(slot[held], truth.obs[i][held, k:-1])  # as stored they speak yesterday's code
        assert stale.held is not None and stale.held[i].has_obs[held].all()
        # Fresh slots are told by their age, not by their values (a held slot is not zeros either).
        np.testing.assert_array_equal(fresh_rows(stale.obs[i], slice(k, k + 3), spec.obs_dim - 1)[:, 0], age == 0)
    # Without the sources the held slots would stay as heard: the rewrite is what makes them match.
    unsourced = relabel_messages(replay.gather(frames, previous=True), today)
    assert not np.allclose(unsourced.obs[0], truth.obs[0])


def test_a_held_slot_whose_sending_is_no_longer_stored_stays_as_heard() -> None:
    today, yesterday = _speakers()
    replay, reference = _episodes(yesterday, capacity=10, episodes=1), _episodes(today, capacity=10, episodes=1)
    frames = np.flatnonzero(replay.valid)  # the episode's last 10 steps: its first two overwritten
    batch = sample_batch(replay, CriticConfig(batch_size=64, relabel_messages=True), np.random.default_rng(1), SPECS)
    assert batch.held is not None and set(batch.held) == {0, 1}
    fixed = relabel_messages(batch, today)
    stale = replay.gather(batch.index, previous=True)
    truth = reference.gather(batch.index, previous=True)
    lost_sources = 0
    for i, spec in enumerate(SPECS):
        k = spec.vector_dim
        has = batch.held[i].has_obs
        age = stale.obs[i][:, -1]
        held = np.any(stale.obs[i][:, k:-1] != 0, axis=1) & (age > 0)
        np.testing.assert_allclose(fixed.obs[i][has], truth.obs[i][has], rtol=1e-6, atol=1e-6)
        unsourced = held & ~has
        np.testing.assert_array_equal(fixed.obs[i][unsourced], stale.obs[i][unsourced])
        lost_sources += int(unsourced.sum())
    assert lost_sources > 0 and frames.size == 9


# ------------------------------------------------------------------------------ the serial trainer
def test_the_serial_trainer_stores_the_held_messages(tmp_path: Path) -> None:
    """Through a lossy link the replay holds, where a message was lost, the last one heard in the episode."""
    env = {"observation": "ground_truth", "max_episode_steps": 15, "message_loss": 0.5}
    learn = LearnConfig(learning_starts=10, agent={"hidden": 16, "hidden_layers": 1, "message_size": 2,
                                                   "message_age_steps": 4, "message_hold": True},
                        critic={"hidden": 16, "hidden_layers": 1, "batch_size": 8, "replay_capacity": 500})
    trainer = SerialTrainer(SerialConfig(env_kwargs=json.dumps(env), total_steps=60, eval_every=0, checkpoint_every=0,
                                         progress=False, run_dir=str(tmp_path), train=learn))
    trainer.train()
    assert trainer.specs[0].message_hold and all(h.hold for h in trainer.team.channel().hearings)
    replay, spec = trainer.replay, trainer.specs[0]
    stored = np.concatenate([np.asarray(a[:replay.filled], np.float32) for a in replay.obs[0]], axis=1)
    start = spec.own_obs_dim
    slot, age = stored[:, start:start + spec.received_dim], stored[:, start + spec.received_dim]
    held = 0
    for frame in range(replay.filled):  # one stream: frame k's predecessor is k - 1 within an episode
        if age[frame] > 0 and np.any(slot[frame] != 0):
            assert replay.previous(np.array([frame]))[0] == frame - 1
            np.testing.assert_array_equal(slot[frame], slot[frame - 1])  # held: what the step before heard
            held += 1
    assert held > 5 and replay.num_valid == 60
    # l2c eval runs the team as it trained: holding, from the checkpoint's config.
    team = load_team(tmp_path / "checkpoint.pt")
    assert team.train_config.agent.message_hold and all(h.hold for h in team.policy.channel().hearings)

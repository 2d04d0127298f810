"""Each agent's own reward (``SimConfig.reward_split = "own"``) and the critic with a value per agent
(``CriticConfig.per_agent_rewards``): the task pays it, the wire carries it, the replay keeps it, the critic learns
and differentiates agent i's own value."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from test_trust import EPOCH, LAYOUTS, RUN, TEAM, Recorded, head  # noqa: E402

from critic.config import CriticConfig  # noqa: E402
from critic.learner import CentralCritic  # noqa: E402
from critic.node import CriticNodeSettings  # noqa: E402
from critic.protocol import CriticProtocol  # noqa: E402
from critic.replay import ReplayBuffer  # noqa: E402
from deploy.build.learn_config import LearnConfig  # noqa: E402
from deploy.build.roles import make_critic  # noqa: E402
from deploy.orchestrate.up_config import UpConfig  # noqa: E402
from deploy.serial.config import serial_preset  # noqa: E402
from protocol.codec import decode, encode  # noqa: E402
from protocol.schemas import ObservationMessage, OutcomeMessage  # noqa: E402
from protocol.trust import BadInputLog  # noqa: E402
from simulator import SimConfig  # noqa: E402
from simulator.env import UrbanSearchEnv  # noqa: E402
from simulator.rewards import COLLISION, SUCCESS, Outcome, agent_rewards, team_reward  # noqa: E402

HOVER = np.array([0.0, 0.0], np.float32)
FORWARD = np.array([1.0, 0.0], np.float32)


@pytest.mark.parametrize("reward", ["shaped", "paper", "potential"])
def test_one_seekers_own_reward_is_the_team_reward_bit_for_bit(reward: str) -> None:
    config = SimConfig(reward=reward)
    for outcome in (Outcome(False, False, False, None), Outcome(True, False, True, SUCCESS),
                    Outcome(True, False, False, COLLISION)):
        team = team_reward(config, 7.25, 6.5, outcome)
        assert agent_rewards(config, [7.25], [6.5], outcome, {0}, team, observers=1) == [team, team]


def test_a_collision_is_charged_to_the_seeker_that_touched_and_success_to_every_one() -> None:
    config = SimConfig(seekers=2, observers=1)
    crash = Outcome(True, False, False, COLLISION)
    own = agent_rewards(config, [8.0, 5.0], [7.0, 5.0], crash, touching={1}, team=-7.0, observers=1)
    assert own == pytest.approx([-0.05 + 3.0, -0.05 - 100.0, -7.0])
    won = agent_rewards(config, [8.0, 4.0], [7.0, 2.5], Outcome(True, False, True, SUCCESS), set(), 1.0, 1)
    assert won == pytest.approx([-0.05 + 3.0 + 100.0, -0.05 + 4.5 + 100.0, 1.0])


def test_the_env_pays_each_seeker_its_own_and_the_observers_the_teams() -> None:
    kwargs = dict(seekers=2, observers=1, observation="ground_truth")
    start = {"uav_xy": [(-8.0, 0.0), (8.0, 0.0)], "uav_yaw": [0.0, np.pi / 2], "person_xy": (0.0, -4.0)}
    team, own = UrbanSearchEnv(SimConfig(**kwargs)), UrbanSearchEnv(SimConfig(**kwargs, reward_split="own"))
    for env in (team, own):
        env.reset(seed=0, options=start)
    for _ in range(60):  # uav2 flies north off the road into whatever stands there; uav1 hovers
        actions = {"uav1": HOVER, "uav2": FORWARD}
        _, team_rewards, _, _, _ = team.step(actions)
        _, rewards, _, _, infos = own.step(actions)
        assert rewards["uav3"] == team_rewards["uav3"] == infos["uav1"]["team_reward"]
        if not own.agents:
            break
    assert infos["uav1"]["reason"] == "collision" and own.world.touching_seekers == [1]
    assert rewards["uav2"] < -99.0 < rewards["uav1"]  # only the seeker that crashed pays for it
    assert team_rewards["uav1"] == team_rewards["uav2"] < -99.0


def test_one_seeker_earns_the_same_either_way_over_an_episode() -> None:
    team, own = UrbanSearchEnv(SimConfig(observation="ground_truth")), UrbanSearchEnv(
        SimConfig(observation="ground_truth", reward_split="own"))
    rng = np.random.default_rng(3)
    for env in (team, own):
        env.reset(seed=11)
    while team.agents:
        action = {"uav1": rng.uniform(-1, 1, 2).astype(np.float32)}
        assert team.step(action)[1] == own.step(action)[1]


def test_the_outcome_carries_the_agents_rewards_and_none_by_default() -> None:
    fields = dict(episode_start=False, reward=-0.05, terminated=False, truncated=False, distance=5.0, success=False,
                  collision=None, reason=None, run="r", sender="sim", episode=0, step=1)
    assert decode(encode(OutcomeMessage(**fields))).agent_rewards is None
    sent = np.array([1.5, -100.0, 0.25], np.float32)
    np.testing.assert_array_equal(decode(encode(OutcomeMessage(**fields, agent_rewards=sent))).agent_rewards, sent)


def test_the_replay_keeps_and_returns_each_agents_n_step_return() -> None:
    replay = ReplayBuffer(16, [[(3, "float32")], [(2, "float32")]], [2, 1], agent_rewards=True)
    obs = [np.zeros(3, np.float32), np.zeros(2, np.float32)]
    replay.start_episode(obs)
    for r, own in ((1.0, (2.0, 0.0)), (1.0, (0.5, 1.5))):
        replay.add([np.zeros(2), np.zeros(1)], r, False, obs, agent_rewards=own)
    with pytest.raises(ValueError, match="own rewards"):
        replay.add([np.zeros(2), np.zeros(1)], 1.0, False, obs)
    batch = replay.gather(np.array([0]), n_step=2, gamma=0.5)
    np.testing.assert_allclose(batch.reward, [[2.0 + 0.5 * 0.5, 0.0 + 0.5 * 1.5]])
    again = ReplayBuffer(16, [[(3, "float32")], [(2, "float32")]], [2, 1], agent_rewards=True)
    again.load_state_dict(replay.state_dict())
    np.testing.assert_array_equal(again.agent_rewards, replay.agent_rewards)
    plain = ReplayBuffer(16, [[(3, "float32")], [(2, "float32")]], [2, 1])
    plain.start_episode(obs)
    plain.add([np.zeros(2), np.zeros(1)], 1.0, False, obs)
    with pytest.raises(ValueError, match="no agents' own rewards"):
        again.load_state_dict(plain.state_dict())


@pytest.mark.parametrize("form", ["joint", "sum", "attention"])
def test_each_actor_climbs_its_own_value(form: str) -> None:
    critic = CentralCritic([3, 2], [2, 1], CriticConfig(hidden=8, hidden_layers=1, form=form, per_agent_rewards=True))
    obs = [torch.randn(5, 3), torch.randn(5, 2)]
    actions = [torch.rand(5, 2), torch.rand(5, 1)]
    assert critic.q_values(obs, actions)[0].shape == (5, 2)
    metrics = critic.update(obs, actions, torch.randn(5, 2), torch.full((5,), 0.9), obs, actions)
    assert np.isfinite(metrics["critic_loss"])
    grads, _ = critic.action_gradients(obs, actions, actions)
    for i, a in enumerate(actions):
        a_i = a.clone().requires_grad_(True)
        q = critic.q_values(obs, [a_i if j == i else b for j, b in enumerate(actions)])[0][:, i]
        (expected,) = torch.autograd.grad(q.sum(), a_i)
        torch.testing.assert_close(grads[i], expected)


def _own_critic() -> Recorded:
    config = LearnConfig(critic=CriticConfig(hidden=16, hidden_layers=1, policy_delay=1, batch_size=4,
                                             replay_capacity=100, per_agent_rewards=True))
    settings = CriticNodeSettings(team=TEAM, seed=0, learning_starts=1000, timeout_s=8.0)
    critic, replay = make_critic(config, LAYOUTS)
    return Recorded(CriticProtocol(settings, RUN, BadInputLog("critic"), LAYOUTS, critic, replay, [], [(EPOCH, 0)]))


def _step(node: Recorded, t: int, own: np.ndarray | None, start: bool = False) -> None:
    node.handle(OutcomeMessage(episode_start=start, reward=1.0, terminated=False, truncated=False, distance=5.0,
                               success=False, collision=None, reason=None, agent_rewards=own,
                               **head(t, "sim", epoch=EPOCH)), 0)
    for layout in LAYOUTS:
        node.handle(ObservationMessage(observation=np.zeros(layout.obs_dim, np.float32),
                                       previous_action=np.zeros(0 if start else layout.ext_action_dim, np.float32),
                                       **head(t, layout.name, epoch=EPOCH)), 0)
    node.advance()


def test_the_critic_stores_each_agents_reward_and_refuses_an_outcome_without_them() -> None:
    node = _own_critic()
    _step(node, 0, None, start=True)
    _step(node, 1, np.array([3.0, -1.0], np.float32))
    assert node.transitions == 1
    np.testing.assert_array_equal(node.replay.agent_rewards[0], [3.0, -1.0])
    _step(node, 2, None)  # a simulator paying the team alone: counted, dropped, the critic goes on
    _step(node, 3, np.array([1.0, 2.0, 3.0], np.float32))  # not one per agent
    assert node.bad.counts["no_agent_rewards"] == 2 and node.transitions == 1


def test_the_commands_refuse_a_critic_and_a_task_that_disagree() -> None:
    with pytest.raises(ValueError, match="--train-critic-per-agent-rewards and --sim-reward-split own"):
        serial_preset("default", env_kwargs='{"reward_split": "own"}')
    with pytest.raises(ValueError, match="per_agent_rewards=True"):
        UpConfig(train=LearnConfig(critic=CriticConfig(per_agent_rewards=True)))
    UpConfig(sim=SimConfig(reward_split="own"), train=LearnConfig(critic=CriticConfig(per_agent_rewards=True)))

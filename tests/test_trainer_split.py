"""The split is exact: actor updates from the critic's dQ/da_i equal joint-graph autograd."""

import copy

import pytest
import torch

from agents import AgentConfig, AgentLearner, AgentSpec
from critic import CentralCritic, CriticConfig

torch.set_num_threads(1)

SPECS = [  # heterogeneous: mover+speaker with camera features, speaker only, mover only
    AgentSpec("uav1", vector_dim=6, image_shape=(1, 8, 8), action_dim=2, received_dim=3,
              message_dim=3, feature_dim=5),
    AgentSpec("uav2", vector_dim=0, image_shape=(3, 8, 8), action_dim=0, received_dim=3,
              message_dim=3, feature_dim=5),
    AgentSpec("ugv", vector_dim=4, image_shape=None, action_dim=1, received_dim=6,
              message_dim=0, feature_dim=5),
]


def _setup(twin, action_l2, seed=0):
    acfg = AgentConfig(hidden=16, encoder="conv", conv_channels=4, conv_layers=2, feature_dim=5,
                       action_l2=action_l2, actor_lr=1e-2)
    agents = [AgentLearner(s, acfg, seed=seed + k) for k, s in enumerate(SPECS)]
    ccfg = CriticConfig(hidden=32, twin_q=twin, target_noise_std=0.2)
    critic = CentralCritic([s.obs_dim for s in SPECS], [s.ext_action_dim for s in SPECS], ccfg,
                           seed=seed)
    g = torch.Generator().manual_seed(seed + 100)
    m = 32
    obs = [torch.randn(m, s.obs_dim, generator=g) for s in SPECS]
    nxt = [torch.randn(m, s.obs_dim, generator=g) for s in SPECS]
    acts = [torch.rand(m, s.ext_action_dim, generator=g) * 2 - 1 for s in SPECS]
    rew, disc = torch.randn(m, generator=g), torch.full((m,), 0.95)
    return agents, critic, obs, nxt, acts, rew, disc


@pytest.mark.parametrize("twin,action_l2", [(False, 0.0), (True, 0.0), (True, 1e-3)])
def test_actor_update_from_dq_da_equals_joint_autograd(twin, action_l2):
    agents, critic, obs, nxt, acts, rew, disc = _setup(twin, action_l2)
    # one full round as the trainer / the bus nodes run it
    target_actions = [ag.target_actions(nxt[i]) for i, ag in enumerate(agents)]
    policy_actions = [ag.policy_actions(obs[i]) for i, ag in enumerate(agents)]
    critic.update(obs, acts, rew, disc, nxt, target_actions)
    joint_agents = copy.deepcopy(agents)   # same weights and Adam state
    w_before = [p.clone() for p in critic.qs.parameters()]
    g_before = [p.grad.clone() for p in critic.qs.parameters()]
    grads, _ = critic.action_gradients(obs, acts, policy_actions)
    for i, ag in enumerate(agents):
        ag.policy_gradient_step(obs[i], grads[i])
    # the actor round leaves the critic's weights and accumulated gradients alone
    for p, w, g in zip(critic.qs.parameters(), w_before, g_before, strict=True):
        assert torch.equal(p, w) and torch.equal(p.grad, g)
    # reference: one joint graph actor -> critic, autograd all the way
    for i, ag in enumerate(joint_agents):
        if ag.actor is None:
            continue
        a_i, pre = ag.actor(obs[i])
        all_acts = [a_i if j == i else a for j, a in enumerate(acts)]
        loss = -critic.q_values(obs, all_acts)[0].mean()
        if action_l2:
            loss = loss + action_l2 * (pre**2).mean()
        ag.actor_opt.zero_grad(set_to_none=True)
        critic.qs.zero_grad(set_to_none=True)
        loss.backward()
        for p_split, p_joint in zip(agents[i].actor.parameters(), ag.actor.parameters(),
                                    strict=True):
            torch.testing.assert_close(p_split.grad, p_joint.grad, rtol=1e-5, atol=1e-7)
        ag.actor_opt.step()
        for p_split, p_joint in zip(agents[i].actor.parameters(), ag.actor.parameters(),
                                    strict=True):
            torch.testing.assert_close(p_split, p_joint, rtol=1e-5, atol=1e-7)
    # the policy gradient was not zero (the test would be vacuous otherwise)
    assert all(g.abs().sum() > 0 for g in grads)


def test_td_target_uses_the_target_actors_actions_at_next_obs():
    agents, critic, obs, nxt, acts, rew, disc = _setup(True, 0.0)
    critic.config.target_noise_std = 0.0
    ta = [ag.target_actions(nxt[i]) for i, ag in enumerate(agents)]
    y = critic.td_target(rew, disc, nxt, ta)
    with torch.no_grad():
        x = torch.cat([torch.cat(nxt, 1)] +
                      [ag.target_actor(nxt[i])[0] if ag.target_actor is not None
                       else torch.zeros(32, 0) for i, ag in enumerate(agents)], 1)
        q = torch.min(critic.target_qs[0](x), critic.target_qs[1](x))
    torch.testing.assert_close(y, rew + disc * q)


@pytest.mark.parametrize("action_l2", [0.0, 1e-2])
def test_the_pre_tanh_penalty_pulls_a_saturated_actor_back_within_reach_of_its_gradient(action_l2):
    """An actor pinned at its bounds gets no gradient through tanh and stays there; action_l2 pulls it back."""
    spec = AgentSpec("uav1", vector_dim=6, image_shape=None, action_dim=2, received_dim=3, message_dim=3,
                     feature_dim=0)
    agent = AgentLearner(spec, AgentConfig(hidden=16, action_l2=action_l2, actor_lr=1e-3), seed=0)
    with torch.no_grad():
        agent.actor.out.bias.fill_(13.0)  # every action entry at +1, tanh' ~ 1e-11
    obs = torch.randn(64, spec.obs_dim, generator=torch.Generator().manual_seed(1))
    push_out = torch.ones(64, spec.ext_action_dim)  # the critic keeps asking for more
    metrics = [agent.policy_gradient_step(obs, push_out) for _ in range(300)]
    assert metrics[0]["actor_saturated_fraction"] == 1.0
    if action_l2 == 0:
        assert metrics[-1]["actor_pre_tanh_abs_mean"] > 12.5
        assert metrics[-1]["actor_saturated_fraction"] == 1.0
    else:
        assert metrics[-1]["actor_pre_tanh_abs_mean"] < 6.0


def test_the_message_penalty_pulls_back_the_messages_and_leaves_the_actuators_at_their_bounds():
    spec = AgentSpec("uav1", vector_dim=6, image_shape=None, action_dim=2, received_dim=3, message_dim=3,
                     feature_dim=0)
    agent = AgentLearner(spec, AgentConfig(hidden=16, message_l2=1e-2, actor_lr=1e-3), seed=0)
    with torch.no_grad():
        agent.actor.out.bias.fill_(13.0)
    obs = torch.randn(64, spec.obs_dim, generator=torch.Generator().manual_seed(1))
    for _ in range(300):
        agent.policy_gradient_step(obs, torch.ones(64, spec.ext_action_dim))
    _, pre = agent.actor(obs)
    assert pre[:, :2].abs().min() > 12.5          # the actuators: no gradient through tanh, no penalty
    assert pre[:, 2:].abs().mean() < 6.0          # the messages: pulled back within reach


def test_the_pre_tanh_bound_stops_an_actor_pushed_one_way_near_the_bound_and_lets_it_turn_back_fast():
    spec = AgentSpec("uav1", vector_dim=6, image_shape=None, action_dim=2, received_dim=3, message_dim=3,
                     feature_dim=0)
    obs = torch.randn(64, spec.obs_dim, generator=torch.Generator().manual_seed(1))
    turns = {}
    for bound in (0.0, 3.0):
        agent = AgentLearner(spec, AgentConfig(hidden=16, pre_tanh_bound=bound, actor_lr=1e-3), seed=0)
        for _ in range(1000):  # the critic keeps asking for more
            metrics = agent.policy_gradient_step(obs, torch.ones(64, spec.ext_action_dim))
        if bound:
            assert metrics["actor_pre_tanh_abs_mean"] < bound + 0.1
        else:
            assert metrics["actor_pre_tanh_abs_mean"] > 4.5
        steps = 0
        while float(agent.actor(obs)[0].detach().mean()) > 0 and steps < 3000:  # then the other way
            agent.policy_gradient_step(obs, -torch.ones(64, spec.ext_action_dim))
            steps += 1
        turns[bound] = steps
    assert turns[3.0] * 2 < turns[0.0]

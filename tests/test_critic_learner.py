"""Central critic: TD target by hand, soft updates, schedules, cadences, validation."""

import numpy as np
import pytest
import torch

from critic import CentralCritic, CriticConfig
from critic.networks import AttentionQNetwork

torch.set_num_threads(1)


def _linear_q(critic, weights, bias):
    """Make every Q network (and target) the linear map Q(x) = w.x + b via a 1-layer MLP."""
    for nets in (critic.qs, critic.target_qs):
        for k, q in enumerate(nets):
            lin0, lin1 = q.net[0], q.net[2]
            with torch.no_grad():
                d = lin0.in_features
                lin0.weight.zero_()
                lin0.weight[:d, :d] = torch.eye(d)
                lin0.bias.fill_(10.0)  # keep ReLU in its linear range
                lin1.weight.zero_()
                lin1.weight[0, :d] = torch.as_tensor(weights[k])
                lin1.bias.fill_(bias[k] - 10.0 * float(np.sum(weights[k])))


def _cfg(**kw):
    base = dict(hidden=8, hidden_layers=1, normalize_obs=False, target_noise_std=0.0)
    base.update(kw)
    return CriticConfig(**base)


def test_td_target_matches_hand_computation_single_q():
    c = CentralCritic([2, 1], [1, 2], _cfg(twin_q=False, gamma=0.9))
    w = [np.array([1.0, 2.0, 3.0, 0.5, -1.0, 4.0])]
    _linear_q(c, w, [0.25])
    o2 = [torch.tensor([[1.0, 2.0], [0.0, -1.0]]), torch.tensor([[3.0], [1.0]])]
    a2 = [torch.tensor([[0.5], [-0.5]]), torch.tensor([[0.1, 0.2], [0.3, -0.4]])]
    r = torch.tensor([1.0, -2.0])
    disc = torch.tensor([0.9, 0.0])  # second transition terminated
    y = c.td_target(r, disc, o2, a2)
    x = np.array([[1, 2, 3, 0.5, 0.1, 0.2], [0, -1, 1, -0.5, 0.3, -0.4]])
    q_next = x @ w[0] + 0.25
    np.testing.assert_allclose(y.numpy(), [1 + 0.9 * q_next[0], -2.0], rtol=1e-6)


def test_td_target_twin_takes_the_minimum_and_smoothing_is_clipped():
    c = CentralCritic([1], [1], _cfg(twin_q=True))
    _linear_q(c, [np.array([1.0, 1.0]), np.array([1.0, -1.0])], [0.0, 0.0])
    o2, a2 = [torch.tensor([[2.0], [2.0]])], [torch.tensor([[0.5], [-0.5]])]
    y = c.td_target(torch.zeros(2), torch.ones(2), o2, a2)
    np.testing.assert_allclose(y.numpy(), [min(2.5, 1.5), min(1.5, 2.5)])
    c2 = CentralCritic([1], [3], _cfg(target_noise_std=5.0, target_noise_clip=0.2))
    a = torch.zeros(1000, 3)
    s = c2.smooth([a])[0]
    assert s.abs().max() <= 0.2 + 1e-6 and s.std() > 0.1
    assert c2.smooth([torch.ones(10, 3)])[0].max() <= 1.0


def test_update_minimises_the_td_loss_towards_a_fixed_target():
    c = CentralCritic([3], [2], _cfg(twin_q=True, critic_lr=1e-2, hidden=32, tau=1.0))
    g = torch.Generator().manual_seed(0)
    o, a = [torch.randn(64, 3, generator=g)], [torch.rand(64, 2, generator=g) * 2 - 1]
    r = (o[0].sum(1) + a[0][:, 0]).detach()
    zero = torch.zeros(64)
    losses = [c.update(o, a, r, zero, o, a)["critic_loss"] for _ in range(200)]
    assert losses[-1] < 0.05 * losses[0]
    assert c.updates == 200


def test_soft_update_and_policy_delay_and_schedule():
    c = CentralCritic([2], [1], _cfg(tau=0.1, policy_delay=3, critic_lr=1e-3,
                                     critic_lr_power=1.0, lr_decay_steps=4))
    before = [p.clone() for p in c.target_qs.parameters()]
    with torch.no_grad():
        for p in c.qs.parameters():
            p.add_(2.0)
    c.soft_update_target()
    for tp, p, b in zip(c.target_qs.parameters(), c.qs.parameters(), before, strict=True):
        torch.testing.assert_close(tp, 0.1 * p + 0.9 * b)
    o, a = [torch.randn(4, 2)], [torch.randn(4, 1)]
    flags, lrs = [], []
    for _ in range(6):
        due = c.next_update_has_actor_round()
        lrs.append(c.update(o, a, torch.zeros(4), torch.zeros(4), o, a)["critic_lr"])
        flags.append(c.wants_actor_update())
        assert due == flags[-1]
    assert flags == [False, False, True, False, False, True]
    assert lrs[0] == pytest.approx(1e-3) and lrs[4] == pytest.approx(1e-3 / 2)


def test_action_gradients_are_per_sample_dq_da():
    c = CentralCritic([1, 1], [2, 1], _cfg(twin_q=False))
    w = np.array([0.0, 0.0, 1.5, -2.0, 0.7])
    _linear_q(c, [w], [0.0])
    o = [torch.randn(5, 1), torch.randn(5, 1)]
    a = [torch.rand(5, 2) - 0.5, torch.rand(5, 1) - 0.5]
    grads, m = c.action_gradients(o, a, [torch.zeros(5, 2), torch.zeros(5, 1)])
    torch.testing.assert_close(grads[0], torch.tensor([[1.5, -2.0]]).expand(5, 2))
    torch.testing.assert_close(grads[1], torch.full((5, 1), 0.7))
    assert "policy_q_mean" in m


def test_summed_q_is_each_agents_own_term_and_its_gradient_reads_nothing_of_the_others():
    """form=sum: Q is the sum of one network per agent on that agent's own observation and action, so agent 0's
    dQ/da_0 is the same whatever agent 1 sees or does (and joint_and_sum adds the joint network on top)."""
    torch.manual_seed(0)
    obs_dims, action_dims = [3, 2], [2, 1]
    c = CentralCritic(obs_dims, action_dims, _cfg(twin_q=True, form="sum"))
    o = [torch.randn(6, 3), torch.randn(6, 2)]
    a = [torch.rand(6, 2) - 0.5, torch.rand(6, 1) - 0.5]
    for net in c.qs:
        by_hand = sum(term(torch.cat([oi, ai], 1)).squeeze(-1) for term, oi, ai in zip(net.terms, o, a, strict=True))
        torch.testing.assert_close(net(torch.cat(o + a, 1)), by_hand)
    policy = [torch.rand(6, 2) - 0.5, torch.rand(6, 1) - 0.5]
    grads, _ = c.action_gradients(o, a, policy)
    other_obs, other_action = [o[0], torch.randn(6, 2) * 5], [a[0], torch.rand(6, 1) - 0.5]
    moved, _ = c.action_gradients(other_obs, other_action, policy)
    torch.testing.assert_close(moved[0], grads[0])
    assert not torch.allclose(moved[1], grads[1])  # agent 1's own term does read its own observation

    both = CentralCritic(obs_dims, action_dims, _cfg(twin_q=False, form="joint_and_sum"))
    net, x = both.qs[0], torch.cat(o + a, 1)
    terms = sum(term(torch.cat([oi, ai], 1)).squeeze(-1) for term, oi, ai in zip(net.terms, o, a, strict=True))
    torch.testing.assert_close(net(x), terms + net.joint(x).squeeze(-1))
    joint_grads, _ = both.action_gradients(other_obs, other_action, policy)
    assert not torch.allclose(joint_grads[0], both.action_gradients(o, a, policy)[0][0])


def test_attention_q_reads_the_others_only_through_what_each_agent_attends_to():
    """form=attention: one value per agent, from its own embedding and its attention over the others'; agent 0's
    value moves with agent 1's observation, and a team of one (nothing to attend to) is its own embedding alone."""
    torch.manual_seed(0)
    obs_dims, action_dims = [3, 2, 4], [2, 1, 0]
    c = CentralCritic(obs_dims, action_dims, _cfg(twin_q=False, form="attention", hidden_layers=2,
                                                  per_agent_rewards=True))
    o = [torch.randn(6, d) for d in obs_dims]
    a = [torch.rand(6, d) - 0.5 for d in action_dims]
    (q,) = c.q_values(o, a)
    assert q.shape == (6, 3)
    torch.testing.assert_close(q, _attended(c.qs[0], o, a))
    moved = [o[0], torch.randn(6, 2) * 3, o[2]]
    assert not torch.allclose(c.q_values(moved, a)[0][:, 0], q[:, 0])

    team = CentralCritic(obs_dims, action_dims, _cfg(twin_q=False, form="attention", hidden_layers=2))
    torch.testing.assert_close(team.q_values(o, a)[0], _attended(team.qs[0], o, a).mean(1))
    alone = CentralCritic([3], [2], _cfg(twin_q=False, form="attention"))
    e0 = torch.relu(alone.qs[0].embed[0](torch.cat([o[0], a[0]], 1)))
    torch.testing.assert_close(alone.q_values(o[:1], a[:1])[0],
                               alone.qs[0].values[0](torch.cat([e0, torch.zeros_like(e0)], 1)).squeeze(-1))
    with pytest.raises(ValueError, match="one value per agent"):
        AttentionQNetwork(obs_dims, action_dims, 8, 1, heads=2)


def _attended(net, o, a):
    """(M, N): each agent's value of an attention network, by hand."""
    e = torch.stack([torch.relu(g(torch.cat([oi, ai], 1))) for g, oi, ai in zip(net.embed, o, a, strict=True)], 1)
    scores = (net.query(e) @ net.key(e).transpose(1, 2) * net.scale).masked_fill(~net.others, float("-inf"))
    context = torch.softmax(scores, -1) @ net.value(e)
    return torch.cat([f(torch.cat([e[:, i], context[:, i]], 1)) for i, f in enumerate(net.values)], 1)


def test_input_normalisation_only_on_masked_dimensions():
    c = CentralCritic([2, 1], [0, 0], CriticConfig(hidden=4, hidden_layers=1),
                      norm_mask=np.array([True, True, False]))
    c.observe([np.array([[10.0, 20.0], [30.0, 40.0]]), np.array([[5.0], [7.0]])])
    c.fold_observed()  # done before every use of the critic
    x = c.norm(torch.tensor([[20.0, 30.0, 6.0]]))
    torch.testing.assert_close(x, torch.tensor([[0.0, 0.0, 6.0]]), atol=1e-3, rtol=0)


@pytest.mark.parametrize("field,value", [("gamma", 1.0), ("tau", 2.0), ("n_step", 0),
                                         ("policy_delay", 0), ("batch_size", 0),
                                         ("critic_lr", -1.0), ("replay_capacity", 1), ("form", "mixed")])
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        CriticConfig(**{field: value})


def test_critic_state_round_trip():
    a = CentralCritic([2], [1], CriticConfig(hidden=8), seed=1)
    b = CentralCritic([2], [1], CriticConfig(hidden=8), seed=2)
    o, act = [torch.randn(8, 2)], [torch.rand(8, 1)]
    a.observe([o[0].numpy()])
    a.update(o, act, torch.ones(8), torch.ones(8) * 0.9, o, act)
    b.load_state_dict(a.state_dict())
    for qa, qb in zip(a.q_values(o, act) + a.q_values(o, act, target=True),
                      b.q_values(o, act) + b.q_values(o, act, target=True), strict=True):
        torch.testing.assert_close(qa, qb)
    torch.testing.assert_close(a.smooth(act)[0], b.smooth(act)[0])


def test_queued_observations_fold_bit_for_bit_as_one_update_each():
    """The critic queues what it observes and folds it before its next use (ingest speed); the statistics must
    be exactly those of one RunningNorm.update per observation, in order, batches included."""
    from common.nn import RunningNorm

    rng = np.random.default_rng(0)
    c = CentralCritic([2, 1], [0, 0], CriticConfig(hidden=4, hidden_layers=1))
    reference = RunningNorm(3)
    for k in range(300):  # past UNFOLDED_MAX: folds on its own too
        rows = 3 if k % 50 == 7 else 1
        obs = [rng.normal(5, 3, (rows, 2)).astype(np.float32), rng.normal(-2, 9, (rows, 1)).astype(np.float32)]
        c.observe(obs)
        reference.update(torch.from_numpy(np.concatenate(obs, 1)))
        if k == 150:
            restored = CentralCritic([2, 1], [0, 0], CriticConfig(hidden=4, hidden_layers=1))
            restored.load_state_dict(c.state_dict())  # a checkpoint folds what is queued: the same figures
            c = restored
    c.fold_observed()
    for name in ("mean", "var", "count"):
        assert torch.equal(getattr(c.norm, name), getattr(reference, name)), name


def test_layer_norm_puts_each_hidden_layer_of_both_q_networks_at_one_scale():
    critic = CentralCritic([5, 3], [2, 1], CriticConfig(hidden=16, layer_norm=True), seed=0)
    x = torch.randn(32, 11) * 50.0  # inputs far from unit scale
    for q in critic.qs:
        norms = [m for m in q.net if isinstance(m, torch.nn.LayerNorm)]
        assert len(norms) == critic.config.hidden_layers
        first = q.net[1](q.net[0](x))  # Linear then LayerNorm, before the ReLU
        torch.testing.assert_close(first.mean(1), torch.zeros(32), atol=1e-4, rtol=0)
        torch.testing.assert_close(first.std(1, unbiased=False), torch.ones(32), atol=1e-3, rtol=0)
    plain = CentralCritic([5, 3], [2, 1], CriticConfig(hidden=16), seed=0)
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in plain.qs.modules())

"""Messages that learn through their listeners (``CriticConfig.message_gradient = "listeners"``).

The speaker's message gradient is d/dm of discount * Q_1(o', mu(o')) with m in every listener's o'. Checked
against finite differences of that composition built by hand, slot by slot, so a message put in the wrong slot,
a listener not followed, or a discount left out fails."""

import numpy as np
import pytest
import torch

from agents import AgentConfig, AgentLearner, AgentSpec
from critic import CentralCritic, CriticConfig
from critic.replay import TransitionBatch
from critic.rounds import listener_message_gradients, local_round
from deploy.build.learn_config import LearnConfig
from protocol.layout import message_slots

torch.set_num_threads(1)

SPECS = [  # team order: a mover that speaks, a speaker that cannot move, a mover that hears both and is silent
    AgentSpec("uav1", vector_dim=5, image_shape=None, action_dim=2, received_dim=3, message_dim=3),
    AgentSpec("uav2", vector_dim=4, image_shape=None, action_dim=0, received_dim=3, message_dim=3),
    AgentSpec("ugv", vector_dim=3, image_shape=None, action_dim=1, received_dim=6, message_dim=0),
]


def test_message_slots_follow_the_received_order_peers_in_team_order():
    assert message_slots(SPECS) == [(1, 0, 5, 3), (0, 1, 4, 3), (0, 2, 3, 3), (1, 2, 6, 3)]
    bad = [SPECS[0], AgentSpec("uav2", vector_dim=4, image_shape=None, action_dim=0, received_dim=2, message_dim=3)]
    with pytest.raises(ValueError, match="received_dim 2"):
        message_slots(bad)


def _setup(m=16, seed=0, discount=None):
    acfg = AgentConfig(hidden=16, actor_lr=1e-2)
    copies = [AgentLearner(s, acfg, seed=seed + k, actor_only=True) for k, s in enumerate(SPECS)]
    critic = CentralCritic([s.obs_dim for s in SPECS], [s.ext_action_dim for s in SPECS],
                           CriticConfig(hidden=32, twin_q=True, message_gradient="listeners"), seed=seed)
    rng = np.random.default_rng(seed)
    obs = [rng.uniform(-1, 1, (m, s.obs_dim)).astype(np.float32) for s in SPECS]
    nxt = [rng.uniform(-1, 1, (m, s.obs_dim)).astype(np.float32) for s in SPECS]
    acts = [rng.uniform(-1, 1, (m, s.ext_action_dim)).astype(np.float32) for s in SPECS]
    disc = np.full(m, 0.95, np.float32) if discount is None else discount
    batch = TransitionBatch(obs, acts, rng.standard_normal(m).astype(np.float32), disc, nxt, np.arange(m))
    return copies, critic, batch


def _value_at_next_step(copies, critic, batch, speaker, messages):
    """discount * Q_1(o', mu(o')) per sample with ``messages`` written into the speaker's slots of every
    listener's o' (the composition written out, by index assignment)."""
    nxt = [torch.from_numpy(x.copy()) for x in batch.next_obs]
    for j, i, start, size in message_slots(SPECS):
        if j == speaker:
            nxt[i][:, start:start + size] = messages
    acts = [c.actor(o)[0] if c.actor is not None else torch.zeros(len(o), 0) for c, o in zip(copies, nxt, strict=True)]
    return torch.from_numpy(batch.discount) * critic.q_values(nxt, acts)[0]


@pytest.mark.parametrize("speaker", [0, 1])
def test_the_message_gradient_is_the_derivative_of_the_next_steps_value(speaker):
    copies, critic, batch = _setup()
    policy = [c.policy_actions(torch.from_numpy(o)) for c, o in zip(copies, batch.obs, strict=True)]
    grads = listener_message_gradients(critic, batch, copies, policy)
    assert sorted(grads) == [0, 1]  # the silent ugv has no message to learn
    k = SPECS[speaker].action_dim
    message = policy[speaker][:, k:].clone().requires_grad_(True)
    (reference,) = torch.autograd.grad(_value_at_next_step(copies, critic, batch, speaker, message).sum(), message)
    assert reference.abs().min() > 1e-4  # every sample's message moves the value: the check is not vacuous
    torch.testing.assert_close(grads[speaker], reference, rtol=1e-5, atol=1e-7)
    # and central differences agree where no ReLU kink lies within the step (most samples)
    eps = 1e-3
    numeric = torch.zeros_like(reference)
    with torch.no_grad():
        for d in range(reference.shape[1]):
            up, down = message.detach().clone(), message.detach().clone()
            up[:, d] += eps
            down[:, d] -= eps
            numeric[:, d] = (_value_at_next_step(copies, critic, batch, speaker, up)
                             - _value_at_next_step(copies, critic, batch, speaker, down)) / (2 * eps)
    close = torch.isclose(numeric, reference, rtol=2e-2, atol=2e-4)
    assert close.float().mean() > 0.9


def test_a_message_sent_at_an_episodes_end_learns_nothing():
    discount = np.full(16, 0.95, np.float32)
    discount[::2] = 0.0  # terminated: no next step heard it
    copies, critic, batch = _setup(discount=discount)
    policy = [c.policy_actions(torch.from_numpy(o)) for c, o in zip(copies, batch.obs, strict=True)]
    grads = listener_message_gradients(critic, batch, copies, policy)
    for g in grads.values():
        assert (g[::2] == 0).all() and (g[1::2] != 0).any()


def test_the_round_steps_the_speakers_message_down_the_listeners_gradient_and_its_actuator_down_the_critics():
    copies, critic, batch = _setup()
    critic.config.policy_delay = 1
    plain_copies, plain_critic, _ = _setup()
    plain_critic.config.message_gradient = "critic"
    plain_critic.config.policy_delay = 1
    metrics, _ = local_round(critic, batch, copies)
    local_round(plain_critic, batch, plain_copies)
    assert metrics["message_gradient_abs_mean/uav2"] > 0 and "message_gradient_abs_mean/ugv" not in metrics
    # the silent ugv's actor learns the same either way; the speakers' differ
    for a, b in zip(copies[2].actor.parameters(), plain_copies[2].actor.parameters(), strict=True):
        torch.testing.assert_close(a, b)
    speaker, plain_speaker = copies[1].actor.parameters(), plain_copies[1].actor.parameters()
    assert any(not torch.equal(a, b) for a, b in zip(speaker, plain_speaker, strict=True))


def test_the_listeners_gradient_is_refused_where_it_cannot_be_taken():
    with pytest.raises(ValueError, match="n_step = 1"):
        CriticConfig(message_gradient="listeners", n_step=3)
    with pytest.raises(ValueError, match="must be one of"):
        CriticConfig(message_gradient="speaker")
    with pytest.raises(ValueError, match="actors_learn_at = critic"):
        LearnConfig(critic={"message_gradient": "listeners"})
    LearnConfig(actors_learn_at="critic", critic={"message_gradient": "listeners"})
    # The messages' Q-gradients weighted to zero: the listeners' gradient would move nothing (as the default preset
    # has it; a summed-critic run on the vector k2_m2 gave the same numbers with either message gradient).
    with pytest.raises(ValueError, match="message_q_weight = 0"):
        LearnConfig(actors_learn_at="critic", agent={"message_q_weight": 0.0, "message_reconstruction": 10.0},
                    critic={"message_gradient": "listeners"})

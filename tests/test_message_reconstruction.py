"""AgentConfig.message_reconstruction: a speaker's message learns to be a linear code of what the speaker observes."""

import numpy as np
import pytest
import torch

from agents import AgentConfig, AgentLearner, AgentSpec

torch.set_num_threads(1)

# UAV 2 of the vector task: sees 4 numbers, cannot move, says 4, hears 4.
SPEAKER = AgentSpec("uav2", vector_dim=4, image_shape=None, action_dim=0, received_dim=4, message_dim=4,
                    feature_dim=0)
MOVER = AgentSpec("uav1", vector_dim=6, image_shape=None, action_dim=2, received_dim=4, message_dim=4,
                  feature_dim=0)


def _observations(spec: AgentSpec, rows: int = 256) -> torch.Tensor:
    g = torch.Generator().manual_seed(3)
    own = 5.0 + 3.0 * torch.randn(rows, spec.vector_dim, generator=g)  # far from the norm's start: it must be used
    heard = torch.rand(rows, spec.received_dim, generator=g) * 2 - 1
    return torch.cat([own, heard], 1)


def _explained_variance(messages: torch.Tensor, target: torch.Tensor) -> float:
    """1 - residual / total variance of the best affine reading of ``target`` from ``messages``."""
    x = torch.cat([messages, torch.ones(len(messages), 1)], 1).double()
    coef = torch.linalg.lstsq(x, target.double()).solution
    residual = ((x @ coef - target) ** 2).sum()
    return float(1 - residual / ((target - target.mean(0)) ** 2).sum())


def _trained_speaker(weight: float, steps: int = 1000) -> tuple[AgentLearner, torch.Tensor, list[dict]]:
    agent = AgentLearner(SPEAKER, AgentConfig(hidden=32, message_reconstruction=weight, actor_lr=1e-3), seed=0)
    obs = _observations(SPEAKER)
    agent.actor.norm.update(obs[:, : SPEAKER.vector_dim])
    no_push = torch.zeros(len(obs), SPEAKER.ext_action_dim)  # the critic says nothing yet: no listener acts on it
    metrics = [agent.policy_gradient_step(obs, no_push) for _ in range(steps)]
    return agent, obs, metrics


def test_the_message_becomes_a_code_of_the_speakers_own_observation():
    agent, obs, metrics = _trained_speaker(1.0)
    own = agent.actor.normalize(obs)[:, :4].detach()
    messages = agent.policy_actions(obs)
    assert _explained_variance(messages, own) > 0.9
    assert metrics[-1]["message_reconstruction_error"] < 0.1 * metrics[0]["message_reconstruction_error"]
    # Without it, and without a critic asking for anything, the message is what the random network makes of o.
    silent, obs, metrics = _trained_speaker(0.0)
    assert "message_reconstruction_error" not in metrics[0]
    assert _explained_variance(silent.policy_actions(obs), own) < 0.5


def test_the_code_leaves_the_received_messages_out_and_adds_nothing_to_the_wire():
    plain = AgentLearner(MOVER, AgentConfig(hidden=16), seed=5)
    coded = AgentLearner(MOVER, AgentConfig(hidden=16, message_reconstruction=1.0), seed=5)
    assert coded.message_decoder.out_features == MOVER.vector_dim  # its own observation, not what it heard
    np.testing.assert_array_equal(plain.actor_weights(), coded.actor_weights())  # same actor, same size sent


def test_the_message_decoder_is_checkpointed():
    agent, obs, _ = _trained_speaker(1.0, steps=20)
    fresh = AgentLearner(SPEAKER, AgentConfig(hidden=32, message_reconstruction=1.0, actor_lr=1e-3), seed=9)
    fresh.load_state_dict(agent.state_dict())
    for name, value in agent.message_decoder.state_dict().items():
        torch.testing.assert_close(fresh.message_decoder.state_dict()[name], value)
    no_push = torch.zeros(len(obs), SPEAKER.ext_action_dim)
    assert (fresh.policy_gradient_step(obs, no_push)["message_reconstruction_error"]
            == agent.policy_gradient_step(obs, no_push)["message_reconstruction_error"])
    without = AgentLearner(SPEAKER, AgentConfig(hidden=32), seed=0).state_dict()
    with pytest.raises(ValueError, match="no message decoder"):
        fresh.load_state_dict(without)


def test_a_negative_weight_is_refused_by_name():
    with pytest.raises(ValueError, match="message_reconstruction"):
        AgentConfig(message_reconstruction=-0.1)


def test_with_no_weight_on_the_critics_push_a_message_learns_only_its_code_and_the_actuators_still_learn():
    obs = _observations(MOVER)
    push = torch.ones(len(obs), MOVER.ext_action_dim)  # the critic asks for more of every entry
    heard_nothing = push.clone()
    heard_nothing[:, MOVER.action_dim:] = 0
    runs = {}
    for name, q_weight, dq_da in (("deaf", 0.0, push), ("as_if_zero", 1.0, heard_nothing), ("paper", 1.0, push)):
        agent = AgentLearner(MOVER, AgentConfig(hidden=16, message_reconstruction=1.0, message_q_weight=q_weight,
                                                actor_lr=1e-3), seed=5)
        metrics = [agent.policy_gradient_step(obs, dq_da) for _ in range(50)]
        runs[name] = (agent.policy_actions(obs), metrics[-1])
    deaf, as_if_zero, paper = (runs[n][0] for n in ("deaf", "as_if_zero", "paper"))
    torch.testing.assert_close(deaf, as_if_zero, rtol=0, atol=0)  # the push on the messages does nothing
    assert (paper[:, MOVER.action_dim:] - deaf[:, MOVER.action_dim:]).abs().mean() > 0.05  # where it did
    assert deaf[:, : MOVER.action_dim].mean() > 0.5  # the actuators go where the critic pushes them
    assert runs["deaf"][1]["dq_da_abs_mean"] == 1.0  # the critic's gradient as it came, not as scaled


def test_no_weight_on_the_critics_push_without_a_code_to_learn_is_refused():
    with pytest.raises(ValueError, match="message_q_weight"):
        AgentConfig(message_q_weight=0.0)
    with pytest.raises(ValueError, match="message_q_weight"):
        AgentConfig(message_q_weight=-1.0, message_reconstruction=1.0)

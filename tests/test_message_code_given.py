"""AgentConfig.message_code_given_listeners: the message code leaves out what the listener already knows."""

import pytest
import torch

from agents import AgentConfig, AgentLearner, AgentSpec
from deploy.build.learn_config import LearnConfig

torch.set_num_threads(1)

# The speaker sees (a, b): a, large, is what the listener sees of itself too (its own position); b, smaller, only
# the speaker sees (the person). One number to say it in.
SPEAKER = AgentSpec("uav2", vector_dim=2, image_shape=None, action_dim=0, received_dim=1, message_dim=1,
                    feature_dim=0)
LISTENER = AgentSpec("uav1", vector_dim=2, image_shape=None, action_dim=2, received_dim=1, message_dim=1,
                     feature_dim=0)
ROWS = 256


def _config(given: bool) -> AgentConfig:
    return AgentConfig(hidden=32, message_reconstruction=1.0, message_q_weight=0.0, actor_lr=1e-2,
                       message_code_given_listeners=given)


def _batch() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Speaker's and listener's observations of the same rows, and the target b."""
    g = torch.Generator().manual_seed(4)
    a, b, c = 2.0 * torch.randn(ROWS, generator=g), 0.5 * torch.randn(ROWS, generator=g), torch.randn(ROWS, generator=g)
    heard = torch.rand(ROWS, 1, generator=g) * 2 - 1
    speaker = torch.cat([a[:, None], b[:, None], heard], 1)
    listener = torch.cat([3.0 + a[:, None], c[:, None], heard], 1)  # its own a, in its own units
    return speaker, listener, b[:, None]


def _explained_variance(messages: torch.Tensor, target: torch.Tensor) -> float:
    """R^2 of the best affine reading of ``target`` from ``messages``."""
    x = torch.cat([messages, torch.ones(len(messages), 1)], 1).double()
    coef = torch.linalg.lstsq(x, target.double()).solution
    return float(1 - ((x @ coef - target) ** 2).sum() / ((target - target.mean(0)) ** 2).sum())


def _speaker(given: bool, steps: int) -> tuple[AgentLearner, float]:
    """A speaker trained on its code alone (no push from the critic); the R^2 of b from its message."""
    speaker_obs, listener_obs, target = _batch()
    listener = AgentLearner(LISTENER, _config(given), seed=1, actor_only=True, listener_obs_dims=[SPEAKER.own_obs_dim])
    listener.actor.norm.update(listener_obs[:, : LISTENER.vector_dim])  # its own statistics normalise what it knows
    # The speaker's statistics stay at their start (no scaling), so its target keeps a's larger variance.
    speaker = AgentLearner(SPEAKER, _config(given), seed=0, actor_only=True,
                           listener_obs_dims=[LISTENER.own_obs_dim])
    known = listener.own_observation(listener_obs) if given else None
    no_push = torch.zeros(ROWS, SPEAKER.ext_action_dim)
    for _ in range(steps):
        speaker.policy_gradient_step(speaker_obs, no_push, known)
    return speaker, _explained_variance(speaker.policy_actions(speaker_obs), target)


def test_given_the_listeners_observation_the_message_codes_what_only_the_speaker_sees():
    """With the decoder fitted jointly on (message, listener's a) instead (agents.message_code), the message stayed a
    mix of a and b: R^2 of b from it 0.002 after 1000 steps at actor_lr 1e-3 and 0.22 after 3000, where the staged
    fit has 0.99 after 3000 (and here, at 1e-2, after 600)."""
    plain, plain_r2 = _speaker(False, 600)
    given, given_r2 = _speaker(True, 600)
    assert plain.message_decoder.in_features == 1 and given.message_decoder.in_features == 1 + LISTENER.own_obs_dim
    assert plain_r2 < 0.3, plain_r2  # the one number goes to a, which the listener knows already
    assert given_r2 > 0.9, given_r2  # with a explained by the listener's own observation: to b


def test_off_changes_nothing_and_a_checkpoint_loads_only_with_the_option_it_was_made_with():
    off = AgentLearner(SPEAKER, _config(False), seed=0, actor_only=True, listener_obs_dims=[LISTENER.own_obs_dim])
    before = AgentLearner(SPEAKER, _config(False), seed=0)  # as built before the option existed
    assert off.state_dict().keys() == before.state_dict().keys()
    for name, value in before.message_decoder.state_dict().items():
        torch.testing.assert_close(off.message_decoder.state_dict()[name], value, rtol=0, atol=0)
    on = AgentLearner(SPEAKER, _config(True), seed=0, actor_only=True, listener_obs_dims=[LISTENER.own_obs_dim])
    AgentLearner(SPEAKER, _config(True), seed=3, listener_obs_dims=[LISTENER.own_obs_dim]).load_state_dict(
        on.state_dict())
    with pytest.raises(ValueError, match="made with AgentConfig.message_code_given_listeners"):
        off.load_state_dict(on.state_dict())
    with pytest.raises(ValueError, match="made without AgentConfig.message_code_given_listeners"):
        on.load_state_dict(before.state_dict())
    off.load_state_dict(before.state_dict())  # an old checkpoint loads without it


def test_the_step_needs_the_listeners_observations_and_a_learner_that_knows_them():
    speaker_obs, listener_obs, _ = _batch()
    no_push = torch.zeros(ROWS, SPEAKER.ext_action_dim)
    on = AgentLearner(SPEAKER, _config(True), seed=0, actor_only=True, listener_obs_dims=[LISTENER.own_obs_dim])
    assert on.message_code_given
    with pytest.raises(ValueError, match="message_code_given_listeners"):
        on.policy_gradient_step(speaker_obs, no_push)
    with pytest.raises(ValueError, match="message_code_given_listeners"):
        on.policy_gradient_step(speaker_obs, no_push, listener_obs[:, :1])
    unknowing = AgentLearner(SPEAKER, _config(True), seed=0)  # an agent node's learner: it does not know the team
    assert unknowing.message_decoder is None and not unknowing.message_code_given
    with pytest.raises(ValueError, match="listener_obs_dims"):
        unknowing.policy_gradient_step(speaker_obs, no_push)


def test_the_option_is_refused_where_no_listener_observations_reach_the_actor_step():
    with pytest.raises(ValueError, match="message_code_given_listeners.*message_reconstruction"):
        AgentConfig(message_code_given_listeners=True)
    with pytest.raises(ValueError, match="agent.message_code_given_listeners.*actors_learn_at"):
        LearnConfig(actors_learn_at="agents", agent=_config(True))
    LearnConfig(actors_learn_at="critic", agent=_config(True))

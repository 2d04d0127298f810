"""A listener with memory (``AgentConfig.message_hold``) succeeds where the speaker talks only every few steps, and
the same feed-forward listener without it cannot (issue 29).

The task, small enough to learn in seconds: a speaker sees a target x in [-1, 1] and says it; the listener starts at
0 on a line, moves at most ``SPEED`` a step, and succeeds if it ends within ``RADIUS`` of x after ``STEPS`` steps.
The speaker's message reaches the listener only every ``EVERY`` steps (the channel's link loses the others), through
the trainers' own channel (``deploy.build.team.TeamChannel``, ``agents.messages.Hearing``) with message ages on in
both cases. The listener's policy, a small MLP on its observation (its position, then what it hears), is learned by
imitating the straight-to-x controller. Holding, the listener knows x from the first message on and has time to get
there; without, it knows x only at the steps the message arrives, and zeros in between say nothing of where to go.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from deploy.build.team import TeamChannel
from protocol.layout import AgentLayout

torch.set_num_threads(1)

EVERY, STEPS, SPEED, RADIUS, AGES = 4, 12, 0.15, 0.1, 4
"""The speaker is heard at steps 4 and 8; from step 4 there are 8 moves of 0.15, enough to reach any x."""
NAMES = ["speaker", "listener"]
LAYOUTS = [AgentLayout(name, vector_dim=1, image_shape=None, action_dim=1, received_dim=2, message_dim=2,
                       feature_dim=0, age_dim=1) for name in NAMES]


class EveryFewSteps:
    """A link that delivers only every ``EVERY``-th step's messages (``agents.link.EpisodeLink``'s interface)."""

    def delivered(self, listener: str, step: int, heard: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        return dict(heard) if step % EVERY == 0 else {}


def heard_tails(x: float, hold: bool) -> list[np.ndarray]:
    """What the listener hears at each step of an episode whose target is ``x`` (messages, then the age)."""
    channel = TeamChannel(NAMES, LAYOUTS, [AGES, AGES], EveryFewSteps(), [hold, hold])  # type: ignore[arg-type]
    said = np.array([0.9 * x, -0.9 * x], np.float32)
    tails = [channel.start()[1]]
    for _ in range(STEPS - 1):
        tails.append(channel.hear([said, np.zeros(2, np.float32)])[1])
    return tails


def expert(x: np.ndarray, position: np.ndarray) -> np.ndarray:
    return np.clip((x - position) / SPEED, -1.0, 1.0)


def learned_listener(hold: bool, episodes: int = 400, seed: int = 0) -> torch.nn.Module:
    """The listener's policy imitating the expert on its observations, from positions spread over the line (so the
    positions it meets when acting are covered)."""
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    obs, targets = [], []
    for x in rng.uniform(-1, 1, episodes):
        positions = rng.uniform(-1.3, 1.3, STEPS)
        for p, tail in zip(positions, heard_tails(float(x), hold), strict=True):
            obs.append(np.concatenate([[p], tail]))
            targets.append(expert(np.float64(x), p))
    inputs = torch.tensor(np.array(obs), dtype=torch.float32)
    wanted = torch.tensor(np.array(targets), dtype=torch.float32)[:, None]
    net = torch.nn.Sequential(torch.nn.Linear(inputs.shape[1], 64), torch.nn.ReLU(), torch.nn.Linear(64, 64),
                              torch.nn.ReLU(), torch.nn.Linear(64, 1), torch.nn.Tanh())
    optimiser = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(1500):
        rows = torch.from_numpy(rng.integers(0, len(inputs), 256))
        loss = torch.nn.functional.mse_loss(net(inputs[rows]), wanted[rows])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return net


def success_rate(net: torch.nn.Module, hold: bool, episodes: int = 200, seed: int = 99) -> float:
    """Closed-loop episodes on fresh targets: the share that end within ``RADIUS`` of x."""
    successes = 0
    for x in np.random.default_rng(seed).uniform(-1, 1, episodes):
        position = 0.0
        for tail in heard_tails(float(x), hold):
            with torch.no_grad():
                action = float(net(torch.tensor(np.concatenate([[position], tail]), dtype=torch.float32)))
            position += SPEED * action
        successes += abs(position - x) < RADIUS
    return successes / episodes


def test_a_listener_that_holds_the_last_message_reaches_a_target_it_hears_of_only_every_few_steps() -> None:
    holding, forgetting = (success_rate(learned_listener(hold), hold) for hold in (True, False))
    assert holding >= 0.9, holding
    assert forgetting <= 0.35, forgetting  # about the targets near 0, where staying put is enough

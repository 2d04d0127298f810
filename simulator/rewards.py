"""Episode outcome, the team reward and each agent's own (pure functions).

Paper (Sec. III): success within 3 m of the person (+100); failure when more
than 30 m away or touching any object (-100); +1 for each step that brings
UAV 1 closer; -0.05 per step. The +1 costs nothing for stepping away, so
flying back and forth earns +1 every other step (measured: an oscillating
policy that never approaches earned 135 per episode vs 149 for a perfect one).
reward="shaped" replaces it by k * (previous distance - current distance): the
undiscounted sum over any path telescopes to k * (start - end distance), so a
round trip earns nothing and the reward cannot be farmed. It is *not* a
potential-based shaping in the discounted sense, so it does not leave the
optimal discounted policy exactly unchanged (it favours being close early a
little less than the discounted potential below does).
reward="potential" is Ng et al.'s potential-based shaping: gamma * Phi(s') -
Phi(s) with Phi(s) = -k * distance and Phi = 0 at terminal states, gamma =
``shaping_discount`` (set it to the learner's discount). For any policy its
discounted sum over an episode that terminates is -Phi(s_0), a constant, so the
optimal policy is that of the unshaped reward (success, failure and time
penalty alone). All terms of a step are summed, the terminal one included.
"""

from __future__ import annotations

from dataclasses import dataclass

from simulator.config import SimConfig

SUCCESS = "success"
TOO_FAR = "too_far"
COLLISION = "collision"
TIME_LIMIT = "time_limit"
# "Closer" for the paper's +1 means by more than this (numerical hygiene: a
# hovering UAV must not earn it from round-off).
CLOSER_EPS_M = 1e-3


@dataclass(frozen=True)
class Outcome:
    terminated: bool
    truncated: bool
    success: bool
    reason: str | None  # SUCCESS, TOO_FAR, COLLISION, TIME_LIMIT or None


def judge(config: SimConfig, distance_m: float, collision: str | None, step: int) -> Outcome:
    """Outcome after decision `step` (1-based) at `distance_m`, having touched `collision`.

    Touching an obstacle fails even inside the success radius (unsafe); touching
    the person is not a collision (it can only happen inside the success radius).
    """
    if collision is not None and collision != "person":
        return Outcome(True, False, False, COLLISION)
    if distance_m <= config.success_radius_m:
        return Outcome(True, False, True, SUCCESS)
    if distance_m > config.failure_radius_m:
        return Outcome(True, False, False, TOO_FAR)
    if step >= config.max_episode_steps:
        return Outcome(False, True, False, TIME_LIMIT)
    return Outcome(False, False, False, None)


def team_reward(config: SimConfig, previous_distance_m: float, distance_m: float,
                outcome: Outcome) -> float:
    """Reward of one decision step, shared by every agent; the two distances are the ones whose approach it pays
    (``SimConfig.progress_distance``: the seekers' mean, or the closest seeker's)."""
    return _reward(config, previous_distance_m, distance_m, outcome, charged=True)


def agent_rewards(config: SimConfig, previous_m: list[float], distances_m: list[float], outcome: Outcome,
                  touching: set[int], team: float, observers: int) -> list[float]:
    """Each agent's own reward of one step (``SimConfig.reward_split = "own"``), in team order: seeker i's from the
    approach of its own distance (``previous_m[i]`` to ``distances_m[i]``), charged the failure of a collision only
    when it is among the seekers ``touching`` something; then ``team`` for each of the ``observers``. With one
    seeker its reward is ``team_reward``'s, bit for bit."""
    crashed = outcome.reason == COLLISION
    seekers = [_reward(config, before, now, outcome, charged=not crashed or i in touching)
               for i, (before, now) in enumerate(zip(previous_m, distances_m, strict=True))]
    return seekers + [team] * observers


def _reward(config: SimConfig, previous_distance_m: float, distance_m: float, outcome: Outcome,
            charged: bool) -> float:
    """The step reward for the approach from one distance to the other; the failure reward only if ``charged``."""
    reward = -config.time_penalty
    if config.reward == "paper":
        if distance_m < previous_distance_m - CLOSER_EPS_M:
            reward += config.closer_reward
    elif config.reward == "potential":
        reward += potential_shaping(config, previous_distance_m, distance_m, outcome.terminated)
    else:
        reward += config.shaped_reward_per_m * (previous_distance_m - distance_m)
    if outcome.success:
        reward += config.success_reward
    elif outcome.terminated and charged:
        reward += config.failure_reward
    return float(reward)


def potential(config: SimConfig, distance_m: float) -> float:
    """Phi(s) = -k * distance of a non-terminal state (k = shaped_reward_per_m)."""
    return -config.shaped_reward_per_m * distance_m


def potential_shaping(config: SimConfig, previous_distance_m: float, distance_m: float,
                      terminated: bool) -> float:
    """gamma * Phi(s') - Phi(s), with Phi(s') = 0 when s' is terminal (a truncation is not)."""
    after = 0.0 if terminated else potential(config, distance_m)
    return config.shaping_discount * after - potential(config, previous_distance_m)

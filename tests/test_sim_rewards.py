"""Every reward and termination case of the urban search task, through the real env."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from simulator import SimConfig, parallel_env  # noqa: E402
from simulator.rewards import Outcome, judge, team_reward  # noqa: E402

FORWARD = np.array([1.0, 0.0], np.float32)
HOVER = np.array([0.0, 0.0], np.float32)


def _env(**kwargs):
    return parallel_env(observation="ground_truth", **kwargs)


def _run(env, action, max_steps=400):
    """Step with a fixed action until the episode ends; return per-step rewards and last infos."""
    rewards, terms, truncs, info = [], None, None, None
    for _ in range(max_steps):
        if not env.agents:
            break
        _, r, terms, truncs, infos = env.step({"uav1": action})
        assert r["uav1"] == r["uav2"]  # team reward
        rewards.append(r["uav1"])
        info = infos["uav1"]
        assert infos["uav1"] == infos["uav2"]
    return rewards, terms, truncs, info


@pytest.mark.parametrize("reward", ["shaped", "paper"])
def test_success_within_three_metres(reward):
    env = _env(reward=reward)
    env.reset(seed=0, options={"uav_xy": (-8.0, 0.0), "uav_yaw": 0.0, "person_xy": (0.0, 0.0)})
    rewards, terms, truncs, info = _run(env, FORWARD)
    assert info["success"] and info["reason"] == "success" and info["collision"] is None
    assert info["distance"] <= 3.0
    assert terms == {"uav1": True, "uav2": True} and not any(truncs.values())
    assert rewards[-1] > 100 - 0.05  # +100, closer, minus the time penalty
    assert env.agents == []


@pytest.mark.parametrize("reward", ["shaped", "paper"])
def test_too_far_fails(reward):
    env = _env(reward=reward)
    # Start 29 m from the person, flying away along the clear centre of the x road.
    env.reset(seed=0, options={"uav_xy": (17.0, 0.0), "uav_yaw": 0.0, "person_xy": (-12.0, 0.0)})
    rewards, terms, _, info = _run(env, FORWARD)
    assert info["reason"] == "too_far" and not info["success"] and info["collision"] is None
    assert info["distance"] > 30.0 and terms["uav1"]
    assert -100.0 - 0.05 - 3.0 < rewards[-1] <= -100.0 - 0.05


def _approach(env, kind):
    """A start 1.2 m in front of an obstacle of `kind`, facing it, with a clear run-up."""
    footprints = env.world.scene.footprints
    for fp in sorted((f for f in footprints if f.kind == kind),
                     key=lambda f: np.hypot(f.cx, f.cy)):
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            # Face of the footprint on the side opposite to (dx, dy), then back off.
            face = np.array([fp.cx - dx * fp.hx, fp.cy - dy * fp.hy])
            start = face - 1.2 * np.array([dx, dy])
            others = [f for f in footprints if f is not fp]
            if all(f.distance_to(*start) > 0.8 for f in others) and fp.distance_to(*start) > 0.9:
                return start, float(np.arctan2(dy, dx))
    raise AssertionError(f"no clear approach to a {kind}")


@pytest.mark.parametrize("kind", ["building", "car", "sign", "pole"])
def test_collision_with_each_obstacle_kind_fails(kind):
    env = _env()
    env.reset(seed=0)
    start, yaw = _approach(env, kind)
    person = start + 10.0 * np.array([-np.cos(yaw), -np.sin(yaw)])  # behind it, out of reach
    env.reset(seed=0, options={"uav_xy": start, "uav_yaw": yaw, "person_xy": person})
    rewards, terms, _, info = _run(env, FORWARD, max_steps=30)
    assert info["collision"] == kind and info["reason"] == "collision"
    assert not info["success"] and terms["uav1"]
    assert rewards[-1] < -100.0 + 3.0


def test_collision_with_the_ground_fails():
    env = _env(uav1_altitude_m=0.03)  # the hull (6 cm high its half) sits in the ground
    env.reset(seed=0, options={"uav_xy": (0.0, 0.0), "person_xy": (10.0, 0.0)})
    _, terms, _, info = _run(env, HOVER, max_steps=3)
    assert info["collision"] == "ground" and info["reason"] == "collision" and terms["uav1"]


def test_time_penalty_per_step():
    for reward in ("shaped", "paper"):
        env = _env(reward=reward)
        env.reset(seed=0, options={"uav_xy": (0.0, 0.0), "person_xy": (10.0, 0.0)})
        _, r, *_ = env.step({"uav1": HOVER})
        assert r["uav1"] == pytest.approx(-0.05, abs=1e-9)


def test_paper_reward_plus_one_for_each_closer_step():
    env = _env(reward="paper")
    env.reset(seed=0, options={"uav_xy": (-12.0, 0.0), "uav_yaw": 0.0, "person_xy": (10.0, 0.0)})
    for _ in range(5):
        _, r, *_ = env.step({"uav1": FORWARD})
        assert r["uav1"] == pytest.approx(1.0 - 0.05)
    _, r, *_ = env.step({"uav1": HOVER})  # still drifting closer while braking
    env.step({"uav1": -FORWARD})
    for _ in range(3):
        _, r, *_ = env.step({"uav1": -FORWARD})  # moving away: only the time penalty
        assert r["uav1"] == pytest.approx(-0.05)


def test_shaped_reward_is_the_decrease_in_distance():
    env = _env(reward="shaped")
    _, infos = env.reset(seed=0, options={"uav_xy": (-12.0, 0.0), "uav_yaw": 0.0,
                                          "person_xy": (10.0, 0.0)})
    d0 = infos["uav1"]["distance"]
    total, steps = 0.0, 0
    for action in [FORWARD] * 10 + [-FORWARD] * 10:
        _, r, _, _, infos = env.step({"uav1": action})
        total += r["uav1"]
        steps += 1
    d = infos["uav1"]["distance"]
    assert total == pytest.approx(3.0 * (d0 - d) - 0.05 * steps, abs=1e-6)


def test_back_and_forth_farms_the_paper_reward_but_not_the_shaped_one():
    returns = {}
    for reward in ("paper", "shaped"):
        env = _env(reward=reward)
        env.reset(seed=0, options={"uav_xy": (-12.0, 0.0), "uav_yaw": 0.0,
                                   "person_xy": (10.0, 0.0)})
        actions = [FORWARD if (k // 2) % 2 == 0 else -FORWARD for k in range(100)]
        returns[reward] = sum(env.step({"uav1": a})[1]["uav1"] for a in actions)
    assert returns["paper"] > 20  # farmed without getting anywhere
    assert abs(returns["shaped"] + 0.05 * 100) < 3.0  # only the time penalty, up to drift


def test_truncation_at_the_time_limit():
    env = _env(max_episode_steps=5)
    env.reset(seed=0, options={"uav_xy": (0.0, 0.0), "person_xy": (10.0, 0.0)})
    rewards, terms, truncs, info = _run(env, HOVER)
    assert len(rewards) == 5
    assert truncs == {"uav1": True, "uav2": True} and not any(terms.values())
    assert info["reason"] == "time_limit" and not info["success"]
    assert env.agents == []


def test_judge_precedence_and_person_contact():
    cfg = SimConfig()
    # An obstacle touched inside the success radius is still a failure (unsafe).
    assert judge(cfg, 2.0, "car", 1).reason == "collision"
    # Touching the person is not a collision; it can only happen inside 3 m.
    assert judge(cfg, 0.5, "person", 1) == Outcome(True, False, True, "success")
    assert judge(cfg, 10.0, None, cfg.max_episode_steps).truncated
    assert team_reward(cfg, 5.0, 5.0, Outcome(False, False, False, None)) == -0.05


def test_touching_the_person_is_reported_as_person():
    from simulator.world import World

    world = World(SimConfig(uav1_altitude_m=1.0))  # low enough to meet the 1.8 m person
    world.reset(np.array([-1.0, 0.0]), 0.0, np.array([0.0, 0.0]), 0.0)
    kinds = {world.step(2.0, 0.0) for _ in range(5)}
    assert "person" in kinds


_ACTIONS = st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1)), min_size=1, max_size=40)


@settings(max_examples=25, deadline=None)
@given(actions=_ACTIONS, seed=st.integers(0, 10_000))
def test_shaped_return_telescopes_for_any_action_sequence(actions, seed):
    env = _env(reward="shaped")
    _, infos = env.reset(seed=seed)
    d0, total, steps, info = infos["uav1"]["distance"], 0.0, 0, infos["uav1"]
    for forward, yaw in actions:
        if not env.agents:
            break
        _, r, _, _, infos = env.step({"uav1": np.array([forward, yaw], np.float32)})
        total += r["uav1"]
        steps += 1
        info = infos["uav1"]
    terminal = {"success": 100.0, "too_far": -100.0, "collision": -100.0}.get(info["reason"], 0.0)
    expected = 3.0 * (d0 - info["distance"]) - 0.05 * steps + terminal
    assert total == pytest.approx(expected, abs=1e-6)


@settings(max_examples=25, deadline=None)
@given(actions=_ACTIONS, seed=st.integers(0, 10_000), gamma=st.sampled_from([0.9, 0.95, 0.99]))
def test_potential_shaping_discounted_sum_is_minus_the_start_potential(actions, seed, gamma):
    """Policy invariance: sum_t gamma^t F_t = gamma^T Phi(s_T) - Phi(s_0), Phi(terminal) = 0."""
    env = _env(reward="potential", shaping_discount=gamma)
    _, infos = env.reset(seed=seed)
    d0, shaped, steps, info = infos["uav1"]["distance"], 0.0, 0, infos["uav1"]
    for forward, yaw in actions:
        if not env.agents:
            break
        _, r, term, _, infos = env.step({"uav1": np.array([forward, yaw], np.float32)})
        info = infos["uav1"]
        terminal = {"success": 100.0, "too_far": -100.0, "collision": -100.0}.get(info["reason"], 0.0)
        shaped += gamma**steps * (r["uav1"] + 0.05 - terminal)   # the shaping term alone
        steps += 1
    end = 0.0 if info["reason"] in ("success", "too_far", "collision") else -3.0 * info["distance"]
    assert shaped == pytest.approx(gamma**steps * end + 3.0 * d0, abs=1e-6)


def test_potential_shaping_is_zero_after_a_terminal_state_and_discounted_before():
    cfg = SimConfig(reward="potential", shaping_discount=0.9)
    going_on = Outcome(False, False, False, None)
    assert team_reward(cfg, 5.0, 4.0, going_on) == pytest.approx(-0.05 + 0.9 * -12.0 + 15.0)
    success = Outcome(True, False, True, "success")
    assert team_reward(cfg, 3.5, 2.9, success) == pytest.approx(-0.05 + 100.0 + 3.0 * 3.5)
    with pytest.raises(ValueError, match="shaping_discount"):
        SimConfig(shaping_discount=1.5)

"""PettingZoo API, spaces, image shapes, seeding and observation content of the urban search env."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from pettingzoo.test import parallel_api_test  # noqa: E402

from simulator import SimConfig, parallel_env  # noqa: E402


@pytest.mark.parametrize("observation", ["camera", "ground_truth"])
def test_parallel_api(observation):
    env = parallel_env(observation=observation)
    parallel_api_test(env, num_cycles=100)
    env.close()


def test_agents_and_action_spaces():
    env = parallel_env(observation="ground_truth")
    assert env.possible_agents == ["uav1", "uav2"]
    a1, a2 = env.action_space("uav1"), env.action_space("uav2")
    assert a1.shape == (2,) and a1.dtype == np.float32
    assert np.all(a1.low == -1) and np.all(a1.high == 1)
    assert a2.shape == (0,) and a2.dtype == np.float32
    # The same space object every call (PettingZoo requirement).
    assert env.observation_space("uav1") is env.observation_space("uav1")


@pytest.mark.parametrize("preset,front,top", [
    ("default", (48, 96), (96, 96)),
    ("paper", (100, 200), (200, 200)),
])
def test_camera_observation_shapes_and_dtypes(preset, front, top):
    env = parallel_env(preset=preset)
    obs, _ = env.reset(seed=1)
    for _ in range(2):
        obs, *_ = env.step({"uav1": np.array([0.5, 0.2], np.float32),
                            "uav2": np.zeros(0, np.float32)})
    assert obs["uav1"]["image"].shape == (3, *front)
    assert obs["uav1"]["image"].dtype == np.uint8
    assert obs["uav1"]["state"].shape == (36,) and obs["uav1"]["state"].dtype == np.float32
    assert obs["uav2"]["image"].shape == (3, *top) and obs["uav2"]["image"].dtype == np.uint8
    for agent in env.possible_agents:
        assert env.observation_space(agent).contains(obs[agent])
    # Rendered, not blank: images have structure.
    assert obs["uav1"]["image"].std() > 5 and obs["uav2"]["image"].std() > 5
    env.close()


def test_explicit_image_size_overrides_preset():
    cfg = SimConfig(preset="paper", top_height=64, top_width=64)
    assert (cfg.front_height, cfg.front_width, cfg.top_height) == (100, 200, 64)


def _rollout(env, seed, steps=8):
    obs, _ = env.reset(seed=seed)
    frames = [obs]
    rng = np.random.default_rng(123)
    for _ in range(steps):
        if not env.agents:
            break
        action = rng.uniform(-1, 1, size=2).astype(np.float32)
        obs, *_ = env.step({"uav1": action, "uav2": np.zeros(0, np.float32)})
        frames.append(obs)
    return frames


def _flatten(obs):
    out = []
    for agent in sorted(obs):
        value = obs[agent]
        parts = value.values() if isinstance(value, dict) else [value]
        out.extend(np.asarray(p).tobytes() for p in parts)
    return out


def test_seeding_reproduces_observations_bit_for_bit():
    a, b = parallel_env(), parallel_env()
    run_a, run_b = _rollout(a, seed=7), _rollout(b, seed=7)
    assert len(run_a) == len(run_b)
    for oa, ob in zip(run_a, run_b, strict=True):
        assert _flatten(oa) == _flatten(ob)
    # Re-seeding the same env reproduces too, and another seed differs.
    assert _flatten(_rollout(a, seed=7)[-1]) == _flatten(run_a[-1])
    assert _flatten(_rollout(a, seed=8)[0]) != _flatten(run_a[0])
    a.close()
    b.close()


def test_ground_truth_mode_renders_nothing_and_reports_positions():
    env = parallel_env(observation="ground_truth")
    obs, infos = env.reset(seed=3)
    assert not env.has_cameras  # no GL context, no render
    assert env.observation_space("uav1").shape == (36,)
    assert env.observation_space("uav2").shape == (4,)
    person, uav = env.world.person_xy, env.world.uav_xy()
    np.testing.assert_allclose(obs["uav2"], [*person, *uav], rtol=1e-6)
    assert obs["uav1"].dtype == np.float32 and obs["uav2"].dtype == np.float32
    assert infos["uav1"]["distance"] == pytest.approx(np.hypot(*(person - uav)))
    obs, *_ = env.step({"uav1": np.array([1.0, 0.0], np.float32)})
    assert not env.has_cameras


def test_state_stack_is_oldest_first():
    env = parallel_env(observation="ground_truth")
    obs, _ = env.reset(seed=0)
    s0 = obs["uav1"][-12:].copy()
    np.testing.assert_array_equal(obs["uav1"].reshape(3, 12), np.stack([s0] * 3))
    obs1, *_ = env.step({"uav1": np.array([1.0, 0.0], np.float32)})
    obs2, *_ = env.step({"uav1": np.array([1.0, 0.0], np.float32)})
    stack = obs2["uav1"].reshape(3, 12)
    np.testing.assert_array_equal(stack[0], s0)
    np.testing.assert_array_equal(stack[1], obs1["uav1"][-12:])
    np.testing.assert_array_equal(stack[2], env.world.uav_state().vector())


def test_frame_stack_shifts():
    env = parallel_env()
    env.reset(seed=0)
    obs1, *_ = env.step({"uav1": np.array([1.0, 0.5], np.float32)})
    obs2, *_ = env.step({"uav1": np.array([1.0, 0.5], np.float32)})
    np.testing.assert_array_equal(obs2["uav1"]["image"][:2], obs1["uav1"]["image"][1:])
    assert not np.array_equal(obs2["uav1"]["image"][2], obs2["uav1"]["image"][1])
    env.close()


def test_state_and_render():
    env = parallel_env(observation="ground_truth", render_mode="rgb_array")
    env.reset(seed=0)
    state = env.state()
    assert state.dtype == np.float32 and env.state_space.contains(state)
    np.testing.assert_array_equal(state[:12], env.world.uav_state().vector())
    frame = env.render()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8 and frame.std() > 5
    env.close()


def test_bad_actions_fall_back_to_hover():
    env = parallel_env(observation="ground_truth")
    env.reset(seed=0, options={"uav_xy": (0.0, 0.0), "uav_yaw": 0.0, "person_xy": (10.0, 0.0)})
    for bad in (None, np.array([np.nan, 1.0]), np.zeros(3)):
        actions = {} if bad is None else {"uav1": bad}
        obs, rewards, *_ = env.step(actions)
        assert np.abs(env.world.uav_state().velocity).max() < 1e-9


def test_start_positions_on_the_roads_and_clear():
    cfg = SimConfig(observation="ground_truth")
    env = parallel_env(cfg)
    half = cfg.road_half_width_m
    for seed in range(30):
        _, infos = env.reset(seed=seed)
        for xy, clearance in ((env.world.uav_xy(), cfg.spawn_clearance_m),
                              (env.world.person_xy, 0.5)):
            x, y = abs(xy[0]), abs(xy[1])
            assert (x <= half and y <= cfg.spawn_arm_length_m) or (
                y <= half and x <= cfg.spawn_arm_length_m)
            assert all(fp.distance_to(*xy) >= clearance for fp in env.world.scene.footprints)
        assert cfg.min_start_distance_m <= infos["uav1"]["distance"] < cfg.failure_radius_m


@pytest.mark.parametrize("field,value", [
    ("preset", "huge"), ("reward", "sparse"), ("observation", "lidar"),
    ("front_height", 4), ("top_width", 5000), ("max_episode_steps", 0),
    ("max_speed_mps", -1.0), ("failure_radius_m", 10.0), ("render_mode", "human"),
    ("person_rgb", (2.0, 0.0, 0.0)), ("n_cars", -1),
])
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        SimConfig(**{field: value})


def test_layout_seed_varies_the_city():
    a = SimConfig(layout_seed=0)
    b = SimConfig(layout_seed=1)
    from simulator.scene import build_scene

    assert build_scene(a).xml != build_scene(b).xml
    assert build_scene(a).xml == build_scene(SimConfig(layout_seed=0)).xml


def test_observations_are_not_overwritten_by_later_steps():
    env = parallel_env()
    obs0, _ = env.reset(seed=2)
    kept = {a: {k: v.copy() for k, v in o.items()} for a, o in obs0.items()}
    for _ in range(3):
        env.step({"uav1": np.array([1.0, 1.0], np.float32)})
    for agent, parts in kept.items():
        for key, value in parts.items():
            np.testing.assert_array_equal(obs0[agent][key], value)
    env.close()

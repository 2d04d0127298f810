"""Teams of any size in the urban search env: K seekers and M observers (``SimConfig.seekers``, ``observers``)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from older_files import written_before_the_later_task_fields  # noqa: E402
from pettingzoo.test import parallel_api_test  # noqa: E402

from simulator.config import MAX_OBSERVERS, MAX_SEEKERS, SimConfig  # noqa: E402
from simulator.env import UrbanSearchEnv  # noqa: E402

HOVER = np.zeros(2, np.float32)


@pytest.mark.parametrize("field,value", [("seekers", 0), ("seekers", MAX_SEEKERS + 1), ("observers", -1),
                                         ("observers", MAX_OBSERVERS + 1), ("seekers", True), ("observers", 1.5)])
def test_a_bad_team_is_refused_by_name(field, value):
    with pytest.raises(ValueError, match=f"SimConfig.{field}="):
        SimConfig(**{field: value})


def test_names_follow_from_k_and_m():
    assert SimConfig().agent_names == ("uav1", "uav2")
    team = SimConfig(seekers=2, observers=2)
    assert team.agent_names == ("uav1", "uav2", "uav3", "uav4")
    assert (team.seeker_names, team.observer_names) == (("uav1", "uav2"), ("uav3", "uav4"))
    assert SimConfig(seekers=3, observers=0).agent_names == ("uav1", "uav2", "uav3")


@pytest.mark.parametrize("m", range(1, MAX_OBSERVERS + 1))
def test_the_observers_views_cover_the_square(m):
    config = SimConfig(observers=m)
    h = config.top_view_half_extent_m
    views = config.observer_views()
    assert len(views) == m
    grid = np.linspace(-h, h, 53)
    for x in grid:
        for y in grid:
            assert any(abs(x - cx) <= half + 1e-9 and abs(y - cy) <= half + 1e-9 for cx, cy, half in views), (x, y)
    if m == 1:
        assert views == ((0.0, 0.0, h),)  # UAV 2's view, as it always was
    if m == 4:  # one quadrant each
        assert sorted(views) == sorted((sx * h / 2, sy * h / 2, h / 2) for sx in (-1, 1) for sy in (-1, 1))


@pytest.mark.parametrize("observation", ["camera", "ground_truth"])
def test_a_team_of_two_seekers_and_two_observers_steps(observation):
    env = UrbanSearchEnv(SimConfig(seekers=2, observers=2, observation=observation))
    try:
        assert env.possible_agents == ["uav1", "uav2", "uav3", "uav4"]
        for seeker in ("uav1", "uav2"):
            assert env.action_space(seeker).shape == (2,)
        for observer in ("uav3", "uav4"):
            assert env.action_space(observer).shape == (0,)
        if observation == "camera":
            assert env.observation_space("uav2")["image"].shape == (3, 48, 96)
            assert env.observation_space("uav2")["state"].shape == (36 + 2,)  # and where the other seeker is
            assert env.observation_space("uav4")["image"].shape == (3, 96, 96)
        else:
            assert env.observation_space("uav2").shape == (36 + 2,)
            assert env.observation_space("uav3").shape == (2 + 2 * 2,)
        assert env.state_space.shape == (2 * 12 + 2 + 3 * 2 + 1,)
        parallel_api_test(env, num_cycles=30)
        obs, _ = env.reset(seed=5)
        obs, rewards, *_ = env.step({"uav1": np.array([1.0, 0.0], np.float32), "uav2": HOVER})
        assert len(set(rewards.values())) == 1  # the team reward
        state = obs["uav1"] if observation == "ground_truth" else obs["uav1"]["state"]
        other = obs["uav2"] if observation == "ground_truth" else obs["uav2"]["state"]
        np.testing.assert_array_equal(state[24:36], env.world.uav_state(0).vector())
        np.testing.assert_array_equal(other[24:36], env.world.uav_state(1).vector())
        assert np.linalg.norm(state[27:29]) > np.linalg.norm(other[27:29])  # uav1 flies, uav2 hovers
        assert env.state().shape == env.state_space.shape
    finally:
        env.close()


def _magenta(image: np.ndarray) -> int:
    r, g, b = image.astype(int)
    return int(((r > 180) & (g < 90) & (b > 180)).sum())


def test_two_observers_see_different_parts():
    env = UrbanSearchEnv(SimConfig(seekers=2, observers=2))
    gt = UrbanSearchEnv(SimConfig(seekers=2, observers=2, observation="ground_truth"))
    try:
        start = {"uav_xy": [(0.0, -10.0), (0.0, 10.0)]}
        for person, sees, blind in (((-11.0, 1.0), "uav3", "uav4"), ((11.0, -1.0), "uav4", "uav3")):
            obs, _ = env.reset(seed=0, options={**start, "person_xy": person})
            assert _magenta(obs[sees]["image"]) >= 5 and _magenta(obs[blind]["image"]) == 0, person
            obs, _ = gt.reset(seed=0, options={**start, "person_xy": person})
            np.testing.assert_allclose(obs[sees][:2], person)
            np.testing.assert_array_equal(obs[blind][:2], (0.0, 0.0))
            np.testing.assert_allclose(obs[blind][2:], [0.0, -10.0, 0.0, 10.0])  # every seeker's x, y
    finally:
        env.close()
        gt.close()


def test_which_observer_sees_the_person_changes_between_episodes():
    env = UrbanSearchEnv(SimConfig(observers=4, observation="ground_truth"))
    seen_by = set()
    for seed in range(30):
        obs, _ = env.reset(seed=seed)
        seeing = [a for a in env.observers if np.any(obs[a][:2] != 0)]
        assert seeing, seed  # someone always sees it: the views cover the roads
        seen_by.update(seeing)
    assert len(seen_by) == 4


def test_success_when_any_seeker_reaches_the_person():
    env = UrbanSearchEnv(SimConfig(seekers=2, observers=1, observation="ground_truth"))
    env.reset(seed=0, options={"uav_xy": [(-10.0, 0.0), (8.0, 0.0)], "uav_yaw": [0.0, np.pi],
                               "person_xy": (4.0, 0.0)})
    assert env.world.distances() == pytest.approx([14.0, 4.0])
    for _ in range(20):
        _, _, _, _, infos = env.step({"uav1": HOVER, "uav2": np.array([1.0, 0.0], np.float32)})
        if not env.agents:
            break
    assert infos["uav1"]["success"] and infos["uav1"]["reason"] == "success"
    assert infos["uav1"]["distance"] == pytest.approx(min(env.world.distances()))
    assert env.world.distances()[0] > 10  # uav1 never moved: uav2 found the person


def test_seekers_collide_with_each_other():
    env = UrbanSearchEnv(SimConfig(seekers=2, observers=0, observation="ground_truth"))
    env.reset(seed=0, options={"uav_xy": [(-3.0, 0.0), (3.0, 0.0)], "uav_yaw": [0.0, np.pi],
                               "person_xy": (0.0, 10.0)})
    forward = np.array([1.0, 0.0], np.float32)
    for _ in range(40):
        _, _, _, _, infos = env.step({"uav1": forward, "uav2": forward})
        if not env.agents:
            break
    assert infos["uav1"]["reason"] == "collision" and infos["uav1"]["collision"] == "uav"
    assert env.world.touching_seekers == [0, 1]


def test_the_world_says_which_seeker_touched_the_city():
    env = UrbanSearchEnv(SimConfig(seekers=2, observers=0, observation="ground_truth"))
    env.reset(seed=0, options={"uav_xy": [(-8.0, 0.0), (8.0, 0.0)], "uav_yaw": [0.0, np.pi / 2],
                               "person_xy": (0.0, -4.0)})
    assert env.world.touching_seekers == []
    for _ in range(60):  # uav2 flies north off the road into whatever stands there; uav1 hovers
        _, _, _, _, infos = env.step({"uav1": HOVER, "uav2": np.array([1.0, 0.0], np.float32)})
        if not env.agents:
            break
    assert infos["uav1"]["reason"] == "collision" and infos["uav1"]["collision"] not in (None, "uav")
    assert env.world.touching_seekers == [1]


def test_drawn_seekers_start_apart_and_away_from_the_person():
    config = SimConfig(seekers=4, observers=0, observation="ground_truth")
    env = UrbanSearchEnv(config)
    for seed in range(10):
        env.reset(seed=seed)
        xy = [env.world.uav_xy(i) for i in range(4)]
        assert min(env.world.distances()) >= config.min_start_distance_m
        assert min(np.hypot(*(a - b)) for i, a in enumerate(xy) for b in xy[i + 1:]) >= 2 * config.spawn_clearance_m


@pytest.mark.parametrize("observation", ["camera", "ground_truth"])
def test_each_seeker_knows_where_the_others_are(observation):
    seekers = UrbanSearchEnv(SimConfig(seekers=3, observers=1, observation=observation))
    alone = UrbanSearchEnv(SimConfig(seekers=3, observers=1, observation=observation, seekers_see_seekers=False))
    try:
        start = {"uav_xy": [(-8.0, 0.0), (0.0, -9.0), (7.0, 0.0)], "uav_yaw": [0.0, 0.0, 0.0], "person_xy": (0.0, 9.0)}
        for env in (seekers, alone):
            env.reset(seed=3, options=start)
        go = {"uav1": np.array([1.0, 0.0], np.float32), "uav2": HOVER, "uav3": HOVER}
        obs = seekers.step(go)[0]
        bare = alone.step(go)[0]
        for i, name in enumerate(("uav1", "uav2", "uav3")):
            state = obs[name] if observation == "ground_truth" else obs[name]["state"]
            without = bare[name] if observation == "ground_truth" else bare[name]["state"]
            assert state.shape == (36 + 4,) and without.shape == (36,)
            np.testing.assert_array_equal(state[:36], without)  # the same stacked states, then the others
            here = seekers.world.uav_xy(i)
            others = [seekers.world.uav_xy(j) - here for j in range(3) if j != i]
            np.testing.assert_allclose(state[36:], np.concatenate(others), atol=1e-5)
    finally:
        seekers.close()
        alone.close()


@pytest.mark.parametrize("progress", ["mean", "closest"])
def test_the_reward_pays_the_chosen_distance(progress):
    config = SimConfig(seekers=2, observers=1, observation="ground_truth", progress_distance=progress)
    env = UrbanSearchEnv(config)
    # uav2 is the closer; uav1 flies towards the person while uav2 hovers.
    env.reset(seed=0, options={"uav_xy": [(-12.0, 0.0), (0.0, -6.0)], "uav_yaw": [0.0, 0.0],
                               "person_xy": (0.0, 0.0)})
    before = env.world.distances()
    _, rewards, *_ = env.step({"uav1": np.array([1.0, 0.0], np.float32), "uav2": HOVER})
    after = env.world.distances()
    assert after[0] < before[0] - 0.05 and abs(after[1] - before[1]) < 0.05
    paid = np.mean(before) - np.mean(after) if progress == "mean" else min(before) - min(after)
    assert rewards["uav1"] == pytest.approx(config.shaped_reward_per_m * paid - config.time_penalty)
    if progress == "mean":
        assert rewards["uav1"] > 0  # the far seeker's approach is paid
    else:
        assert rewards["uav1"] < 0.05  # only the closest seeker's approach counts


def test_one_seeker_is_paid_and_sees_the_same_under_either_option():
    runs = []
    for options in ({}, {"progress_distance": "closest", "seekers_see_seekers": False}):
        env = UrbanSearchEnv(SimConfig(observation="ground_truth", **options))
        obs, _ = env.reset(seed=11)
        trace = [obs["uav1"]]
        for t in range(25):
            obs, rewards, *_ = env.step({"uav1": np.array([1.0, 0.3 * np.sin(t)], np.float32),
                                         "uav2": np.zeros(0, np.float32)})
            trace += [obs["uav1"], np.array([rewards["uav1"]])]
            if not env.agents:
                break
        runs.append(np.concatenate(trace))
    np.testing.assert_array_equal(runs[0], runs[1])


@pytest.mark.parametrize("field,value", [("progress_distance", "max"), ("seekers_see_seekers", 1)])
def test_a_bad_team_option_is_refused_by_name(field, value):
    with pytest.raises(ValueError, match=f"SimConfig.{field}="):
        SimConfig(**{field: value})


# SimConfig's fields when runs first saved their task whole (before commit ef0bf78); every field since is in
# TASK_FIELDS_ADDED_LATER with the value that reproduces those runs.
FIELDS_BEFORE_EF0BF78 = (
    "seed preset front_height front_width top_height top_width render_height render_width observation reward "
    "render_mode max_episode_steps message_loss message_outage physics_timestep_s physics_steps_per_decision "
    "max_speed_mps max_yaw_rate_rad_s uav1_altitude_m uav1_mass_kg front_fovy_deg uav2_altitude_m "
    "top_view_half_extent_m seekers observers success_radius_m failure_radius_m success_reward failure_reward "
    "time_penalty closer_reward shaped_reward_per_m shaping_discount min_start_distance_m spawn_arm_length_m "
    "spawn_clearance_m layout_seed random_cities road_width_m sidewalk_width_m block_extent_m buildings_per_block "
    "building_min_height_m building_max_height_m n_cars car_length_m car_width_m car_height_m n_signs n_poles "
    "person_radius_m person_height_m person_rgb").split()


def test_every_task_field_added_since_runs_saved_their_task_says_what_those_runs_had():
    from dataclasses import fields

    from simulator.config import TASK_FIELDS_ADDED_LATER

    added = {f.name for f in fields(SimConfig)} - set(FIELDS_BEFORE_EF0BF78)
    assert added == set(TASK_FIELDS_ADDED_LATER)
    SimConfig(**TASK_FIELDS_ADDED_LATER)  # valid values


def test_a_saved_task_lacking_only_later_fields_is_the_older_task_and_a_partial_one_keeps_the_defaults():
    from dataclasses import asdict

    from simulator.config import saved_task

    whole = {k: v for k, v in asdict(SimConfig(seekers=2)).items() if k not in ("seekers_see_seekers",
                                                                                 "progress_distance")}
    older = SimConfig(**saved_task(whole))
    assert (older.seekers, older.seekers_see_seekers, older.progress_distance) == (2, False, "closest")
    written = SimConfig(**saved_task({"seekers": 2, "observers": 2}))  # a table a user wrote: the defaults
    assert (written.seekers_see_seekers, written.progress_distance) == (True, "mean")
    assert saved_task(asdict(SimConfig(seekers=2))) == asdict(SimConfig(seekers=2))  # a run saved since


def test_l2c_sim_reruns_an_older_runs_role_file_on_its_own_task(tmp_path):
    from dataclasses import asdict

    from deploy import cli
    from deploy.config import dump_toml
    from simulator.node import SimNodeConfig

    text = dump_toml(SimNodeConfig(sim=SimConfig(seekers=2, observers=2)))
    older = written_before_the_later_task_fields(text)
    assert older != text and "progress_distance" not in older
    (tmp_path / "sim.toml").write_text(older)
    _, config = cli.command_config(["sim", "--config", str(tmp_path / "sim.toml")])
    assert (config.sim.seekers, config.sim.seekers_see_seekers, config.sim.progress_distance) == (2, False, "closest")
    assert asdict(config.sim)["observers"] == 2

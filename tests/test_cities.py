"""Cities drawn at random (--sim-random-cities) and evaluation in any city (l2c eval --sim-layout-seed, --cities).

Real MuJoCo throughout: the scene is compiled, repainted, rendered and flown in; the evaluations run a tiny team
that ``l2c train`` trains on the urban task's ground truth.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import types
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from deploy.build.seeds import episode_seed, evaluation_episode_seed
from deploy.cli import main
from deploy.report import evaluation
from deploy.report.stats import wilson_interval
from deploy.report.video import read_frames
from protocol.layout import IMAGE
from simulator import parallel_env
from simulator.config import EVALUATION_CITIES, SimConfig, drawn_city
from simulator.scene import build_scene
from simulator.world import World

torch.set_num_threads(1)

FIXED_CITY_SHA256 = "73c5bc18b7d1413b7ef4b86c6e0154a4a4569cd8123ed9c0cac93070813b5735"
"""sha256 of ``build_scene(SimConfig()).xml``, the scene before random cities existed (commit 448c5bc)."""
CROWDED = dict(n_cars=24, n_signs=16, n_poles=16)
"""More cars, signs and poles than some cities have room for: their empty slots are parked."""


def last_json(text: str) -> dict:
    return json.loads(text.strip().splitlines()[-1])


# ------------------------------------------------------------------------------ the option off
def test_without_the_option_the_scene_is_todays_fixed_city() -> None:
    scene = build_scene(SimConfig())
    assert hashlib.sha256(scene.xml.encode()).hexdigest() == FIXED_CITY_SHA256
    assert scene.pool == ()
    env = parallel_env(observation="ground_truth")
    before = env.world.model.geom_pos.copy()
    for seed in (0, 2, 5):
        env.reset(seed=seed)
        assert env.layout_seed == 0
        np.testing.assert_array_equal(env.world.model.geom_pos, before)
    with pytest.raises(RuntimeError, match="random_cities"):
        env.world.set_city(1000)
    env.close()


# ------------------------------------------------------------------------------ random cities
def test_two_episodes_under_random_cities_have_different_scenes() -> None:
    env = parallel_env(random_cities=True)
    scenes = []
    for seed in (0, 2, 0):
        obs, _ = env.reset(seed=seed)
        model = env.world.model
        scenes.append((env.layout_seed, model.geom_pos.copy(), model.geom_rgba.copy(), model.light_dir.copy(),
                       obs["uav2"][IMAGE].copy(), [dataclasses.astuple(f) for f in
                                                                      env.world.scene.footprints]))
    env.close()
    (city_a, pos_a, rgba_a, sun_a, top_a, fp_a), (city_b, pos_b, rgba_b, sun_b, top_b, fp_b), again = scenes
    assert (city_a, city_b) == (drawn_city(0), drawn_city(2)) == (1000, 1002)
    assert not np.array_equal(pos_a, pos_b) and not np.array_equal(rgba_a, rgba_b)
    assert not np.allclose(sun_a, sun_b)          # the lighting is drawn too
    assert fp_a != fp_b                           # and the obstacles UAV 1 may hit
    assert np.mean(np.abs(top_a.astype(int) - top_b)) > 5    # UAV 2 sees another city
    # the same reset seed, the same city, to the bit: runs stay reproducible
    assert again[0] == city_a
    for x, y in zip(again[1:5], (pos_a, rgba_a, sun_a, top_a), strict=True):
        np.testing.assert_array_equal(x, y)


def test_no_training_episode_draws_a_reserved_city() -> None:
    reserved = set(EVALUATION_CITIES)
    assert reserved == set(range(1000))
    training = {drawn_city(episode_seed(s, e, g)) for s in range(50) for e in range(2000) for g in range(3)}
    assert min(training) >= 1000 and not training & reserved
    # evaluation episodes under the option (odd seeds) are in cities that no training episode (even seeds) saw
    evaluating = {drawn_city(evaluation_episode_seed(first, k)) for first in (0, 1_000_000) for k in range(2000)}
    assert not evaluating & reserved and not evaluating & training
    with pytest.raises(ValueError):
        drawn_city(-1)
    # the env itself, with reset seeds and without (drawn from its episode generator)
    env = parallel_env(random_cities=True, observation="ground_truth")
    seen = []
    for e in range(20):
        env.reset(seed=episode_seed(3, e))
        seen.append(env.layout_seed)
        env.reset()
        seen.append(env.layout_seed)
    env.close()
    assert len(set(seen)) == len(seen) and min(seen) >= 1000


def test_a_repainted_city_is_the_one_compiled_from_its_mjcf() -> None:
    config = SimConfig(random_cities=True, **CROWDED)
    world = World(config)
    parked = 0
    for city in (1001, 77_777, 2**40 + 5):
        world.set_city(city)
        compiled = World(dataclasses.replace(config, layout_seed=city)).model
        model = world.model
        for name in ("geom_pos", "geom_size", "geom_rgba", "geom_aabb", "geom_rbound", "geom_contype",
                     "geom_conaffinity", "light_dir", "light_diffuse"):
            np.testing.assert_array_equal(getattr(model, name), getattr(compiled, name), err_msg=name)
        np.testing.assert_array_equal(model.vis.headlight.ambient, compiled.vis.headlight.ambient)
        assert world.scene.footprints == build_scene(dataclasses.replace(config, layout_seed=city)).footprints
        # the world body's bounding volumes hold what they must: each leaf its geom, each node its children
        first, count = int(model.body_bvhadr[0]), int(model.body_bvhnum[0])
        box = model.bvh_aabb
        for node in range(first, first + count):
            children = model.bvh_child[node]
            inner = ([(model.geom_pos[g] + model.geom_aabb[g, :3], model.geom_aabb[g, 3:])
                      for g in [model.bvh_nodeid[node]]] if (children < 0).all()
                     else [(box[first + c, :3], box[first + c, 3:]) for c in children if c >= 0])
            low, high = box[node, :3] - box[node, 3:], box[node, :3] + box[node, 3:]
            slack = 1e-9 * (1 + np.abs(box[node, :3]) + box[node, 3:])  # float precision: the ground's box is 1e10
            for centre, half in inner:
                assert np.all(centre - half >= low - slack) and np.all(centre + half <= high + slack)
        empty = [slot for slot, p in zip(world._pool.slots, world.scene.pool, strict=True)
                 if slot not in {q.slot for q in world.scene.city.parts}]
        for slot in empty:
            g = model.geom(slot).id
            assert model.geom_contype[g] == model.geom_conaffinity[g] == 0 and model.geom_rgba[g, 3] == 0
        parked += len(empty)
    assert parked > 0, "the crowded config should leave some slots empty"


def _fly_at_buildings(world: World, steps: int = 40) -> list[tuple[str | None, int]]:
    """From the road, straight at the front of the nearest building of each block: what is hit, and when."""
    outcomes = []
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        block = [f for f in world.scene.footprints if f.kind == "building" and f.cx * sx > 0 and f.cy * sy > 0]
        target = min(block, key=lambda f: abs(f.cx) + abs(f.cy))
        start = np.array([target.cx, 0.0])
        world.reset(start, sy * math.pi / 2, np.array([-sx * 30.0, 30.0]), 0.0)
        hit = None
        for step in range(steps):
            hit = world.step(3.0, 0.0)
            if hit:
                outcomes.append((hit, step))
                break
        else:
            outcomes.append((None, steps))
    return outcomes


def test_collisions_follow_the_repainted_city() -> None:
    config = SimConfig(random_cities=True, observation="ground_truth")
    painted = World(config)
    for city in (1004, 31_337):
        painted.set_city(city)
        compiled = World(dataclasses.replace(config, layout_seed=city))
        flights = _fly_at_buildings(painted)
        assert flights == _fly_at_buildings(compiled)
        assert all(hit is not None for hit, _ in flights)
        assert ("building" in {hit for hit, _ in flights}), flights


def test_a_city_chosen_at_reset_is_the_city_an_env_of_its_own_shows() -> None:
    """One random-city env evaluates any held-out city: option ``city`` shows what ``--sim-layout-seed`` shows."""
    many = parallel_env(random_cities=True)
    for city in (3, 17):
        alone = parallel_env(layout_seed=city)
        seed = evaluation_episode_seed(1_000_000, city)
        obs_many, _ = many.reset(seed=seed, options={"city": city})
        obs_alone, _ = alone.reset(seed=seed)
        assert many.layout_seed == city
        for _ in range(3):
            for agent in obs_alone:
                for key in obs_alone[agent]:
                    np.testing.assert_array_equal(obs_many[agent][key], obs_alone[agent][key])
            actions = {a: alone.action_space(a).sample() for a in alone.agents}
            obs_many, *_ = many.step(actions)
            obs_alone, *_ = alone.step(actions)
        alone.close()
    many.reset(seed=2)  # no option: back to the drawn cities
    assert many.layout_seed == drawn_city(2)
    with pytest.raises(ValueError, match="city"):
        many.reset(seed=2, options={"city": -1})
    many.close()
    fixed = parallel_env(observation="ground_truth")
    with pytest.raises(ValueError, match="random_cities"):
        fixed.reset(seed=0, options={"city": 3})
    fixed.close()


def test_repainting_keeps_the_model_and_the_cameras() -> None:
    env = parallel_env(random_cities=True)
    env.reset(seed=0)
    model, renderer = env.world.model, env.cameras._renderer
    env.reset(seed=2)
    assert renderer is not None and env.world.model is model and env.cameras._renderer is renderer
    assert isinstance(model, mujoco.MjModel)
    env.close()


# ------------------------------------------------------------------------------ l2c eval in any city
TINY_URBAN = ["--env-kwargs", '{"observation": "ground_truth", "random_cities": true, "max_episode_steps": 6}',
              "--total-steps", "40", "--train-learning-starts", "20", "--eval-every", "40", "--eval-episodes", "1",
              "--no-progress", "--checkpoint-every", "0", "--train-agent-hidden", "16",
              "--train-critic-hidden", "16", "--train-critic-batch-size", "8",
              "--train-critic-replay-capacity", "200"]


@pytest.fixture(scope="module")
def urban_team(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny team that ``l2c train`` trained on randomised cities of the urban task (ground truth)."""
    run_dir = tmp_path_factory.mktemp("urban")
    assert main(["train", *TINY_URBAN, "--run-dir", str(run_dir)]) == 0
    return run_dir / "checkpoint.pt"


def _eval(capsys: pytest.CaptureFixture, *args: str) -> dict:
    assert main(["eval", *args]) == 0
    return last_json(capsys.readouterr().out)


def test_sim_layout_seed_on_l2c_eval_changes_the_scene(urban_team: Path, tmp_path: Path, capsys) -> None:
    own = _eval(capsys, str(urban_team), "--episodes", "2")
    assert own["sim_overrides"] == {} and len(own["layout_seeds"]) == 2 and min(own["layout_seeds"]) >= 1000
    first_frames = {}
    for city in (0, 3):
        out = _eval(capsys, str(urban_team), "--episodes", "2", "--sim-layout-seed", str(city),
                    "--video", str(tmp_path / f"city{city}"))
        assert out["layout_seeds"] == [city] and out["episodes"] == 2
        assert out["sim_overrides"] == {"layout_seed": city, "random_cities": False}
        first_frames[city] = read_frames(out["videos"][0])[0].astype(int)
    # the same start, another city: the third-person view and UAV 2's top view show other buildings
    assert np.mean(np.abs(first_frames[0] - first_frames[3])) > 3


def test_cities_gives_each_city_and_the_pool_with_a_wilson_interval(urban_team: Path, capsys) -> None:
    out = _eval(capsys, str(urban_team), "--episodes", "2", "--cities", "0,3", "--messages", "live,zero",
                "--sim-max-episode-steps", "4")
    assert out["cities"] == [0, 3] and out["layout_seeds"] == [0, 3]
    for mode in ("live", "zero"):
        pooled = out["by_messages"][mode]
        assert set(pooled["by_city"]) == {"0", "3"} and pooled["episodes"] == 4
        per_city = pooled["by_city"].values()
        assert all(c["episodes"] == 2 for c in per_city)
        k = sum(c["successes"] for c in per_city)
        assert pooled["successes"] == k and pooled["success_rate"] == k / 4
        assert (pooled["success_rate_ci95_low"], pooled["success_rate_ci95_high"]) == wilson_interval(k, 4)
        assert pooled["mean_return"] == pytest.approx(np.mean([c["mean_return"] for c in per_city]))
    assert out["success_rate"] == out["by_messages"]["live"]["success_rate"]   # the first mode's keys on top
    # a city of the list is the same evaluation as that city alone
    alone = _eval(capsys, str(urban_team), "--episodes", "2", "--sim-layout-seed", "3", "--messages", "live,zero",
                  "--sim-max-episode-steps", "4")
    for mode in ("live", "zero"):
        city = out["by_messages"][mode]["by_city"]["3"]
        assert city["mean_return"] == alone["by_messages"][mode]["mean_return"]
        assert city["successes"] == alone["by_messages"][mode]["successes"]


def test_an_evaluation_spread_over_cities_is_each_city_alone(urban_team: Path) -> None:
    """``--eval-cities``' evaluation (one random-city env, episode k in the k-th city) = each episode in its city's
    own env, as ``l2c eval --sim-layout-seed N`` runs it."""
    from deploy.build.policies import load_team

    team = load_team(urban_team)
    seeds = evaluation.evaluation_seeds(1_000_000, 3)
    env = evaluation.task_env(team, {"max_episode_steps": 5})
    try:
        spread = evaluation.evaluate(env, team.policy, seeds, cities=[3, 5])
    finally:
        env.close()
    assert [r.layout_seed for r in spread] == [3, 5, 3]
    for result, city in zip(spread, (3, 5, 3), strict=True):
        alone = evaluation.task_env(team, {"max_episode_steps": 5, "layout_seed": city, "random_cities": False})
        try:
            own, _ = evaluation.run_episode(alone, team.policy, result.seed)
        finally:
            alone.close()
        assert (own.return_, own.length, own.success, own.final_distance) == (
            result.return_, result.length, result.success, result.final_distance)


def test_l2c_train_evaluates_on_held_out_cities(tmp_path: Path, capsys) -> None:
    args = [a if a != "1" else "3" for a in TINY_URBAN]  # 3 evaluation episodes
    assert main(["train", *args, "--eval-cities", "7,8", "--run-dir", str(tmp_path / "run")]) == 0
    last = last_json(capsys.readouterr().out)["last_eval"]
    assert {"eval/success_rate", "eval_zero_messages/success_rate"} <= set(last)
    with pytest.raises(SystemExit) as stop:  # a fixed-city task cannot show another city
        main(["train", "--env-kwargs", '{"observation": "ground_truth"}', "--eval-cities", "7",
              "--run-dir", str(tmp_path / "bad")])
    assert stop.value.code == 2
    assert "random_cities" in capsys.readouterr().err


def test_contradicting_city_flags_are_refused(urban_team: Path, capsys) -> None:
    for args in (["--cities", "0-2", "--sim-layout-seed", "1"], ["--sim-layout-seed", "1", "--sim-random-cities"],
                 ["--cities", "3-1"], ["--cities", "a"]):
        with pytest.raises(SystemExit) as stop:
            main(["eval", str(urban_team), *args])
        assert stop.value.code == 2
        assert "cities" in capsys.readouterr().err


def test_parse_cities() -> None:
    assert evaluation.parse_cities("0-3") == [0, 1, 2, 3]
    assert evaluation.parse_cities("5, 0-2,1,9") == [5, 0, 1, 2, 9]
    for bad in ("", ",", "-1", "2-1", "x"):
        with pytest.raises(ValueError, match="cities"):
            evaluation.parse_cities(bad)


def test_task_env_of_an_up_run_keeps_its_settings_under_the_flags() -> None:
    from deploy.build.policies import LoadedTeam

    saved = SimConfig(observation="ground_truth", layout_seed=2, max_episode_steps=17)
    two = types.SimpleNamespace(names=["uav1", "uav2"])  # all task_env reads of a policy: its agents' names
    team = LoadedTeam(policy=two, make_env=lambda render=False: None, source="up", run_dir=Path("."),  # type: ignore
                      train_config=None, env_steps=0, details={"sim": dataclasses.asdict(saved)})  # type: ignore
    env = evaluation.task_env(team, {"layout_seed": 5, "random_cities": False})
    try:
        assert env.config.layout_seed == 5 and env.config.max_episode_steps == 17
        assert env.config.observation == "ground_truth"
        env.reset(seed=1)
        assert env.layout_seed == 5
    finally:
        env.close()

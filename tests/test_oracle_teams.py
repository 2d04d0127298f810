"""bench/oracle_teams.py: greedy seekers on the real task, and its flags refused by name."""

from __future__ import annotations

import json
import math

import pytest

from bench.oracle_teams import main, play
from simulator import parallel_env
from simulator.rewards import COLLISION, SUCCESS, TIME_LIMIT, TOO_FAR


def test_a_greedy_seeker_reaches_a_person_straight_ahead() -> None:
    """The person 8 m down the road, the seeker facing away from it: it turns round and gets there."""
    env = parallel_env(observation="ground_truth", seekers=1, observers=1)
    try:
        episode = play(env, 0, {"uav_xy": [0.0, 0.0], "uav_yaw": math.pi, "person_xy": [8.0, 0.0]})
    finally:
        env.close()
    assert episode["reason"] == SUCCESS and episode["collision"] is None


def test_the_bench_plays_each_shape_and_prints_its_figures(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--shapes", "k1_m1", "k2_m1", "--episodes", "3"]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["bench"] == "oracle_teams" and set(line["shapes"]) == {"k1_m1", "k2_m1"}
    for shape, seekers in (("k1_m1", 1), ("k2_m1", 2)):
        figures = line["shapes"][shape]
        assert figures["seekers"] == seekers and figures["episodes"] == 3
        assert sum(figures["reasons"].values()) == 3
        assert figures["success_rate"] == figures["reasons"].get("success", 0) / 3


def test_one_episode_ends_with_a_reason() -> None:
    env = parallel_env(observation="ground_truth", seekers=2, observers=1)
    try:
        episode = play(env, 1_000_000)
    finally:
        env.close()
    assert episode["reason"] in (SUCCESS, COLLISION, TIME_LIMIT, TOO_FAR) and episode["length"] >= 1


@pytest.mark.parametrize("argv, why", [(["--shapes", "two"], "k<seekers>_m<observers>"),
                                       (["--episodes", "0"], "at least 1")])
def test_a_bad_flag_is_refused_by_name(argv: list[str], why: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(argv)
    assert why in capsys.readouterr().err

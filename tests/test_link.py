"""The lossy link between the agents (issue 29): its model, the ages of what was heard, the serial trainer's channel,
and ``l2c eval --message-loss / --message-outage``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from agents.link import DEFAULT_HORIZON, OUTAGE_START_WINDOW, EpisodeLink, Link, dropout
from agents.messages import Hearing
from common.checkpoint import checkpoint_problem, layout_record
from deploy.build.learn_config import LearnConfig
from deploy.build.roles import agent_layout
from deploy.build.seeds import episode_seed
from deploy.cli import main
from deploy.serial.config import SerialConfig
from deploy.serial.trainer import SerialTrainer
from protocol.layout import message_slots

torch.set_num_threads(1)


def lost_pattern(link: EpisodeLink, steps: int = 200) -> np.ndarray:
    return np.array([link.lost("uav1", "uav2", k) for k in range(steps)])


# ------------------------------------------------------------------------------ the model
def test_losses_follow_the_episode_seed_alone_and_their_rate_is_p() -> None:
    link = Link(loss=0.3)
    a, b = lost_pattern(EpisodeLink([link], 11), 4000), lost_pattern(EpisodeLink([link], 11), 4000)
    assert np.array_equal(a, b) and not a[0]  # nothing is heard, so nothing lost, at an episode's start
    assert abs(a.mean() - 0.3) < 0.03
    assert not np.array_equal(a, lost_pattern(EpisodeLink([link], 12), 4000))  # another episode, other losses
    # Asked in another order (as each agent node asks only for what it hears), the same answers.
    backwards = EpisodeLink([link], 11)
    assert [backwards.lost("uav1", "uav2", k) for k in reversed(range(4000))][::-1] == list(a)
    # Independent per listener and per sender.
    other = np.array([EpisodeLink([link], 11).lost("uav2", "uav1", k) for k in range(4000)])
    assert abs((a & other).mean() - 0.09) < 0.02
    assert np.all(lost_pattern(EpisodeLink([Link(loss=1.0)], 3))[1:])
    assert not lost_pattern(EpisodeLink([Link(loss=0.0)], 3)).any()


def test_an_outage_loses_every_message_for_s_consecutive_steps_from_an_early_step() -> None:
    starts = set()
    for seed in range(300):
        link = EpisodeLink([Link(outage=20, horizon=100)], seed)
        lost = np.flatnonzero(lost_pattern(link, 120))
        assert len(lost) == 20 and lost[-1] - lost[0] == 19, seed
        assert 1 <= lost[0] <= OUTAGE_START_WINDOW  # early enough to meet a short, successful episode
        assert link.lost("uav2", "uav1", int(lost[0])) and link.lost("ugv", "uav2", int(lost[-1]))  # every message
        starts.add(int(lost[0]))
    assert starts == set(range(1, OUTAGE_START_WINDOW + 1))  # a random step of the window, each episode its own
    assert Link().horizon == DEFAULT_HORIZON


def test_an_outage_stays_within_a_short_time_limit() -> None:
    for seed in range(100):
        lost = np.flatnonzero(lost_pattern(EpisodeLink([Link(outage=8, horizon=12)], seed), 40))
        assert len(lost) == 8 and 1 <= lost[0] and lost[-1] < 12, seed


def test_dropout_draws_are_independent_of_the_tasks_link() -> None:
    task, drop = lost_pattern(EpisodeLink([Link(loss=0.5)], 5), 4000), lost_pattern(EpisodeLink([dropout(0.5)], 5),
                                                                                      4000)
    both = lost_pattern(EpisodeLink([Link(loss=0.5), dropout(0.5)], 5), 4000)
    assert abs((task & drop).mean() - 0.25) < 0.03 and np.array_equal(both, task | drop)


@pytest.mark.parametrize(("fields", "message"), [({"loss": 1.5}, "message_loss"), ({"loss": -0.1}, "message_loss"),
                                                 ({"outage": -1}, "message_outage"), ({"horizon": 0}, "horizon")])
def test_a_bad_link_is_refused_by_name(fields: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Link(**fields)


def test_ages_count_the_steps_since_each_peer_was_last_heard() -> None:
    hearing = Hearing(["uav2", "ugv"], size=2, age_steps=4)
    assert hearing.dim == 6
    np.testing.assert_allclose(hearing.start(), [0, 0, 0, 0, 1, 1])  # nothing heard yet: the oldest age
    one = np.array([0.5, -0.5], np.float32)
    np.testing.assert_allclose(hearing.hear(1, {"uav2": one}), [0.5, -0.5, 0, 0, 0, 1])
    np.testing.assert_allclose(hearing.hear(2, {"ugv": one}), [0, 0, 0.5, -0.5, 0.25, 0])  # uav2 lost: zeros, older
    np.testing.assert_allclose(hearing.hear(9, {}), [0, 0, 0, 0, 1, 1])  # capped at A steps
    assert Hearing(["uav2"], size=2, age_steps=0).hear(1, {}).shape == (2,)  # off: the messages alone


def test_ages_extend_the_layout_and_leave_old_checkpoints_fitting() -> None:
    plain, aged = (agent_layout(LearnConfig(agent={"message_age_steps": a}), ["uav1", "uav2", "ugv"], "uav1", 5,
                                None, 2) for a in (0, 10))
    assert aged.age_dim == 2 and aged.obs_dim == plain.obs_dim + 2 and aged.obs_parts[3] == 2
    assert [d for d, _ in aged.segments()] == [5, 8, 2] and not aged.norm_mask()[-2:].any()
    assert message_slots([aged, agent_layout(LearnConfig(agent={"message_age_steps": 10}), ["uav1", "uav2", "ugv"],
                                             "uav2", 3, None, 0),
                          agent_layout(LearnConfig(agent={"message_age_steps": 10}), ["uav1", "uav2", "ugv"],
                                       "ugv", 3, None, 0)])[0] == (1, 0, 5, 4)
    # A checkpoint written before the ages existed records no age_dim: it still fits a layout without ages.
    before = {k: v for k, v in layout_record(plain).items()}
    assert "age_dim" not in before and checkpoint_problem(before, layout_record(plain)) is None
    assert layout_record(aged)["age_dim"] == 2 and checkpoint_problem(before, layout_record(aged)) is not None


# ------------------------------------------------------------------------------ the serial trainer
GROUND_TRUTH = {"observation": "ground_truth", "max_episode_steps": 15}


def serial(tmp_path: Path, env: dict, steps: int = 60, **train) -> SerialTrainer:
    learn = {"learning_starts": 10, "agent": {"hidden": 16, "hidden_layers": 1, "message_size": 2},
             "critic": {"hidden": 16, "hidden_layers": 1, "batch_size": 8, "replay_capacity": 500}}
    learn.update(train)
    config = SerialConfig(env_kwargs=json.dumps(env), total_steps=steps, eval_every=0, checkpoint_every=0,
                          progress=False, run_dir=str(tmp_path), train=LearnConfig(**learn))
    trainer = SerialTrainer(config)
    trainer.train()
    return trainer


def heard_column(trainer: SerialTrainer, agent: int) -> tuple[np.ndarray, np.ndarray]:
    """(the received message slot, the ages) of every observation of ``agent`` the replay stores."""
    replay, spec = trainer.replay, trainer.specs[agent]
    stored = np.concatenate([np.asarray(a[:replay.filled], np.float32) for a in replay.obs[agent]], axis=1)
    start = spec.own_obs_dim
    return stored[:, start:start + spec.received_dim], stored[:, start + spec.received_dim:]


def test_the_serial_trainer_hears_through_the_tasks_link_and_the_dropout(tmp_path: Path) -> None:
    """Lost and dropped messages are zeros in what the replay stores, every transition stored; the ages follow."""
    trainer = serial(tmp_path / "lossy", {**GROUND_TRUTH, "message_loss": 0.4, "message_outage": 3}, steps=90,
                     message_dropout=0.3, agent={"hidden": 16, "hidden_layers": 1, "message_size": 2,
                                                 "message_age_steps": 5})
    assert trainer.replay.num_valid == 90  # every transition stored
    slot, ages = heard_column(trainer, 0)
    silent = np.all(slot == 0, axis=1)
    assert ages.shape[1] == 1 and np.all((ages >= 0) & (ages <= 1))
    assert np.all(ages[~silent] == 0) and np.all(ages[silent] > 0)  # zeros only where nothing was heard
    share = silent.mean()
    assert 0.45 < share < 0.85, share  # 1 - 0.6 * 0.7 = 0.58 lost, an outage and the episodes' first steps besides
    live = serial(tmp_path / "live", GROUND_TRUTH, steps=90)
    starts = live.episode + (live._obs is not None)  # the episodes begun
    assert np.all(heard_column(live, 0)[0] == 0, axis=1).sum() == starts  # only the episodes' starts are zeros


# ------------------------------------------------------------------------------ l2c eval
def last_json(text: str) -> dict:
    return json.loads(text.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def fresh_team(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A team of the ground-truth task trained for no update at all: its actors are their initial weights."""
    run_dir = tmp_path_factory.mktemp("fresh")
    assert main(["train", "--env-kwargs", json.dumps(GROUND_TRUTH), "--total-steps", "20", "--train-learning-starts",
                 "20", "--eval-every", "0", "--no-progress", "--checkpoint-every", "0", "--train-agent-hidden", "16",
                 "--train-agent-message-size", "2", "--train-critic-hidden", "16",
                 "--train-critic-replay-capacity", "200", "--run-dir", str(run_dir)]) == 0
    return run_dir / "checkpoint.pt"


def evaluate(checkpoint: Path, capsys, *flags: str) -> dict:
    assert main(["eval", str(checkpoint), "--episodes", "8", *flags]) == 0
    return last_json(capsys.readouterr().out)


FIGURES = ("successes", "mean_return", "std_return", "mean_length", "mean_final_distance", "median_final_distance")


def test_eval_with_every_message_lost_is_eval_with_messages_zeroed(fresh_team: Path, capsys) -> None:
    lost = evaluate(fresh_team, capsys, "--message-loss", "1.0")
    zero = evaluate(fresh_team, capsys, "--messages", "zero")
    live = evaluate(fresh_team, capsys)
    assert lost["link"] == {"message_loss": 1.0, "message_outage_steps": 0}
    assert live["link"] == {"message_loss": 0.0, "message_outage_steps": 0} and "messages_lost" not in live
    assert lost["messages_lost_share"] == 1.0
    assert {k: lost[k] for k in FIGURES} == {k: zero[k] for k in FIGURES}
    assert live["mean_final_distance"] != zero["mean_final_distance"]  # the messages move this team


def test_eval_losses_are_reproducible_from_the_seed(fresh_team: Path, capsys) -> None:
    flags = ("--message-loss", "0.5", "--message-outage", "4")
    first, again = evaluate(fresh_team, capsys, *flags), evaluate(fresh_team, capsys, *flags)
    assert {k: first[k] for k in (*FIGURES, "messages_lost")} == {k: again[k] for k in (*FIGURES, "messages_lost")}
    assert 0.4 < first["messages_lost_share"] < 0.8
    other = evaluate(fresh_team, capsys, *flags, "--seed", "7")
    assert other["messages_lost"] != first["messages_lost"] or other["mean_return"] != first["mean_return"]
    live = evaluate(fresh_team, capsys)
    assert first["mean_final_distance"] != live["mean_final_distance"]


def test_eval_prints_the_link_and_refuses_a_bad_one(fresh_team: Path, capsys) -> None:
    assert main(["eval", str(fresh_team), "--episodes", "2", "--message-loss", "0.3"]) == 0
    out = capsys.readouterr().out
    assert "each message lost with probability 0.3" in out and "messages lost" in out
    for flags, name in ((["--message-loss", "1.2"], "message_loss"), (["--message-outage", "-2"], "message_outage"),
                        (["--sim-message-loss", "0.3"], "measures a link with --message-loss")):
        with pytest.raises(SystemExit):
            main(["eval", str(fresh_team), *flags])
        assert name in capsys.readouterr().err


def test_eval_help_lists_the_link_flags(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["eval", "--help"])
    out = capsys.readouterr().out
    assert "--message-loss" in out and "--message-outage" in out and "--sim-message-loss" in out


def test_the_training_dropout_leaves_evaluation_alone(tmp_path: Path) -> None:
    trainer = serial(tmp_path, GROUND_TRUTH, steps=20, message_dropout=1.0)
    slot, _ = heard_column(trainer, 0)
    assert np.all(slot == 0)  # in training, every message dropped
    with trainer:
        evaluated = trainer.evaluate(episodes=3)
        zeroed = trainer.evaluate(episodes=3, zero_messages=True)
    assert evaluated["mean_return"] != zeroed["mean_return"]  # evaluation heard the messages


def test_episode_seeds_of_the_trainer_and_the_node_agree() -> None:
    # The agent node derives an episode's reset seed by the rule the serial trainer resets it with.
    assert EpisodeLink([Link(loss=0.5)], episode_seed(3, 7, 0)).seed == episode_seed(3, 7)

"""In-run evaluation of ``l2c up``: a resumed run goes on from its earlier parts' evaluations."""

from __future__ import annotations

import json
from pathlib import Path

from deploy.orchestrate.in_run_eval import UpEvaluator


def write_eval(folder: Path, index: int, env_steps: int, live: float, zero: float) -> None:
    """An evaluation file as ``l2c eval --json-out`` writes it (the fields the run reads)."""
    by_messages = {mode: {"success_rate": rate, "success_rate_ci95_low": 0.0, "success_rate_ci95_high": 1.0,
                          "mean_return": 1.0, "mean_final_distance": 2.0, "mean_length": 3.0, "collision_rate": 0.0}
                   for mode, rate in (("live", live), ("zero", zero))}
    (folder / "eval").mkdir(parents=True, exist_ok=True)
    (folder / "eval" / f"eval-{index:04d}.json").write_text(json.dumps(
        {"env_steps": env_steps, "episodes": 20, "by_messages": by_messages}))


def test_a_fresh_run_starts_with_no_history(tmp_path: Path) -> None:
    evaluator = UpEvaluator(tmp_path, ["uav1", "uav2"], every=5000, episodes=20, seed=1)
    assert evaluator.history == [] and evaluator.next_due == 5000 and evaluator.launched == 0


def test_a_resumed_run_keeps_its_earlier_evaluations_and_numbers_the_next_file_after_them(tmp_path: Path) -> None:
    write_eval(tmp_path, 2, 10_000, 0.5, 0.2)
    write_eval(tmp_path, 1, 5_000, 0.25, 0.1)
    write_eval(tmp_path, 3, 10_000, 0.5, 0.2)  # the same checkpoints evaluated again: one entry
    (tmp_path / "eval" / "eval-0004.json").write_text('{"env_st')  # cut off when its part was killed
    evaluator = UpEvaluator(tmp_path, ["uav1", "uav2"], every=5000, episodes=20, seed=1)
    assert [e["env_step"] for e in evaluator.history] == [5_000, 10_000]
    assert evaluator.history[0]["eval/success_rate"] == 0.25
    assert evaluator.history[1]["eval_zero_messages/success_rate"] == 0.2
    assert evaluator.next_due == 15_000  # not 5,000 again
    assert evaluator.launched == 4  # the next evaluation writes eval-0005.json, overwriting none


def test_a_late_evaluation_does_not_shift_the_later_ones_off_the_grid(tmp_path: Path) -> None:
    write_eval(tmp_path, 1, 10_000, 0.5, 0.2)
    write_eval(tmp_path, 2, 25_000, 0.5, 0.2)  # a resumed part's first kept set past 20,000
    evaluator = UpEvaluator(tmp_path, ["uav1", "uav2"], every=10_000, episodes=20, seed=1)
    assert evaluator.next_due == 30_000  # not 35,000


# ------------------------------------------------------- the team's checkpoints of one step (issue 27)
TEAM = ["uav1", "uav2"]


def up_folder(tmp_path: Path) -> tuple[Path, dict[str, dict]]:
    """An l2c up run folder's config (the vector task) and each agent's learner state, as the roles save them."""
    import contextlib

    from common.device import CPU
    from deploy.build.learn_config import LearnConfig
    from deploy.build.policies import _team
    from simulator.config import SimConfig
    from simulator.env import UrbanSearchEnv

    folder = tmp_path / "run"
    (folder / "checkpoints").mkdir(parents=True)
    (folder / "config.toml").write_text('team = ["uav1", "uav2"]\n\n[sim]\nobservation = "ground_truth"\n')
    with contextlib.closing(UrbanSearchEnv(SimConfig(observation="ground_truth"))) as env:
        _, learners = _team(env, TEAM, LearnConfig(), CPU)
    return folder, {a: learner.state_dict() for a, learner in zip(TEAM, learners, strict=True)}


def agent_saves(folder: Path, learners: dict[str, dict], agent: str, transitions: int, rounds: int) -> None:
    """What an agent's node saves at ``transitions`` after ``rounds`` weight sendings (common.checkpoint)."""
    from common.checkpoint import KEPT_SAVES, CheckpointFile

    CheckpointFile(folder / "checkpoints" / f"agent-{agent}.pt", keep=KEPT_SAVES).save(
        {"learner": learners[agent], "transitions": transitions, "gradients_applied": rounds})


def test_saves_are_kept_by_transitions_the_newest_two_and_the_checkpoint_is_the_newest(tmp_path: Path) -> None:
    from common.checkpoint import CheckpointFile, kept_checkpoints, safe_load

    path = tmp_path / "agent-uav1.pt"
    for step in (200, 400, 600):
        CheckpointFile(path, keep=2).save({"transitions": step, "gradients_applied": step // 200})
    kept = kept_checkpoints(path)
    assert sorted(kept) == [400, 600] and kept[600].name == "agent-uav1@600.pt"
    assert path.samefile(kept[600])  # one file written, under both names: what a resumed agent reads is the newest
    assert CheckpointFile(path, keep=2).load(lambda state: None)["transitions"] == 600
    assert safe_load(kept[400])["gradients_applied"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agent-uav1.pt", "agent-uav1@400.pt", "agent-uav1@600.pt"]
    CheckpointFile(tmp_path / "critic.pt").save({"transitions": 5})  # a role that keeps none
    assert kept_checkpoints(tmp_path / "critic.pt") == {}


def test_an_agent_a_round_ahead_of_the_other_is_evaluated_at_the_newest_step_both_saved(tmp_path: Path) -> None:
    # The failure of issue 27: uav1 had saved step 25,000 and uav2 not yet, and the evaluation refused the pair
    # ("agent checkpoints ... are from different update rounds (uav1 at 25000, uav2 at 20000)").
    import subprocess

    from common.checkpoint import kept_checkpoints
    from deploy.build.policies import load_team, team_checkpoints

    folder, learners = up_folder(tmp_path)
    for step in (15_000, 20_000, 25_000):
        agent_saves(folder, learners, "uav1", step, step // 200)
    for step in (15_000, 20_000):
        agent_saves(folder, learners, "uav2", step, step // 200)
    assert load_team(folder).env_steps == 20_000  # l2c eval RUN: the newest set of one step and one round
    assert {a: s["transitions"] for a, s in team_checkpoints(folder / "checkpoints", TEAM).items()} \
        == {"uav1": 20_000, "uav2": 20_000}

    evaluator = UpEvaluator(folder, TEAM, every=5_000, episodes=1, seed=1)
    evaluator.history = [{"env_step": 20_000, "episodes": 1}]  # evaluated already: 25,000 is due
    assert evaluator.poll(env_steps=25_010) is None and evaluator.process is None  # uav2 has not saved 25,000 yet
    agent_saves(folder, learners, "uav2", 25_000, 125)
    evaluator._last_poll = 0.0
    evaluator.poll(env_steps=25_010)
    assert evaluator.process is not None
    held = folder / "eval" / "team-25000"
    assert (held / "checkpoints" / "agent-uav1@25000.pt").samefile(folder / "checkpoints" / "agent-uav1@25000.pt")
    for step in (30_000, 35_000):  # both agents save on while it runs: their pruning cannot take the held set
        for agent in TEAM:
            agent_saves(folder, learners, agent, step, step // 200)
    assert 25_000 not in kept_checkpoints(folder / "checkpoints" / "agent-uav1.pt")
    assert load_team(folder / "checkpoints" / "agent-uav2@30000.pt").env_steps == 30_000  # a kept save names its step
    try:
        evaluator.process.wait(timeout=300)
    except subprocess.TimeoutExpired:
        evaluator.stop()
        raise
    entry = evaluator.poll(env_steps=35_010)
    assert entry is not None, (folder / "logs" / "eval.log").read_text()[-3000:]
    assert entry["env_step"] == 25_000 and "eval/mean_return" in entry  # step 25,000's set, not the newest files'
    assert not held.exists()


def test_a_set_of_no_common_round_is_refused_by_name(tmp_path: Path) -> None:
    import pytest

    from deploy.build.policies import load_team

    folder, learners = up_folder(tmp_path)
    for step in (30_000, 35_000):
        agent_saves(folder, learners, "uav1", step, step // 200)
    for step in (20_000, 25_000):
        agent_saves(folder, learners, "uav2", step, step // 200)
    with pytest.raises(RuntimeError, match=r"hold no set from one update round .*the newest: updates applied "
                                           r"\{'uav1': 175, 'uav2': 125\} at transitions"):
        load_team(folder)
    assert load_team(folder, require_consistent=False).details["transitions"] == {"uav1": 35_000, "uav2": 25_000}
    agent_saves(folder, learners, "uav2", 30_000, 149)  # one step, but not one round
    with pytest.raises(RuntimeError, match=r"at 30000 transitions updates applied \{'uav1': 150, 'uav2': 149\}"):
        load_team(folder)
    with pytest.raises(FileNotFoundError, match="no checkpoint of step 25000 for every agent"):
        load_team(folder / "checkpoints" / "agent-uav2@25000.pt")  # uav1 keeps 30,000 and 35,000 only


def test_a_run_written_before_saves_were_kept_still_loads_its_newest_pair_of_one_round(tmp_path: Path) -> None:
    from common.checkpoint import save_checkpoint
    from deploy.build.policies import load_team

    folder, learners = up_folder(tmp_path)
    for agent, transitions in (("uav1", 6_055), ("uav2", 6_043)):  # saved on exit, a few steps apart
        save_checkpoint(folder / "checkpoints" / f"agent-{agent}.pt",
                        {"learner": learners[agent], "transitions": transitions, "gradients_applied": 30})
    team = load_team(folder)
    assert team.env_steps == 6_043 and team.details["transitions"] == {"uav1": 6_055, "uav2": 6_043}


def test_an_evaluation_dies_with_the_thread_that_started_it(tmp_path: Path) -> None:
    # PR_SET_PDEATHSIG fires when the thread that forked the child ends (on Linux), so a thread standing in for the
    # supervisor shows what its exit does: the evaluation gets SIGTERM instead of running on, orphaned.
    import signal
    import sys
    import threading

    import pytest

    if not sys.platform.startswith("linux"):
        pytest.skip("PR_SET_PDEATHSIG is Linux's")
    folder, learners = up_folder(tmp_path)
    for agent in TEAM:
        agent_saves(folder, learners, agent, 5_000, 25)
    evaluator = UpEvaluator(folder, TEAM, every=5_000, episodes=200, seed=1)
    supervisor = threading.Thread(target=evaluator.poll, kwargs={"env_steps": 5_010})
    supervisor.start()
    supervisor.join()
    assert evaluator.process is not None
    try:
        assert evaluator.process.wait(timeout=60) == -signal.SIGTERM
    finally:
        evaluator.process.kill()  # only if it still runs: the check failed

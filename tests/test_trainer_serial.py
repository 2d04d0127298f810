"""Serial trainer plumbing: Dict/image observations, message channel, metrics, checkpoints."""

import csv
import json

import numpy as np
import pytest
import torch
from envs.speaker_listener import parallel_env  # tests/ is on sys.path under pytest

from deploy.build.env_adapter import describe_agent
from deploy.build.learn_config import LearnConfig, preset
from deploy.serial.config import SerialConfig, serial_preset
from deploy.serial.trainer import SerialTrainer

torch.set_num_threads(1)


def _cfg(tmp_path, **kw):
    base = dict(env="envs.speaker_listener:parallel_env", env_kwargs="{}",
                total_steps=120, learning_starts=30, eval_every=60, eval_episodes=3,
                run_dir=str(tmp_path), progress=False, checkpoint_every=60, log_every=30,
                encoder_every=2,
                agent=dict(message_size=2, hidden=16, feature_dim=6, conv_channels=4,
                           conv_layers=2, encoder_batch=8, encoder_pretrain_updates=2,
                           encoder_pretrain_step=20, encoder_pretrain_lag=20),
                critic=dict(hidden=16, batch_size=16, replay_capacity=500))
    base.update(kw)
    return serial_preset("paper_td3", **base)


def test_dict_image_env_trains_and_writes_fixed_metric_names(tmp_path):
    cfg = _cfg(tmp_path, env_kwargs=json.dumps({"speaker_image": True}))
    with SerialTrainer(cfg) as tr:
        spk, lst = tr.specs
        assert spk.image_shape == (1, 8, 16) and spk.vector_dim == 1 and spk.action_dim == 0
        assert spk.obs_dim == 1 + 6 + 2 and lst.obs_dim == 2 + 2 and lst.ext_action_dim == 1 + 2
        hist = tr.train()
    assert [h["env_step"] for h in hist] == [60, 120]
    assert tr.agents[0].encoder_updates > 0 and tr.critic.updates == 120 - 30
    assert tr.agents[1].actor_updates == tr.critic.updates // tr.config.train.critic.policy_delay
    with open(tmp_path / "metrics.csv") as f:
        names = {row["name"] for row in csv.DictReader(f)}
    for name in ["train/episode_return", "train/success_rate", "critic/critic_loss", "critic/q_mean",
                 "critic/critic_lr", "agent/listener/actor_lr", "agent/speaker/ae_loss",
                 "agent/speaker/encoder_lr", "agent/listener/noise_std", "eval/success_rate",
                 "eval_zero_messages/success_rate"]:
        assert name in names, name
    assert (tmp_path / "checkpoint.pt").exists()
    with open(tmp_path / "episodes.csv") as f:
        assert len(list(csv.DictReader(f))) == 120 // 6  # the speaker-listener episodes are 6 steps


def test_messages_arrive_one_step_later(tmp_path):
    with SerialTrainer(_cfg(tmp_path)) as tr:
        team, env, spk = tr.team, tr.env, tr.specs[0]
        raw, _ = env.reset(seed=0)
        obs = team.observe(raw, team.received(team.initial_messages()))
        np.testing.assert_array_equal(obs[1][2:], [0.0, 0.0])   # nothing received at t=0
        forced = [np.array([0.25, -0.5], np.float32), np.array([0.0, 0.75, 0.125], np.float32)]
        env_actions, messages = team.split(forced, env.agents)
        raw, *_ = env.step(env_actions)
        nxt = team.observe(raw, team.received(messages))
        np.testing.assert_array_equal(nxt[1][2:], [0.25, -0.5])    # listener hears the speaker
        np.testing.assert_array_equal(nxt[0][spk.vector_dim:], [0.75, 0.125])
        zero = team.observe(raw, team.received(messages, zero=True))
        np.testing.assert_array_equal(zero[1][2:], [0.0, 0.0])


@pytest.mark.parametrize("actors", ["agents", "critic"])
def test_resume_from_checkpoint_continues_bit_identically(tmp_path, actors):
    mode = dict(actors_learn_at=actors, actor_sync_every=7)
    with SerialTrainer(_cfg(tmp_path / "a", eval_every=0, **mode)) as straight:
        straight.train()
    with SerialTrainer(_cfg(tmp_path / "b", eval_every=0, total_steps=60, **mode)) as first:
        first.train()                               # episodes are 6 steps: 60 is a boundary
    with SerialTrainer(_cfg(tmp_path / "b", eval_every=0, resume=True, **mode)) as resumed:
        resumed.train()
    assert resumed.env_step == straight.env_step == 120
    for a, b in zip([*straight.agents, *straight.copies], [*resumed.agents, *resumed.copies], strict=True):
        if a.actor is not None:
            for p, q in zip(a.actor.state_dict().values(), b.actor.state_dict().values(), strict=True):
                torch.testing.assert_close(p, q, rtol=0, atol=0)
    for p, q in zip(straight.critic.qs.parameters(), resumed.critic.qs.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    assert len(straight.replay) == len(resumed.replay)


def test_action_scaling_and_space_parsing():
    from gymnasium import spaces
    io = describe_agent("x", spaces.Box(-5, 5, (3,), np.float32),
                        spaces.Box(np.array([0.0, -2.0]), np.array([10.0, 2.0])))
    np.testing.assert_allclose(io.scale(np.array([-1.0, 1.0])), [0.0, 2.0])
    np.testing.assert_allclose(io.scale(np.array([0.0, 0.0])), [5.0, 0.0])
    with pytest.raises(ValueError):
        describe_agent("y", spaces.Discrete(3), spaces.Box(-1, 1, (1,)))


def test_config_validation_and_presets():
    with pytest.raises(ValueError, match="env_kwargs"):
        SerialConfig(env_kwargs="{not json")
    with pytest.raises(ValueError, match="LearnConfig.updates_per_step"):
        LearnConfig(updates_per_step=0)
    paper = preset("paper")
    assert not paper.critic.twin_q and paper.critic.policy_delay == 1
    assert paper.critic.target_noise_std == 0 and paper.agent.message_noise_std == 0
    assert paper.critic.critic_lr_power < paper.agent.actor_lr_power < paper.agent.encoder_lr_power
    with pytest.raises(ValueError, match="preset"):
        preset("nope")


class _ClosingEnv:
    """A speaker-listener env that records its close()."""

    closed: list[object] = []

    def __init__(self) -> None:
        self.env = parallel_env(speaker_image=True)

    def __getattr__(self, name: str) -> object:
        return getattr(self.env, name)

    def close(self) -> None:
        _ClosingEnv.closed.append(self)
        self.env.close()


def test_the_trainer_closes_its_training_and_evaluation_envs(tmp_path):
    _ClosingEnv.closed = []
    with SerialTrainer(_cfg(tmp_path, total_steps=20, learning_starts=10, eval_every=0), _ClosingEnv) as trainer:
        trainer.train()
        trainer.evaluate(episodes=1)
        made = [trainer.env, trainer.eval_env]
        assert _ClosingEnv.closed == []
    assert sorted(map(id, _ClosingEnv.closed)) == sorted(map(id, made))


def test_serial_env_parses_pettingzoo_api():
    from pettingzoo.test import parallel_api_test
    parallel_api_test(parallel_env(speaker_image=True), num_cycles=20)


def test_train_command_runs_the_serial_trainer(tmp_path, capsys):
    from deploy.cli import train as train_command

    assert train_command.COMMAND.config is SerialConfig
    cfg = _cfg(tmp_path, total_steps=36, eval_every=36, progress=True)   # rich display on
    assert train_command.run(cfg) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["env_steps"] == 36 and "eval/success_rate" in out["last_eval"]


def test_actors_at_the_critic_start_as_the_agents_and_reach_them_every_k_steps(tmp_path):
    """The critic's copies are built from the agents' seeds (the camera agent's autoencoder draws included); the
    agents act with the copies' parameters as the wire carried them at the last sending, and never learn themselves;
    their running statistics, their own, are the copies' (both take in what the agents act on)."""
    from common.schedules import sync_due
    from protocol.codec import wire_rounded

    cfg = _cfg(tmp_path, env_kwargs=json.dumps({"speaker_image": True}), eval_every=0, actors_learn_at="critic",
               actor_sync_every=25, total_steps=80, update_wire_dtype="float16")
    with SerialTrainer(cfg) as tr:
        initial = []
        for agent, copy in zip(tr.agents, tr.copies, strict=True):
            assert copy.encoder is None and copy.image_buffer is None
            np.testing.assert_array_equal(agent.actor_weights(), copy.actor_weights())
            initial.append(agent.actor_weights())
        assert [t for t in range(1, 81) if sync_due(t, 30, 25)] == [30, 55, 80]
        tr.train()  # the last sending: right after the rounds of transition 80
    for agent, copy, before in zip(tr.agents, tr.copies, initial, strict=True):
        if copy.actor is None:
            continue
        assert agent.actor_updates == 0 < copy.actor_updates
        copy.actor_weights()  # folds what it has queued into its statistics
        for mine, sent in zip(agent.actor.parameters(), copy.actor.parameters(), strict=True):
            np.testing.assert_array_equal(mine.detach().numpy(), wire_rounded(sent.detach().numpy(), "float16"))
        for name, mine in agent.actor.norm.state_dict().items():
            torch.testing.assert_close(mine, copy.actor.norm.state_dict()[name], rtol=0, atol=0)
        assert agent.actor.norm.count > 1
        assert not np.array_equal(agent.actor_weights(), before)


def test_agents_acting_with_their_statistics_at_the_sending_keep_them_until_the_next(tmp_path):
    """``acting_statistics="at_sending"``: between two sendings an agent acts with the parameters sent and with its own
    running statistics as they were when the parameters came, exact; what it acts on meanwhile goes into ``own_norm``,
    which from the next sending on is what it acts with."""

    def statistics(norm) -> dict:
        return {name: value.clone() for name, value in norm.state_dict().items()}

    cfg = _cfg(tmp_path, eval_every=0, checkpoint_every=0, actors_learn_at="critic", actor_sync_every=25,
               total_steps=70, update_wire_dtype="float16",
               agent=dict(message_size=2, hidden=16, acting_statistics="at_sending"))
    with SerialTrainer(cfg) as tr:
        acting = [a for a in tr.agents if a.actor is not None]
        at_sending, acted = {}, {}
        while tr.env_step < 70:  # sendings right after the rounds of transitions 30 and 55
            tr.collect_step()
            step = tr.env_step
            if step in (55, 70):  # acted on with the sending of step 30 (then 55) since
                acted[step] = [statistics(a.actor.norm) for a in acting]
            tr.learn_step(step)
            if step in (30, 55):
                at_sending[step] = [statistics(a.own_norm) for a in acting]
    for sending, until in ((30, 55), (55, 70)):
        for mine, then in zip(acted[until], at_sending[sending], strict=True):
            for name in mine:
                torch.testing.assert_close(mine[name], then[name], rtol=0, atol=0)
    for agent in acting:
        assert agent.actor_updates == 0
        assert float(agent.own_norm.count) == pytest.approx(float(at_sending[55][0]["count"]) + 15)  # steps 56-70
    assert float(at_sending[55][0]["count"]) == pytest.approx(float(at_sending[30][0]["count"]) + 25)
    # A checkpoint keeps both: restored, the agent acts with the frozen ones and goes on counting in the running ones.
    with SerialTrainer(cfg) as restored:
        restored.load_state_dict(tr.state_dict())
    for mine, theirs in zip([a for a in restored.agents if a.actor is not None], acting, strict=True):
        assert mine.own_norm is not None
        for name, value in theirs.own_norm.state_dict().items():
            torch.testing.assert_close(mine.own_norm.state_dict()[name], value, rtol=0, atol=0)
        for name, value in theirs.actor.norm.state_dict().items():
            torch.testing.assert_close(mine.actor.norm.state_dict()[name], value, rtol=0, atol=0)


def test_actors_at_the_critic_with_weights_every_transition_as_float32_are_the_papers_round(tmp_path):
    """With weights sent after every transition, unrounded, the actors at the critic learn exactly what the paper's
    round teaches the agents' own actors: same actions stored, same actor and critic parameters, bit for bit. So
    whatever the actors at the critic learn differently comes from the lag and the rounding alone."""
    runs = {}
    for mode in ("agents", "critic"):
        cfg = _cfg(tmp_path / mode, eval_every=0, checkpoint_every=0, total_steps=150, actors_learn_at=mode,
                   actor_sync_every=1, update_wire_dtype="float32")
        with SerialTrainer(cfg) as trainer:
            trainer.train()
        runs[mode] = trainer
    paper, at_critic = runs["agents"], runs["critic"]
    for agent, copy in zip(paper.agents, at_critic.copies, strict=True):
        if agent.actor is None:
            continue
        assert agent.actor.norm is not None and agent.actor_updates == copy.actor_updates > 0
        np.testing.assert_array_equal(agent.actor_weights(), copy.actor_weights())
    for mine, theirs in zip(paper.critic.state_dict().values(), at_critic.critic.state_dict().values(), strict=True):
        torch.testing.assert_close(mine, theirs, rtol=0, atol=0)
    for mine, theirs in zip(paper.replay.actions, at_critic.replay.actions, strict=True):
        np.testing.assert_array_equal(mine, theirs)


def test_the_city_tasks_episodes_say_why_they_ended(tmp_path):
    """episodes.csv's reason column, as l2c up's says it (success, collision, ...), from the serial trainer too."""
    env_kwargs = json.dumps({"observation": "ground_truth", "max_episode_steps": 40})
    cfg = _cfg(tmp_path, env="simulator:parallel_env", env_kwargs=env_kwargs, total_steps=200,
               learning_starts=1000, eval_every=0, checkpoint_every=0)
    with SerialTrainer(cfg) as tr:
        tr.train()
    with open(tmp_path / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) >= 200 // 40
    assert all(row["reason"] in {"success", "too_far", "collision", "time_limit"} for row in rows), rows
    assert all((row["reason"] == "success") == (row["success"] == "1") for row in rows)

"""Presets are files (deploy/build/presets/*.toml) that every command loads into its train section with --preset."""

from __future__ import annotations

import pytest

from deploy.build import presets
from deploy.build.learn_config import LearnConfig, preset
from deploy.cli import command_config
from deploy.orchestrate.up_config import UpConfig
from deploy.serial.config import SerialConfig


def test_paper_td3_preset_file_is_the_dataclass_defaults() -> None:
    assert presets.names() == ["default", "paper", "paper_td3"]
    assert preset("paper_td3") == LearnConfig()


def test_the_commands_default_preset_is_paper_td3_with_the_settings_its_figures_were_measured_with() -> None:
    """bench/results/archive/learn_vector.md ("A code that stands still") ran paper_td3 (then called default) with
    these flags; the preset (then called lean) is exactly that, with its encoder's burst started at env step 750 on a
    thread and taken at 1,000 (bench/results/headline.md)."""
    assert presets.COMMANDS_DEFAULT == "default"
    measured = preset("paper_td3", actors_learn_at="critic", actor_sync_every=200, update_wire_dtype="float16",
                      agent=dict(acting_statistics="at_sending", message_reconstruction=10.0, message_q_weight=0.0,
                                 message_noise_std=0.0, message_noise_std_final=0.0, encoder_pretrain_step=750,
                                 encoder_pretrain_lag=250),
                      critic=dict(relabel_messages=True))
    assert preset("default") == measured
    assert preset() == measured
    assert preset("default", agent=dict(hidden=64)).agent.message_q_weight == 0.0  # overrides update, not replace


@pytest.mark.parametrize("command", ["train", "up", "agent", "critic"])
def test_an_old_or_unknown_preset_name_is_refused_with_the_names_there_are(command: str, capsys) -> None:
    for name, says in (("lean", "preset 'lean' is now called 'default'"), ("nope", "preset 'nope' does not exist")):
        with pytest.raises(SystemExit):
            command_config([command, "--preset", name])
        err = capsys.readouterr().err
        assert says in err and "choose one of default, paper, paper_td3" in err


@pytest.mark.parametrize("command", ["train", "up", "agent", "critic"])
def test_without_a_preset_every_command_gets_the_default_one_and_its_help_says_so(command: str, capsys) -> None:
    def train_config(argv: list[str]) -> LearnConfig:
        return command_config([command, *argv])[1].train

    assert train_config([]) == preset("default")
    assert train_config(["--preset", "paper_td3"]) == LearnConfig()
    assert train_config(["--train-actor-sync-every", "500"]).actor_sync_every == 500  # a flag still goes on top
    assert train_config(["--preset", "paper_td3", "--train-actors-learn-at", "critic"]).critic.relabel_messages is False
    with pytest.raises(SystemExit):  # the paper's round is not the default preset with one flag changed: say so
        command_config([command, "--train-actors-learn-at", "agents"])
    assert "--preset paper_td3" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        command_config([command, "--help"])
    shown = " ".join(capsys.readouterr().out.split())
    assert "(default: default)" in shown and "(default: 'critic')" in shown and "(default: 'agents')" not in shown


def test_a_preset_based_on_itself_is_refused_even_through_another(tmp_path, monkeypatch) -> None:
    (tmp_path / "loop.toml").write_text('base = "loop"\n')
    (tmp_path / "a.toml").write_text('base = "b"\n')
    (tmp_path / "b.toml").write_text('base = "a"\n')
    monkeypatch.setattr(presets, "FOLDER", tmp_path)
    with pytest.raises(ValueError, match="is its own base"):
        presets.values("loop")
    with pytest.raises(ValueError, match="a -> b -> a"):
        presets.values("a")


def test_paper_preset_is_the_plain_algorithm() -> None:
    p = preset("paper", seed=7)
    assert (p.critic.twin_q, p.critic.target_noise_std, p.critic.policy_delay, p.critic.gamma) == (False, 0.0, 1, 0.99)
    assert (p.agent.message_noise_std, p.encoder_every, p.seed) == (0.0, 1, 7)
    with pytest.raises(ValueError, match="does not exist"):
        preset("nope")


@pytest.mark.parametrize("command", ["train", "up"])
def test_preset_flag_sits_under_the_flags(command: str) -> None:
    argv = [command, "--preset", "paper", "--train-critic-gamma", "0.9"]
    config = command_config(argv)[1]
    assert isinstance(config, SerialConfig | UpConfig)
    assert config.train.critic.twin_q is False and config.train.critic.gamma == 0.9   # the preset, then the flag


def test_sweep_runs_seeds_x_presets_resumably_and_aggregates(tmp_path, capsys) -> None:
    import json

    from deploy.cli import main

    argv = ["sweep", "--preset", "default", "paper", "--seeds", "0", "1", "--out", str(tmp_path), "--name", "tiny",
            "--env", "envs.speaker_listener:parallel_env", "--total-steps", "40",
            "--train-learning-starts", "20", "--eval-every", "20", "--eval-episodes", "3",
            "--train-agent-hidden", "16", "--train-critic-hidden", "16", "--train-critic-batch-size", "8",
            "--train-critic-replay-capacity", "300", "--checkpoint-every", "0"]
    assert main(argv) == 0
    result = json.loads((tmp_path / "tiny.json").read_text())
    assert set(result["configs"]) == {"default", "paper"} and result["metric"] == "success_rate"
    for c in result["configs"].values():
        assert c["eval"]["steps"] == [20, 40] and len(c["eval"]["per_seed"]) == 2
        assert c["final"]["ci95_low"] <= c["final"]["mean"] <= c["final"]["ci95_high"]
        assert c["final"]["pooled_episodes"] == 6
    assert (tmp_path / "tiny.png").exists() and "| paper |" in (tmp_path / "tiny.md").read_text()
    config = json.loads(json.dumps(result["train_overrides"]))
    assert config["total_steps"] == 40 and config["agent"] == {"hidden": 16} and "run_dir" not in config
    saved = (tmp_path / "runs" / "default_s1" / "config.toml").read_text()
    assert "seed = 1" in saved and "relabel_messages = true" in saved  # the preset, the seed, under [train]
    capsys.readouterr()
    assert main(argv) == 0   # everything finished: nothing is trained again
    assert capsys.readouterr().out.count("finished already") == 4

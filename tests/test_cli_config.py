"""The l2c command line: help for every flag, clear errors, TOML files, saved configs."""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from older_files import written_before_the_later_task_fields

from deploy import cli
from deploy.config import ConfigError, add_arguments, build, dump_toml, field_docs, from_args, load_toml, save


@dataclass
class Inner:
    """A nested section."""

    rate: float = 0.5
    """Step size."""


@dataclass
class Example:
    """A config like every role's."""

    name: str = "run"
    """Run name."""
    steps: int = 10
    """How many steps."""
    fast: bool = False
    """Go fast."""
    endpoints: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:0"])
    """Where to listen."""
    limit: int | None = None
    """Optional cap."""
    inner: Inner = field(default_factory=Inner)
    """Nested settings."""

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")


def parse(argv: list[str]) -> Example:
    parser = argparse.ArgumentParser()
    parser.add_argument("--config")
    add_arguments(parser, Example)
    return from_args(Example, parser.parse_args(argv))


def test_docstrings_become_help() -> None:
    assert field_docs(Example)["steps"] == "How many steps."
    parser = argparse.ArgumentParser()
    add_arguments(parser, Example)
    text = parser.format_help()
    for flag in ("--name", "--steps", "--fast", "--no-fast", "--endpoints", "--limit", "--inner-rate"):
        assert flag in text
    assert "How many steps. (default: 10)" in " ".join(text.split())


def test_flags_override_file_overrides_defaults(tmp_path: Path) -> None:
    assert parse([]) == Example()
    path = tmp_path / "c.toml"
    path.write_text('steps = 20\nname = "file"\n[inner]\nrate = 2\n')
    config = parse(["--config", str(path), "--steps", "30", "--fast", "--endpoints", "a/b", "c/d"])
    assert (config.name, config.steps, config.fast, config.inner.rate) == ("file", 30, True, 2.0)
    assert config.endpoints == ["a/b", "c/d"]


def test_saved_config_loads_back_identically(tmp_path: Path) -> None:
    config = Example(name="x", steps=3, fast=True, limit=None, inner=Inner(rate=0.25))
    path = save(config, tmp_path / "run" / "config.toml")
    assert build(Example, load_toml(path)) == config
    assert "[inner]" in dump_toml(config)


def test_bad_values_and_unknown_keys_are_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="steps must be >= 1"):
        parse(["--steps", "0"])
    path = tmp_path / "c.toml"
    path.write_text("stepz = 3\n")
    with pytest.raises(ConfigError, match="stepz"):
        parse(["--config", str(path)])
    path.write_text('steps = "many"\n')
    with pytest.raises(ConfigError, match="steps must be int"):
        parse(["--config", str(path)])
    path.write_text("steps = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        parse(["--config", str(path)])
    with pytest.raises(ConfigError, match="does not exist"):
        parse(["--config", str(tmp_path / "missing.toml")])


def run_l2c(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "deploy.cli", *args], capture_output=True, text=True, timeout=120)


def test_cli_unknown_flag_and_bad_value_fail_with_a_message() -> None:
    result = run_l2c("smoke", "--bogus", "1")
    assert result.returncode == 2 and "--bogus" in result.stderr
    result = run_l2c("smoke", "--steps", "0")
    assert result.returncode == 2 and "steps must be >= 1" in result.stderr
    result = run_l2c("smoke", "--steps", "many")
    assert result.returncode == 2 and "--steps" in result.stderr


@pytest.mark.parametrize("command", sorted(cli.SUBCOMMANDS))
def test_every_subcommand_documents_every_flag(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        cli.main([command, "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    docs = field_docs(cli.load_command(command).config)
    assert docs, "the Config dataclass has no field docstrings"
    for flag_doc in docs.values():
        assert flag_doc.split()[0] in text


@pytest.mark.parametrize("argv", [["--help"], *([name, "--help"] for name in sorted(cli.SUBCOMMANDS))])
def test_help_of_l2c_and_of_every_command_prints_through_the_installed_entry_point(argv: list[str]) -> None:
    # The entry point users run, in its own process: `l2c --help` once crashed on a literal % in a summary.
    result = subprocess.run([str(Path(sys.executable).parent / "l2c"), *argv], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("usage: l2c") and "Traceback" not in result.stderr
    if argv == ["--help"]:
        assert all(name in result.stdout for name in cli.SUBCOMMANDS)


def test_smoke_command_exchanges_every_type() -> None:
    result = run_l2c("smoke", "--steps", "2")
    assert result.returncode == 0, result.stderr
    assert '"failures": 0' in result.stdout and '"counts_match": true' in result.stdout


@dataclass
class WithFactory:
    """A section whose default differs from its class's defaults."""

    inner: Inner = field(default_factory=lambda: Inner(rate=9.0))
    """Nested settings."""
    other: int = 1
    """Something else."""


def test_a_section_keeps_its_factory_defaults_when_one_of_its_keys_is_set() -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser, WithFactory)
    assert "(default: 9.0)" in parser.format_help()
    assert build(WithFactory, {"other": 2}).inner.rate == 9.0
    assert build(WithFactory, {"inner": {}}).inner.rate == 9.0


def test_role_bus_defaults_survive_a_partial_override() -> None:
    from deploy.build.role_config import HUB_ENDPOINT, AgentRunConfig

    config = build(AgentRunConfig, {"bus": {"listen": ["tcp/127.0.0.1:9999"]}})
    assert config.bus.connect == [HUB_ENDPOINT] and config.bus.listen == ["tcp/127.0.0.1:9999"]


@pytest.mark.parametrize("command", sorted(cli.SUBCOMMANDS))
def test_every_subcommand_config_builds_with_defaults_and_empty_sections(command: str) -> None:
    import dataclasses

    config_class = cli.load_command(command).config
    config = build(config_class, {})
    sections = {f.name: {} for f in dataclasses.fields(config) if dataclasses.is_dataclass(getattr(config, f.name))}
    assert build(config_class, sections) is not None
    assert build(config_class, tomllib.loads(dump_toml(config))) is not None  # saved configs load back


def test_a_preset_flag_derives_the_values_its_class_derives(tmp_path: Path) -> None:
    # The first wave's `l2c up --sim-preset paper` ran at the default image sizes: the section's default
    # instance had its sizes derived already, and they were merged under the preset flag.
    from deploy.orchestrate.role_plan import role_configs
    from deploy.orchestrate.up_config import UpConfig
    from simulator.node import SimNodeConfig

    argv = ["up", "--sim-preset", "paper", "--run", "paper-sizes"]
    args = cli.build_parser(argv).parse_args(argv)
    up = from_args(UpConfig, argparse.Namespace(**{k: v for k, v in vars(args).items() if "." in k or k == "run"}))
    assert (up.sim.front_height, up.sim.front_width, up.sim.top_height, up.sim.top_width) == (100, 200, 200, 200)
    sim_role = role_configs(up, tmp_path).roles["sim"]
    (tmp_path / "sim.toml").write_text(dump_toml(sim_role))
    written = build(SimNodeConfig, load_toml(tmp_path / "sim.toml"))  # what the simulator process reads
    assert (written.sim.front_width, written.sim.top_height) == (200, 200)
    assert build(UpConfig, {"sim": {"preset": "paper", "top_height": 150}}).sim.top_height == 150  # set wins
    assert build(UpConfig, {"train": {"seed": 3}}).train.seed == 3


def test_up_has_no_serial_run_fields(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # l2c up's train section is the learning settings alone: the serial run's fields are not flags or keys there
    with pytest.raises(SystemExit) as info:
        cli.main(["up", "--train-total-steps", "5", "--run", "x", "--runs-dir", str(tmp_path)])
    assert info.value.code == 2 and "unrecognized arguments: --train-total-steps 5" in capsys.readouterr().err
    (tmp_path / "up.toml").write_text("[train]\nprogress = false\n")
    with pytest.raises(SystemExit) as info:
        cli.main(["up", "--config", str(tmp_path / "up.toml"), "--run", "x", "--runs-dir", str(tmp_path)])
    assert info.value.code == 2 and "unknown config key(s) train.progress" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["up", "--help"])
    help_text = capsys.readouterr().out
    assert "--train-total-steps" not in help_text and "--train-seed" in help_text and "--eval-seed" in help_text
    assert not (tmp_path / "x").exists()  # refused before anything started


def test_train_takes_the_learning_settings_as_train_flags_and_the_runs_as_its_own() -> None:
    config = cli.command_config(["train", "--train-agent-hidden", "64", "--total-steps", "3000"])[1]
    assert (config.train.agent.hidden, config.total_steps) == (64, 3000)
    with pytest.raises(SystemExit):
        cli.command_config(["train", "--agent-hidden", "64"])  # the flat flags of before the split


def test_an_up_run_folder_written_before_the_split_still_loads(tmp_path: Path) -> None:
    from deploy.orchestrate.up_config import UpConfig, saved_up_config

    text = dump_toml(UpConfig(run="old", steps=9))
    assert text.count("\neval_seed = 1000000\n") == 1 and text.count("\n[train]\n") == 1
    old = text.replace("\neval_seed = 1000000\n", "\n").replace("\n[train]\n", "\n[train]\n" + SERIAL_FIELDS_OF_THEN)
    assert tomllib.loads(old)["train"]["total_steps"] == 100_000 and "eval_seed" not in tomllib.loads(old)
    (tmp_path / "config.toml").write_text(old)
    assert saved_up_config(tmp_path / "config.toml") == UpConfig(run="old", steps=9, eval_seed=77)


def test_an_up_team_run_saved_before_the_seekers_shared_positions_keeps_its_task(tmp_path: Path) -> None:
    from deploy.orchestrate.up_config import UpConfig, saved_up_config
    from simulator.config import SimConfig

    team = UpConfig(run="old", sim=SimConfig(seekers=2, observers=2))
    text = dump_toml(team)
    old = written_before_the_later_task_fields(text)
    assert "seekers_see_seekers" not in old and "progress_distance" not in old
    (tmp_path / "config.toml").write_text(old)
    sim = saved_up_config(tmp_path / "config.toml").sim
    assert (sim.seekers, sim.seekers_see_seekers, sim.progress_distance) == (2, False, "closest")
    (tmp_path / "config.toml").write_text(text)  # a run saved since: its own settings
    assert saved_up_config(tmp_path / "config.toml") == team


SERIAL_FIELDS_OF_THEN = ('env = "simulator:parallel_env"\nenv_kwargs = "{}"\ntotal_steps = 100000\neval_every = 5000\n'
                         'eval_episodes = 100\neval_seed = 77\neval_zero_messages = true\nlog_every = 1000\n'
                         'run_dir = "runs/train"\ncheckpoint_every = 25000\nresume = false\nprogress = true\n')
"""The serial run's fields the flat TrainConfig of files written before 2026-12-20 held beside the learning ones."""


def test_the_pre_split_run_fields_are_the_serial_runs() -> None:
    import dataclasses

    from deploy.build.learn_config import PRE_SPLIT_RUN_FIELDS, SERIAL_FIELDS_ADDED_SINCE_THE_SPLIT
    from deploy.serial.config import SerialConfig

    # every field a flat file of then held, and only those; a serial field added since is named there (no file of
    # then has it, so the split needs no rule for it)
    added_since = SERIAL_FIELDS_ADDED_SINCE_THE_SPLIT
    assert PRE_SPLIT_RUN_FIELDS == {f.name for f in dataclasses.fields(SerialConfig)} - {"train"} - added_since
    assert PRE_SPLIT_RUN_FIELDS == set(tomllib.loads(SERIAL_FIELDS_OF_THEN))


@pytest.mark.parametrize("role", ["agent", "critic"])
def test_a_role_file_written_before_the_split_still_reads(tmp_path: Path, role: str, capsys) -> None:
    from deploy.build.learn_config import LearnConfig
    from deploy.build.role_config import AgentRunConfig, CriticRunConfig

    # l2c up wrote roles/<role>.toml with the flat TrainConfig in [train]: the serial fields are dropped
    made = (AgentRunConfig if role == "agent" else CriticRunConfig)(run="old", train=LearnConfig(seed=5))
    old = dump_toml(made).replace("\n[train]\n", "\n[train]\n" + SERIAL_FIELDS_OF_THEN)
    assert tomllib.loads(old)["train"]["total_steps"] == 100_000
    (tmp_path / f"{role}.toml").write_text(old)
    assert cli.command_config([role, "--config", str(tmp_path / f"{role}.toml")])[1] == made
    # a hand-written [train] with a serial field is no such file: still refused by name
    (tmp_path / "mine.toml").write_text("[train]\nprogress = false\n")
    with pytest.raises(SystemExit):
        cli.command_config([role, "--config", str(tmp_path / "mine.toml")])
    assert "unknown config key(s) train.progress" in capsys.readouterr().err


def test_a_train_config_written_before_the_split_still_reads(tmp_path: Path) -> None:
    from deploy.build.learn_config import SERIAL_FIELDS_ADDED_SINCE_THE_SPLIT, LearnConfig
    from deploy.serial.config import SerialConfig

    # l2c train wrote the flat TrainConfig: the run's and the learning fields side by side, [agent] and [critic]
    made = SerialConfig(total_steps=77, eval_seed=9, run_dir=str(tmp_path / "run"), train=LearnConfig(seed=5))
    text = dump_toml(made)
    flat = text.replace("\n[train]\n", "\n").replace("[train.agent]", "[agent]").replace("[train.critic]", "[critic]")
    for name in SERIAL_FIELDS_ADDED_SINCE_THE_SPLIT:  # no file of then has them
        flat = re.sub(rf"^{name} = .*\n", "", flat, flags=re.M)
    assert "train" not in tomllib.loads(flat) and tomllib.loads(flat)["seed"] == 5
    (tmp_path / "config.toml").write_text(flat)
    assert cli.command_config(["train", "--config", str(tmp_path / "config.toml")])[1] == made
    (tmp_path / "now.toml").write_text(text)  # and one written now reads as it is
    assert cli.command_config(["train", "--config", str(tmp_path / "now.toml")])[1] == made

"""``--device cpu|cuda|auto``: the learners compute on the device, everything they hand out is CPU.

The cuda cases skip cleanly on a machine without a GPU; the cpu cases run the same code everywhere.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from common.checkpoint import safe_load
from common.device import CPU, DeviceUnavailable, resolve_device
from deploy.build.learn_config import LearnConfig
from deploy.serial.config import SerialConfig, serial_preset
from deploy.serial.trainer import SerialTrainer

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
DEVICES = ["cpu", pytest.param("cuda", marks=CUDA)]


def _tensors(tree: object) -> list[torch.Tensor]:
    if isinstance(tree, torch.Tensor):
        return [tree]
    if isinstance(tree, dict):
        return [t for v in tree.values() for t in _tensors(v)]
    if isinstance(tree, list | tuple):
        return [t for v in tree for t in _tensors(v)]
    return []


def _config(run_dir: Path, device: str, **overrides: object) -> SerialConfig:
    """The speaker-listener task with a camera on the speaker: both learners and an encoder, small."""
    base = dict(env="envs.speaker_listener:parallel_env", env_kwargs=json.dumps({"speaker_image": True}),
                total_steps=40, learning_starts=10, eval_every=0, run_dir=str(run_dir), progress=False,
                checkpoint_every=0, log_every=20, encoder_every=2, device=device,
                agent=dict(message_size=2, hidden=16, feature_dim=6, conv_channels=4, conv_layers=2, encoder_batch=8,
                           encoder_pretrain_updates=2, encoder_pretrain_step=12,
                           encoder_pretrain_lag=0),
                critic=dict(hidden=16, batch_size=16, replay_capacity=500))
    base.update(overrides)
    return serial_preset("paper_td3", **base)


@pytest.fixture
def no_gpu(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


# ------------------------------------------------------------------ the flag
def test_cpu_is_the_default_and_auto_takes_the_cpu_without_a_gpu(no_gpu: None) -> None:
    assert LearnConfig().device == "cpu"
    assert resolve_device("cpu") == resolve_device("auto") == CPU
    with pytest.raises(ValueError, match=r"LearnConfig.device='gpu'"):
        LearnConfig(device="gpu")


def test_cuda_without_a_gpu_is_one_error_that_names_the_flag(no_gpu: None, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    from common.checkpoint import FATAL_EXIT
    from deploy.build.role_config import AgentRunConfig, CriticRunConfig
    from deploy.cli import main
    from deploy.cli.agent import run as run_agent
    from deploy.cli.critic import run as run_critic
    from deploy.cli.up import run as run_up
    from deploy.orchestrate.up_config import UpConfig

    with pytest.raises(DeviceUnavailable, match=r"--train-device cuda: no CUDA device"):
        resolve_device("cuda", "--train-device")
    assert main(["train", "--train-device", "cuda", "--run-dir", str(tmp_path / "train")]) == 2
    err = capsys.readouterr().err
    assert "l2c train: error: --train-device cuda: no CUDA device" in err and "Traceback" not in err
    assert main(["eval", str(tmp_path / "nothing"), "--device", "cuda"]) == 2
    assert "l2c eval: error: --device cuda" in capsys.readouterr().err
    # Roles exit with the code l2c up never restarts, before they join the bus.
    cuda = LearnConfig(device="cuda")
    assert run_agent(AgentRunConfig(train=cuda)) == FATAL_EXIT
    assert run_critic(CriticRunConfig(train=cuda)) == FATAL_EXIT
    # l2c up refuses before it makes a run folder or starts a role.
    assert run_up(UpConfig(run="gpu", runs_dir=str(tmp_path), train=cuda)) == 2
    assert not (tmp_path / "gpu").exists()
    with pytest.raises(SystemExit):
        main(["train", "--train-device", "gpu"])  # not one of the choices


def test_a_resumed_up_run_may_change_its_device_and_nothing_else(tmp_path: Path) -> None:
    from deploy.config import save
    from deploy.orchestrate.up_config import UpConfig, resolve

    save(UpConfig(run="r", runs_dir=str(tmp_path), checkpoint_every=7, train=LearnConfig(device="cuda", seed=4)),
         tmp_path / "r" / "config.toml")
    given = {"run", "runs_dir", "resume", "train.device", "train.torch_threads"}
    asked = UpConfig(run="r", runs_dir=str(tmp_path), resume=True, train=LearnConfig(device="cpu", torch_threads=2))
    resumed = resolve(asked, given)
    assert (resumed.train.device, resumed.train.torch_threads) == ("cpu", 2)
    assert (resumed.checkpoint_every, resumed.train.seed) == (7, 4)  # the saved run's


# --------------------------------------------------------------- on the device
@pytest.mark.parametrize("device", DEVICES)
def test_serial_training_on_the_device_checkpoints_in_cpu_tensors_that_load_on_the_cpu(tmp_path: Path,
                                                                                       device: str) -> None:
    from deploy.build.policies import load_team
    from deploy.report import evaluation

    trainer = SerialTrainer(_config(tmp_path, device))
    trainer.train()
    speaker, listener = trainer.agents
    assert trainer.critic.updates == 30 and listener.actor_updates > 0 and speaker.encoder_updates > 2
    on = {p.device.type for p in [*trainer.critic.qs.parameters(), *listener.actor.parameters(),
                                  *speaker.encoder.parameters(), *speaker.decoder.parameters()]}
    assert on == {device}
    state = safe_load(tmp_path / "checkpoint.pt")
    assert {t.device.type for t in _tensors(state)} == {"cpu"}

    # A CPU-only process resumes the run exactly where the device left it...
    again = SerialTrainer(_config(tmp_path, "cpu", resume=True))
    again.load_checkpoint()
    for mine, theirs in zip(again.critic.qs.parameters(), trainer.critic.qs.parameters(), strict=True):
        torch.testing.assert_close(mine, theirs.cpu(), rtol=0, atol=0)
    for mine, theirs in zip(again.agents[0].encoder.parameters(), speaker.encoder.parameters(), strict=True):
        torch.testing.assert_close(mine, theirs.cpu(), rtol=0, atol=0)
    # ... and evaluates it (l2c eval's loader, on the CPU).
    team = load_team(tmp_path / "checkpoint.pt", device=CPU)
    results = evaluation.evaluate(team.make_env(), team.policy, evaluation.evaluation_seeds(0, 2))
    assert len(results) == 2


@pytest.mark.parametrize("device", DEVICES)
def test_an_update_round_and_an_encoder_step_on_the_device_match_the_cpu(tmp_path: Path, device: str) -> None:
    reference = SerialTrainer(_config(tmp_path / "cpu", "cpu", learning_starts=1000))
    for _ in range(30):  # warm-up only: the replay and the image buffer fill, nothing learns yet
        reference.collect_step()
    moved = SerialTrainer(_config(tmp_path / "dev", device, learning_starts=1000))
    moved.load_state_dict(reference.state_dict())  # CPU state into learners on the device
    for trainer in (reference, moved):
        trainer.rng = np.random.default_rng(5)
        for ag in trainer.agents:
            ag.rng = np.random.default_rng(6)
        for _ in range(2):  # the second round has the actor round (policy delay 2)
            metrics = trainer.update_round()
        trainer.agents[0].encoder_step()
    assert "agent/listener/actor_grad_norm" in metrics
    pairs = [(reference.critic.qs, moved.critic.qs), (reference.agents[1].actor, moved.agents[1].actor),
             (reference.agents[1].target_actor, moved.agents[1].target_actor),
             (reference.agents[0].encoder, moved.agents[0].encoder)]
    for cpu_net, device_net in pairs:
        for mine, theirs in zip(cpu_net.parameters(), device_net.parameters(), strict=True):
            assert theirs.device.type == device
            torch.testing.assert_close(theirs.cpu(), mine, rtol=1e-4, atol=1e-5)
    obs = np.zeros(moved.specs[1].obs_dim, np.float32)
    action = moved.agents[1].act(obs, explore=False)
    assert isinstance(action, np.ndarray)
    np.testing.assert_allclose(action, reference.agents[1].act(obs, explore=False), rtol=1e-4, atol=1e-5)

"""Through ``l2c up``, from the cameras: an agent's encoder pre-training burst no longer stalls its peers.

The burst here is long enough (40 updates of 32 images of 96x96, several seconds) that done at once it
outlasts the peers' wait for a message (a quarter of ``--timeout-s`` 8, so 2 s), which then step without it:
zeros, marked unheard, and the critic leaves those transitions out. On its thread, paced over the lag, a step
waits at most for a quarter of an update. The run must record no unheard message and no skipped transition,
and the agents must have taken the trained encoder. It also checks what an agent process holds: no
torch._dynamo (``common.optim``), and resident memory within a loose bound of a bare torch import, while the burst
runs and once its encoder is taken (its working memory is handed back then). The whole batch of 32 at once made
UAV 2's agent peak ~200 MB above the bare import, in parts of 8 (``AgentConfig.encoder_micro_batch``) ~100 MB."""

from __future__ import annotations

import csv
import subprocess
import sys
import threading
import time
from pathlib import Path

from common.memory import rss_mb
from protocol.ports import free_port

BURST = ["--train-agent-encoder-pretrain-step", "30", "--train-agent-encoder-pretrain-updates", "40",
         "--train-agent-encoder-pretrain-lag", "160"]
SMALL = ["--train-learning-starts", "20", "--train-critic-batch-size", "16", "--train-critic-replay-capacity", "2000",
         "--train-agent-hidden", "32", "--train-critic-hidden", "32", "--status-every-s", "5", "--eval-every", "0",
         "--sim-max-episode-steps", "40", "--timeout-s", "8"]
STEPS = 220


def _agent_pids(run_dir: Path) -> list[int]:
    """This run's agent processes (their role files are in its folder)."""
    out = subprocess.run(["pgrep", "-f", f"deploy.cli agent --config {run_dir}/roles/"], capture_output=True,
                         text=True)
    return [int(p) for p in out.stdout.split()]


def _bare_torch_rss_mb() -> float:
    code = "import torch, zenoh, numpy; from common.memory import rss_mb; print(rss_mb())"
    return float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                                cwd=Path(__file__).resolve().parents[1]).stdout)


def test_burst_on_a_thread_leaves_no_message_unheard(tmp_path: Path) -> None:
    command = [sys.executable, "-m", "deploy.cli", "up", "--run", "burst", "--runs-dir", str(tmp_path), "--port",
               str(free_port()), "--steps", str(STEPS), *SMALL, *BURST]
    peak: dict[int, float] = {}
    last: dict[int, float] = {}  # each agent's latest sample: past the burst once the run ends
    done = threading.Event()

    def sample() -> None:  # the agents' resident memory, every half second, through the run
        while not done.wait(0.5):
            for pid in _agent_pids(tmp_path / "burst"):
                mb = rss_mb(pid)
                if mb is not None:
                    peak[pid] = max(peak.get(pid, 0.0), mb)
                    last[pid] = mb

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    start = time.monotonic()
    try:
        finished = subprocess.run(command, capture_output=True, text=True, timeout=400)
    finally:
        done.set()
        sampler.join()
    assert finished.returncode == 0, finished.stderr[-3000:]
    rows = list(csv.DictReader(open(tmp_path / "burst" / "metrics.csv", newline="")))
    metrics = {row["name"]: float(row["value"]) for row in rows}
    for agent in ("uav1", "uav2"):
        took = time.monotonic() - start
        assert metrics[f"agent/{agent}/message_timeouts"] == 0, f"{agent} stepped on zeros (run of {took:.0f} s)"
        assert f"agent/{agent}/pretrain_ae_loss" in metrics, f"{agent} never took its pre-trained encoder"
    assert metrics["critic/unheard_skipped"] == 0
    assert "no message of step" not in (tmp_path / "burst" / "logs" / "agent-uav1.log").read_text()
    # Loose and machine-independent: a bare torch + zenoh import, plus what an agent keeps on top of it (networks,
    # a bus session, torch's code as it is first run: ~65 MB after the burst here) and, during the burst, its
    # images and working memory. torch.optim's torch._dynamo alone was ~70 MB, a 10,000-image buffer of UAV 2's
    # views 276 MB, the burst's working memory kept by malloc ~120 MB, the whole batch at once ~100 MB more.
    bound = _bare_torch_rss_mb() + 150
    memory = {"after the burst": last, "peak": peak, "bound": bound}
    assert len(last) == 2 and max(last.values()) < bound, memory
    assert max(peak.values()) < bound, memory


def test_agent_process_imports_neither_dynamo_nor_mujoco() -> None:
    code = ("import sys\n"
            "import numpy as np\n"
            "import deploy.cli.agent\n"
            "from agents.learner import AgentLearner\n"
            "from deploy.build.learn_config import preset\n"
            "from protocol.layout import AgentLayout\n"
            "config = preset('default').agent\n"
            "layout = AgentLayout(name='uav2', vector_dim=0, image_shape=(3, 32, 32), action_dim=0, received_dim=4,"
            " message_dim=4, feature_dim=8)\n"
            "config.feature_dim = 8\n"
            "learner = AgentLearner(layout, config)\n"
            "learner.observe_image(np.zeros((3, 32, 32), np.uint8)); learner.encoder_step()\n"
            "print(sorted(m for m in ('torch._dynamo', 'sympy', 'mujoco') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout

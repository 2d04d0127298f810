"""The run folder is its user's alone (issue 31, finding 9): ``l2c up`` makes it 700, and what the supervisor and
its roles write there is 600, a resumed older run's files included."""

from __future__ import annotations

import os
import stat
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from common.checkpoint import save_checkpoint
from deploy.config import save
from deploy.orchestrate.supervisor import PRIVATE_UMASK, RoleProcess, Supervisor, private_run_folder
from deploy.orchestrate.up_config import UpConfig
from deploy.report.metrics import EpisodeLog, MetricsWriter

ROLE = textwrap.dedent("""
    # A role's writes: the replay journal, its own metrics (TensorBoard too), a plain file.
    import sys
    from pathlib import Path
    import numpy as np
    from critic.replay import ReplayBuffer
    from critic.replay_journal import ReplayStore
    from deploy.report.metrics import MetricsWriter

    folder = Path(sys.argv[1])
    replay = ReplayBuffer(8, [[(2, "float32")]], [1])
    store = ReplayStore(folder / "checkpoints" / "critic.replay", replay, {"step": np.zeros(8, np.int64)})
    replay.start_episode([np.zeros(2, np.float32)])
    store.mark([replay.open_frame(0)])
    store.flush({"written": 1, "transitions": 0})
    store.compact({"written": 1, "transitions": 0})
    store.close()
    metrics = MetricsWriter(folder / "role")
    metrics.write(1, "critic", {"critic/critic_loss": 0.5})
    metrics.close()
    (folder / "role" / "note.txt").write_text("written by a role")
""")


@pytest.fixture
def umask_kept() -> Iterator[None]:
    """``private_run_folder`` sets this process's umask, as ``l2c up`` does: the other tests get theirs back."""
    before = os.umask(0o022)
    try:
        yield
    finally:
        os.umask(before)


def modes(folder: Path) -> dict[str, int]:
    """Every path under ``folder`` (the folder too, as ".") and its permission bits."""
    found = {".": stat.S_IMODE(folder.stat().st_mode)}
    for path in folder.rglob("*"):
        found[str(path.relative_to(folder))] = stat.S_IMODE(path.lstat().st_mode)
    return found


def test_what_the_supervisor_and_its_roles_write_is_private(tmp_path: Path, umask_kept: None) -> None:
    folder = tmp_path / "runs" / "r1"
    private_run_folder(folder)
    # The supervisor's own writes: the run's config, a role's config, metrics, episodes, checkpoints.
    save(UpConfig(run="r1"), folder / "config.toml")
    save(UpConfig(run="r1"), folder / "roles" / "critic.toml")
    metrics = MetricsWriter(folder)
    metrics.write(1, "sim", {"sim/steps": 1.0})
    metrics.close()
    EpisodeLog(folder).close()
    save_checkpoint(folder / "checkpoints" / "uav1.pt", {"transitions": 1, "w": np.zeros(2)}, keep=2)
    # A role, started by the supervisor (its log too), inherits the umask.
    role = RoleProcess("critic", [sys.executable, "-c", ROLE, str(folder)], folder / "logs" / "critic.log")
    supervisor = Supervisor([role], max_restarts=0, env={"PYTHONPATH": os.getcwd()})
    supervisor.start(role)
    assert role.process is not None and role.process.wait(timeout=60) == 0, role.log_path.read_text()
    found = modes(folder)
    for name in ("metrics.csv", "episodes.csv", "config.toml", "roles/critic.toml", "checkpoints/uav1.pt",
                 "logs/critic.log", "role/metrics.csv", "role/note.txt"):
        assert name in found, name
    assert any(name.startswith("checkpoints/critic.replay/") for name in found)
    assert any(name.startswith("tb/") and "tfevents" in name for name in found)
    assert any(name.startswith("role/tb/") and "tfevents" in name for name in found)
    readable_by_others = {name: oct(mode) for name, mode in found.items() if mode & 0o077}
    assert readable_by_others == {}
    assert found["."] == 0o700 and found["checkpoints"] == 0o700
    assert os.umask(PRIVATE_UMASK) == PRIVATE_UMASK


def test_a_resumed_run_folder_of_before_is_made_private(tmp_path: Path, umask_kept: None) -> None:
    """A run written before this rule (644 files in 755 folders) is taken back to its owner on resume; a link
    out of the folder is followed by nothing."""
    folder = tmp_path / "r1"
    (folder / "checkpoints").mkdir(parents=True)
    for name in ("metrics.csv", "checkpoints/critic.pt"):
        (folder / name).write_text("old")
        os.chmod(folder / name, 0o644)
    os.chmod(folder / "checkpoints", 0o755)
    os.chmod(folder, 0o755)
    outside = tmp_path / "shared.txt"
    outside.write_text("not the run's")
    os.chmod(outside, 0o644)
    (folder / "link").symlink_to(outside)
    private_run_folder(folder)
    found = modes(folder)
    assert {name: oct(mode) for name, mode in found.items() if name != "link"} == {
        ".": "0o700", "checkpoints": "0o700", "metrics.csv": "0o600", "checkpoints/critic.pt": "0o600"}
    assert stat.S_IMODE(outside.stat().st_mode) == 0o644

"""The critic's replay on disk (``critic.replay_journal``): a kill at any step loses nothing stored."""

from __future__ import annotations

import numpy as np
import pytest

from critic.replay import ReplayBuffer
from critic.replay_journal import ReplayFolderError, ReplayStore, read_replay_folder

CAPACITY = 40


def _buffer(obs_dim: int = 2) -> tuple[ReplayBuffer, np.ndarray]:
    return ReplayBuffer(CAPACITY, [[(obs_dim, "float32"), (1, "float16")]], [1]), np.full(CAPACITY, -1, np.int64)


def _write(replay: ReplayBuffer, steps: np.ndarray, store: ReplayStore, k: int, rng: np.random.Generator,
           flush: bool = True) -> None:
    """Step ``k`` of two interleaved streams (stream 1 writes one frame in five: its links span increments)."""
    g = 0 if k % 5 else 1
    obs = [rng.uniform(-1, 1, 3)]
    if replay.open_frame(g) < 0 or rng.random() < 0.08:
        replay.start_episode(obs, stream=g)
        changed = [replay.open_frame(g)]
    else:
        completed = replay.open_frame(g)
        replay.add([rng.uniform(-1, 1, 1)], float(k), rng.random() < 0.1, obs, stream=g)
        changed = [completed, replay.open_frame(g)]
    steps[replay.open_frame(g)] = k
    store.mark(changed)
    if flush:  # acknowledged: the critic flushes before it reports progress
        store.flush({"written": k + 1, "transitions": int(replay.valid.sum())})


def _assert_same(got: ReplayBuffer, expected: ReplayBuffer) -> None:
    want, have = expected.state_dict(), got.state_dict()
    for key, value in want.items():
        if key not in ("current", "open"):  # the episode in flight is not continued
            np.testing.assert_array_equal(have[key], value, err_msg=key)
    frames = np.arange(expected.filled)  # and each frame's predecessor, which neither keeps on disk
    np.testing.assert_array_equal(got.previous(frames), expected.previous(frames))


def _filled(tmp_path, seed: int, steps_to_write: int, checkpoint_every: int = 0
            ) -> tuple[ReplayBuffer, np.ndarray, ReplayStore]:
    """A replay and its store after ``steps_to_write`` steps, each acknowledged (compacted every
    ``checkpoint_every``, as a critic's checkpoints do; 0: never)."""
    rng = np.random.default_rng(seed)
    replay, steps = _buffer()
    store = ReplayStore(tmp_path, replay, {"step": steps})
    for k in range(steps_to_write):
        _write(replay, steps, store, k, rng)
        if checkpoint_every and (k + 1) % checkpoint_every == 0:
            store.compact({"written": k + 1, "transitions": int(replay.valid.sum())})
    return replay, steps, store


def _reloaded(tmp_path, obs_dim: int = 2) -> tuple[ReplayBuffer, np.ndarray, dict[str, int] | None]:
    """What a restarted critic rebuilds from the folder."""
    again, again_steps = _buffer(obs_dim)
    return again, again_steps, ReplayStore(tmp_path, again, {"step": again_steps}).load()


@pytest.mark.parametrize("kill_after", [1, 6, 7, 30, 95])
def test_a_critic_killed_after_any_step_gets_back_every_frame_it_stored(tmp_path, kill_after) -> None:
    replay, steps, _ = _filled(tmp_path, kill_after, kill_after, checkpoint_every=7)
    # killed here: no compaction, the journal is all there is of the last steps
    again, again_steps, counters = _reloaded(tmp_path)
    assert counters["written"] == kill_after and counters["transitions"] == int(replay.valid.sum())
    _assert_same(again, replay)
    np.testing.assert_array_equal(again_steps, steps)
    assert again.open == {}
    arrays, read = read_replay_folder(tmp_path)  # what benches and audits read, without a buffer
    assert read == counters
    np.testing.assert_array_equal(arrays["frame_step"], steps[:len(arrays["frame_step"])])


def test_a_resumed_store_goes_on_and_keeps_few_files(tmp_path) -> None:
    rng = np.random.default_rng(0)
    _, _, store = _filled(tmp_path, 0, 50)
    store.close()  # killed: 50 steps in the journal only
    replay, steps = _buffer()
    store = ReplayStore(tmp_path, replay, {"step": steps})
    assert store.load()["written"] == 50
    assert [p.name for p in tmp_path.iterdir()] == ["inc-000000000050.npz"]  # the journal, compacted
    for k in range(50, 250):  # several times the capacity, a checkpoint every 20 steps
        _write(replay, steps, store, k, rng)
        if (k + 1) % 20 == 0:
            store.compact({"written": k + 1, "transitions": int(replay.valid.sum())})
    incs = sorted(tmp_path.glob("inc-*.npz"))
    assert len(incs) <= CAPACITY // 20 + 2 and len(list(tmp_path.glob("journal-*.bin"))) == 1
    again, _, counters = _reloaded(tmp_path)
    assert counters["written"] == 250
    _assert_same(again, replay)


def test_steps_marked_but_not_flushed_are_the_ones_a_kill_loses(tmp_path) -> None:
    replay, steps, store = _filled(tmp_path, 5, 9)
    rng = np.random.default_rng(55)
    for k in range(9, 13):  # stored, not yet acknowledged (free-running: progress goes out in batches)
        _write(replay, steps, store, k, rng, flush=k == 10)  # one flush of steps 9 and 10
    del store  # SIGKILL
    assert _reloaded(tmp_path)[2]["written"] == 11


def test_a_record_torn_by_the_kill_is_dropped_and_the_step_before_it_kept(tmp_path) -> None:
    _, _, store = _filled(tmp_path, 3, 12)
    store.close()
    journal = next(tmp_path.glob("journal-*.bin"))
    journal.write_bytes(journal.read_bytes()[:-5])  # killed inside the last write
    assert _reloaded(tmp_path)[2]["written"] == 11


def test_a_replay_folder_of_other_sizes_is_refused_naming_the_file(tmp_path) -> None:
    _filled(tmp_path, 4, 10, checkpoint_every=10)
    with pytest.raises(ReplayFolderError, match="inc-000000000010.npz"):
        _reloaded(tmp_path, obs_dim=5)
    (tmp_path / "inc-000000000010.npz").write_bytes(b"not an increment")
    with pytest.raises(ReplayFolderError, match="cannot be used"):
        _reloaded(tmp_path)


def test_an_empty_folder_is_no_saved_replay(tmp_path) -> None:
    replay, steps = _buffer()
    assert ReplayStore(tmp_path / "none", replay, {"step": steps}).load() is None
    assert ReplayStore(tmp_path, replay, {"step": steps}).load() is None


def test_a_long_journal_is_compacted_without_a_checkpoint(tmp_path, monkeypatch) -> None:
    import critic.replay_journal as journal

    monkeypatch.setattr(journal, "JOURNAL_MAX_SLOTS", 10)
    replay, _, store = _filled(tmp_path, 6, 33)  # never a checkpoint (checkpoint_every 0)
    assert len(list(tmp_path.glob("inc-*.npz"))) >= 3
    store.close()
    again, _, counters = _reloaded(tmp_path)
    assert counters["written"] == 33
    _assert_same(again, replay)

"""Replay buffer: o' correctness, episode boundaries, wrap-around, n-step, save/restore."""

import numpy as np
import pytest

from critic import ReplayBuffer


def _obs(t):
    """Two agents; agent 0 has a float32 and a float16 segment, agent 1 a float16 one."""
    return [np.array([t, -t, 0.5], np.float32), np.array([t / 1000.0], np.float32)]


def _fill(buf, episodes, terminated_last=True):
    """Episodes given as lengths; frame value t is a global time counter. Returns transitions."""
    t, trans = 0, []
    for length in episodes:
        buf.start_episode(_obs(t))
        for k in range(length):
            term = terminated_last and k == length - 1
            buf.add([np.array([t % 7 / 7.0], np.float32), np.zeros(0, np.float32)],
                    reward=float(t), terminated=term, next_obs=_obs(t + 1))
            trans.append((t, term, k == length - 1))
            t += 1
        t += 1  # the final frame of each episode is an o' only
    return trans


def _make(capacity):
    return ReplayBuffer(capacity, [[(2, "float32"), (1, "float16")], [(1, "float16")]], [1, 0])


def test_next_obs_is_the_next_frame_and_never_crosses_episodes():
    buf = _make(100)
    trans = _fill(buf, [3, 5, 1, 4])
    assert len(buf) == 13
    rng = np.random.default_rng(0)
    b = buf.sample(500, rng, n_step=1, gamma=0.9)
    t = b.obs[0][:, 0]
    np.testing.assert_array_equal(b.next_obs[0][:, 0], t + 1)       # o' = o_{t+1}
    np.testing.assert_array_equal(b.next_obs[0][:, 1], -(t + 1))
    np.testing.assert_array_equal(b.reward, t)
    starts = {tt for tt, _, _ in trans}
    assert set(t.astype(int)) == starts                                # every transition sampled
    term = {tt for tt, te, _ in trans if te}
    expect_disc = np.array([0.0 if int(x) in term else 0.9 for x in t], np.float32)
    np.testing.assert_allclose(b.discount, expect_disc)
    np.testing.assert_allclose(b.actions[0][:, 0], (t % 7) / 7.0, atol=1e-6)
    assert b.actions[1].shape == (500, 0)
    assert b.obs[0].dtype == np.float32 and b.obs[1].shape == (500, 1)


def test_wrap_around_overwrites_oldest_and_invalidates_their_transitions():
    buf = _make(10)
    _fill(buf, [4, 4, 4])   # 15 frames into 10 slots
    assert buf.filled == 10
    b = buf.sample(300, np.random.default_rng(1))
    t = b.obs[0][:, 0].astype(int)
    np.testing.assert_array_equal(b.next_obs[0][:, 0].astype(int), t + 1)
    # frames kept: the last 10 written, i.e. global times 5..14 of episode layout
    # ep1 t=0..4 (frame 4 final), ep2 t=5..9, ep3 t=10..14; frame for t=5 was written 6th
    kept_sources = set(range(5, 9)) | set(range(10, 14))
    assert set(t) <= kept_sources and len(set(t)) == len(buf) == 8


def test_n_step_returns_stop_at_termination_and_bootstrap_after_truncation():
    g = 0.5
    buf = _make(50)
    _fill(buf, [5], terminated_last=True)
    b = buf.gather(np.array([0, 2, 3, 4]), n_step=3, gamma=g)
    np.testing.assert_allclose(b.reward, [0 + g * 1 + g * g * 2, 2 + g * 3 + g * g * 4,
                                          3 + g * 4, 4])
    np.testing.assert_allclose(b.discount, [g**3, 0, 0, 0])
    np.testing.assert_array_equal(b.next_obs[0][:, 0], [3, 5, 5, 5])
    buf2 = _make(50)
    _fill(buf2, [5], terminated_last=False)   # truncated: bootstrap from the last o'
    b2 = buf2.gather(np.array([3, 4]), n_step=3, gamma=g)
    np.testing.assert_allclose(b2.reward, [3 + g * 4, 4])
    np.testing.assert_allclose(b2.discount, [g**2, g])
    np.testing.assert_array_equal(b2.next_obs[0][:, 0], [5, 5])


def test_n_step_does_not_walk_across_the_write_head():
    buf = _make(50)
    buf.start_episode(_obs(0))
    for t in range(3):   # episode still open: the current frame has no transition yet
        buf.add([np.zeros(1, np.float32), np.zeros(0, np.float32)], 1.0, False, _obs(t + 1))
    b = buf.gather(np.array([1, 2]), n_step=5, gamma=1.0)
    np.testing.assert_allclose(b.reward, [2.0, 1.0])
    np.testing.assert_array_equal(b.next_obs[0][:, 0], [3, 3])


def test_save_restore_round_trip_gives_identical_samples():
    buf = _make(20)
    _fill(buf, [6, 7, 9])
    other = _make(20)
    other.load_state_dict({k: (v.copy() if isinstance(v, np.ndarray) else v)
                           for k, v in buf.state_dict().items()})
    b1 = buf.sample(64, np.random.default_rng(5), n_step=2, gamma=0.9)
    b2 = other.sample(64, np.random.default_rng(5), n_step=2, gamma=0.9)
    for x, y in zip(b1.obs + b1.next_obs + b1.actions + [b1.reward, b1.discount],
                    b2.obs + b2.next_obs + b2.actions + [b2.reward, b2.discount], strict=True):
        np.testing.assert_array_equal(x, y)
    assert len(other) == len(buf)
    with pytest.raises(ValueError, match="capacity"):
        _make(21).load_state_dict(buf.state_dict())
    part = _make(100)                       # partly filled: only written frames are saved
    _fill(part, [3, 4])
    state = part.state_dict()
    assert state["reward"].shape == (9,)
    again = _make(100)
    again.load_state_dict(state)
    b1 = part.sample(32, np.random.default_rng(2))
    b2 = again.sample(32, np.random.default_rng(2))
    np.testing.assert_array_equal(b1.next_obs[0], b2.next_obs[0])


def test_memory_is_preallocated_and_compact():
    buf = _make(1000)
    # float32 x2 + float16 + float16 + float32 action + float32 reward + 2 bools + int32 next and previous frames
    assert buf.nbytes() == 1000 * (8 + 2 + 2 + 4 + 4 + 2 + 4 + 4)
    assert buf.obs[0][1].dtype == np.float16


def test_sampling_empty_buffer_raises_and_add_needs_episode():
    buf = _make(10)
    with pytest.raises(ValueError):
        buf.sample(1, np.random.default_rng(0))
    with pytest.raises(RuntimeError):
        buf.add([np.zeros(1), np.zeros(0)], 0.0, False, _obs(0))


def _two_groups(buf: ReplayBuffer, steps: int, restart: int, terminate: int | None = None) -> dict[int, int]:
    """Two rollout groups writing into ``buf``, interleaved: group g's observation at its step t is 100 * g + t,
    rewards likewise; group 1 starts a new episode at step ``restart``, its step ``terminate`` ending the one before.
    Returns the frame each observation went to."""
    where = {}
    for t in range(steps):
        for g in (0, 1):
            obs = [np.array([100.0 * g + t])]
            if t == 0 or (g == 1 and t == restart):
                buf.start_episode(obs, stream=g)
            else:
                buf.add([np.zeros(1)], 100.0 * g + t, g == 1 and t == terminate, obs, stream=g)
            where[100 * g + t] = buf.open_frame(g)
    return where


def test_interleaved_streams_keep_their_own_episodes() -> None:
    """Two rollout groups writing into one replay, interleaved: each o' is its own group's next
    observation, episode ends are per group, and n-step returns never cross into the other group."""
    buf = ReplayBuffer(64, [[(1, "float32")]], [1])
    _two_groups(buf, steps=6, restart=4, terminate=3)  # group 1's episode ends after 3 steps
    assert len(buf) == 5 + 4  # group 0: 5 transitions; group 1: 3, its new episode's first frame, then 1
    batch = buf.gather(np.flatnonzero(buf.valid))
    got = sorted(zip(batch.obs[0][:, 0], batch.next_obs[0][:, 0], batch.reward, batch.discount, strict=True))
    assert [(o, n) for o, n, _, _ in got] == [(t, t + 1) for t in range(5)] + [(100, 101), (101, 102), (102, 103),
                                                                               (104, 105)]
    assert [d for o, _, _, d in got if o == 102] == [0.0]  # group 1's termination: no bootstrap
    three = buf.gather(np.flatnonzero(buf.valid), n_step=3, gamma=1.0)
    for o, n, r in zip(three.obs[0][:, 0], three.next_obs[0][:, 0], three.reward, strict=True):
        assert (o >= 100) == (n >= 100)  # never into the other group
        if o == 101:  # 102 + 103, stopped at the termination
            assert (n, r) == (103, 205.0)


def test_a_stream_whose_open_frame_is_overwritten_is_closed() -> None:
    buf = ReplayBuffer(4, [[(1, "float32")]], [1])
    buf.start_episode([np.zeros(1)], stream=1)
    buf.start_episode([np.zeros(1)], stream=0)
    for _ in range(3):
        buf.add([np.zeros(1)], 0.0, False, [np.ones(1)], stream=0)
    assert buf.open_frame(1) == -1 and buf.open_frame(0) >= 0  # group 1 paused for a whole capacity
    with pytest.raises(RuntimeError, match="stream 1"):
        buf.add([np.zeros(1)], 0.0, False, [np.ones(1)], stream=1)


def test_each_frame_knows_the_one_before_it_in_its_own_episode() -> None:
    """Two interleaved groups, as above: a transition's previous observation is its own group's, none at an
    episode's first frame, none once the frame before was overwritten, and the same after a checkpoint."""
    buf = ReplayBuffer(12, [[(1, "float32")]], [1])
    where = _two_groups(buf, steps=5, restart=3)
    batch = buf.gather(np.flatnonzero(buf.valid), previous=True)
    got = {int(o): (int(p) if has else None)
           for o, p, has in zip(batch.obs[0][:, 0], batch.previous_obs[0][:, 0], batch.has_previous, strict=True)}
    assert got == {0: None, 1: 0, 2: 1, 3: 2, 100: None, 101: 100, 103: None}
    again = ReplayBuffer(12, [[(1, "float32")]], [1])
    again.load_state_dict(buf.state_dict())
    frames = np.arange(12)
    np.testing.assert_array_equal(again.previous(frames), buf.previous(frames))
    for t in range(5, 10):  # group 0 goes on into the two free frames, then over the oldest three
        buf.add([np.zeros(1)], 0.0, False, [np.array([float(t)])], stream=0)
    assert buf.open_frame(0) == where[1]  # group 0's step 1's frame now holds its step 9
    assert buf.previous(np.array([where[2]]))[0] == -1
    assert buf.previous(np.array([where[3]]))[0] == where[2]

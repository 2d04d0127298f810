"""Replay buffer of abstract observations for the central critic.

Bounded memory: every array is preallocated at construction; observations are stored once
per time step ("frames"), so o' of a transition is simply the next frame of the same episode
(o' is not stored twice). Each agent's observation may be split into segments of different
compact dtypes (e.g. float32 state, float16 image features and messages, which are bounded).

Frame k holds o_k and, once the next frame is written, the transition (a_k, r_k, terminated_k)
with ``valid[k] = True``. The last frame of an episode is only an o' (``valid`` stays False),
so sampling never crosses an episode boundary; overwriting the oldest frame invalidates its
transition. n-step returns walk forward along valid frames of the same episode and stop at
a termination (no bootstrap) or a truncation (bootstrap from the last o').

Several streams of episodes (rollout groups) may write into one buffer, interleaved: each
stream has its own open frame (``open_frame(stream)``), and frame k's o' is ``next[k]``, the
frame its stream wrote after it (``k + 1`` with one stream). A stream's episode never continues
into another's frame: ``add`` for one stream links only its own frames, and a stream whose open
frame is overwritten (it paused for a whole capacity of frames) has its episode closed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass
class TransitionBatch:
    """A mini-batch of M transitions (numpy, float32 except ``index``)."""

    obs: list[np.ndarray]
    """Per agent i: o_i, shape (M, obs_dim_i)."""
    actions: list[np.ndarray]
    """Per agent i: stored extended action a_i, shape (M, ext_action_dim_i)."""
    reward: np.ndarray
    """(M,) n-step discounted return sum_{j<k} gamma^j r_{t+j}; (M, N), agent i's own in column i, from a replay that
    keeps each agent's reward (``agent_rewards``)."""
    discount: np.ndarray
    """(M,) bootstrap factor gamma^k * (1 - terminated): y = reward + discount * Q'(o', a')."""
    next_obs: list[np.ndarray]
    """Per agent i: o'_i (k steps later), shape (M, obs_dim_i)."""
    index: np.ndarray
    """(M,) frame indices of o (agents may keep what they sent and look these up)."""
    next_index: np.ndarray | None = None
    """(M,) frame indices of o' (k frames after ``index`` for k-step returns, fewer at an episode's end)."""
    previous_obs: list[np.ndarray] | None = None
    """With ``gather(..., previous=True)``: per agent i, the observation one step before o_i (zeros where
    ``has_previous`` is False), shape (M, obs_dim_i)."""
    has_previous: np.ndarray | None = None
    """(M,) bool: o is not its episode's first observation and the one before it is still stored."""
    held: dict[int, HeldSources] | None = None
    """With held messages (``critic.rounds.sample_batch``, ``AgentConfig.message_hold``): per message slot (its index
    in ``protocol.layout.message_slots``) of a listener that holds, where the messages held in it were sent from."""


@dataclass
class HeldSources:
    """For one message slot of a listener that holds the last heard message, in o and in o': the speaker's
    observation from which the message the slot holds was sent (a held slot's, not a fresh one's: those are the
    step before's), where that observation is still stored."""

    obs: np.ndarray
    """(M, obs_dim_speaker): for the slot in o (zeros where not ``has_obs``)."""
    has_obs: np.ndarray
    """(M,) bool: the slot in o holds a held message, and the observation it was sent from is stored."""
    next_obs: np.ndarray
    """(M, obs_dim_speaker): for the slot in o'."""
    has_next: np.ndarray
    """(M,) bool: the same for o'."""


Segments = Sequence[tuple[int, str]]


class ReplayBuffer:
    """Uniform replay of up to ``capacity`` observation frames."""

    def __init__(self, capacity: int, obs_segments: Sequence[Segments],
                 action_dims: Sequence[int], action_dtype: str = "float32", agent_rewards: bool = False) -> None:
        """``agent_rewards``: keep each agent's own reward beside the team's (``CriticConfig.per_agent_rewards``),
        and sample those."""
        if capacity < 2:
            raise ValueError(f"ReplayBuffer capacity={capacity!r}: must be >= 2")
        self.capacity = int(capacity)
        self.obs_segments = [[(int(d), str(t)) for d, t in segs] for segs in obs_segments]
        self.action_dims = [int(d) for d in action_dims]
        c = self.capacity
        self.obs = [[np.zeros((c, d), dtype=t) for d, t in segs] for segs in self.obs_segments]
        self.actions = [np.zeros((c, d), dtype=action_dtype) for d in self.action_dims]
        self.reward = np.zeros(c, dtype=np.float32)
        self.agent_rewards = np.zeros((c, len(self.action_dims)), np.float32) if agent_rewards else None
        """(C, N): each agent's own reward of frame k's transition, where kept."""
        self.terminated = np.zeros(c, dtype=bool)
        self.valid = np.zeros(c, dtype=bool)
        self.next = ((np.arange(c, dtype=np.int64) + 1) % c).astype(np.int32)
        """Frame k's o' (where ``valid[k]``): the frame its stream wrote next."""
        self.prev = np.full(c, -1, dtype=np.int32)
        """Frame k's predecessor in its episode as written (-1: none); derived from ``next`` and ``valid``
        (``rebuild_previous``), so neither checkpoints nor the journal keep it. Trust it through ``previous``."""
        self.head = 0          # next frame slot to write
        self.filled = 0        # frames written so far (<= capacity)
        self.open: dict[int, int] = {}
        """Per stream (rollout group), the frame of its current observation o_t (absent: no open episode)."""
        self.num_valid = 0

    @property
    def current(self) -> int:
        """Stream 0's open frame (-1: no open episode); setting -1 closes its episode."""
        return self.open.get(0, -1)

    @current.setter
    def current(self, frame: int) -> None:
        self._set_open(0, frame)

    def open_frame(self, stream: int = 0) -> int:
        """The frame of ``stream``'s current observation, -1 when it has no open episode."""
        return self.open.get(stream, -1)

    def end_episode(self, stream: int = 0) -> None:
        """Close ``stream``'s open episode (its next observation must start one)."""
        self.open.pop(stream, None)

    def _set_open(self, stream: int, frame: int) -> None:
        if frame < 0:
            self.open.pop(stream, None)
        else:
            self.open[stream] = int(frame)

    # --------------------------------------------------------------- writing
    def _write_frame(self, obs: Sequence[np.ndarray]) -> int:
        k = self.head
        if self.valid[k]:
            self.valid[k] = False
            self.num_valid -= 1
        for stream in [s for s, frame in self.open.items() if frame == k]:
            del self.open[stream]  # that stream paused for a whole capacity: its episode cannot continue
        for i, segs in enumerate(self.obs_segments):
            o = np.asarray(obs[i], dtype=np.float32).reshape(-1)
            start = 0
            for s, (d, _) in enumerate(segs):
                self.obs[i][s][k] = o[start:start + d]
                start += d
            if start != o.size:
                raise ValueError(f"ReplayBuffer: agent {i} observation has {o.size} values, "
                                 f"expected {start}")
        self.head = (k + 1) % self.capacity
        self.filled = min(self.filled + 1, self.capacity)
        return k

    def start_episode(self, obs: Sequence[np.ndarray], stream: int = 0) -> None:
        """Store the first observation o_0 of a new episode (per agent) of ``stream``."""
        k = self._write_frame(obs)
        self.prev[k] = -1
        self._set_open(stream, k)

    def add(self, actions: Sequence[np.ndarray], reward: float, terminated: bool,
            next_obs: Sequence[np.ndarray], stream: int = 0, agent_rewards: Sequence[float] | None = None) -> None:
        """Store (a_t, r_t, terminated_t) for ``stream``'s open frame and o_{t+1} as its next frame; a replay that
        keeps each agent's reward needs ``agent_rewards``, one per agent in team order.

        After a termination or truncation call ``start_episode`` before the next ``add``.
        """
        p = self.open_frame(stream)
        if p < 0:
            raise RuntimeError(f"ReplayBuffer.add before start_episode (stream {stream})")
        if self.agent_rewards is not None:
            own = None if agent_rewards is None else np.asarray(agent_rewards, np.float32).reshape(-1)
            if own is None or own.shape != (len(self.action_dims),):
                raise ValueError(f"ReplayBuffer.add: {len(self.action_dims)} agents' own rewards needed, got "
                                 f"{None if own is None else own.size}")
            self.agent_rewards[p] = own
        for i, a in enumerate(actions):
            self.actions[i][p] = np.asarray(a, dtype=np.float32).reshape(-1)
        self.reward[p] = reward
        self.terminated[p] = bool(terminated)
        k = self._write_frame(next_obs)
        self._set_open(stream, k)
        self.next[p] = k
        self.prev[k] = p
        self.valid[p] = True
        self.num_valid += 1

    def previous(self, idx: np.ndarray) -> np.ndarray:
        """The frame before each of the frames ``idx`` in its episode, -1 for an episode's first frame or one whose
        predecessor was overwritten since (its transition no longer leads to the frame)."""
        p = self.prev[np.asarray(idx, dtype=np.int64)].astype(np.int64)
        slot = np.maximum(p, 0)
        return np.where((p >= 0) & self.valid[slot] & (self.next[slot] == idx), p, -1)

    def rebuild_previous(self) -> None:
        """``prev`` from ``next`` and ``valid``, after the arrays were restored (a checkpoint, the journal)."""
        self.prev[:] = -1
        linked = np.flatnonzero(self.valid[: self.filled])
        self.prev[self.next[linked]] = linked

    def drop_non_finite(self) -> np.ndarray:
        """Frames holding a value that is not finite (an observation, action or reward stored as NaN or Inf: a
        float16 column overflowed, or a file was damaged) are never trained on: their transition, and the one
        leading into them, are invalidated and their rows zeroed; a stream whose open frame it is ends its episode.
        Returns those frames (after restoring the arrays: a replay saved before the critic refused such values)."""
        n = self.filled
        bad = np.zeros(self.capacity, bool)
        for a in [*(seg for segs in self.obs for seg in segs), *self.actions]:
            if a.dtype.kind == "f" and a.shape[1]:
                bad[:n] |= ~np.isfinite(a[:n]).all(axis=1)
        bad[:n] |= ~np.isfinite(self.reward[:n])
        if self.agent_rewards is not None:
            bad[:n] |= ~np.isfinite(self.agent_rewards[:n]).all(axis=1)
        frames = np.flatnonzero(bad)
        if not frames.size:
            return frames
        into = np.flatnonzero(self.valid[:n] & bad[self.next[:n]])
        self.valid[frames] = False
        self.valid[into] = False
        for a in [*(seg for segs in self.obs for seg in segs), *self.actions]:
            a[frames] = 0
        self.reward[frames] = 0.0
        if self.agent_rewards is not None:
            self.agent_rewards[frames] = 0.0
        self.num_valid = int(self.valid[:n].sum())
        self.open = {stream: frame for stream, frame in self.open.items() if not bad[frame]}
        self.rebuild_previous()
        return frames

    def __len__(self) -> int:
        """Number of transitions that can be sampled."""
        return self.num_valid

    # -------------------------------------------------------------- sampling
    def agent_obs(self, agent: int, frames: np.ndarray) -> np.ndarray:
        """Agent ``agent``'s stored observations at ``frames`` (float32, (len(frames), obs_dim))."""
        segs = self.obs[agent]
        k = np.asarray(frames, dtype=np.int64)
        return (np.concatenate([seg[k].astype(np.float32) for seg in segs], axis=1) if segs
                else np.zeros((len(k), 0), np.float32))

    def last_frame_where(self, frames: np.ndarray, agent: int, column: int, value: float) -> np.ndarray:
        """For each of ``frames``, the latest frame at or before it in its episode (along ``previous``) whose agent
        ``agent``'s observation holds ``value`` at ``column``; -1 where none is stored (the episode's start, or the
        chain overwritten)."""
        cur = np.asarray(frames, dtype=np.int64).copy()
        out = np.full(cur.size, -1, dtype=np.int64)
        seg, col = self._segment_of(agent, column)
        searching = cur >= 0
        for _ in range(self.capacity):
            if not searching.any():
                break
            hit = searching & (self.obs[agent][seg][np.maximum(cur, 0), col] == value)
            out[hit] = cur[hit]
            searching &= ~hit
            cur = np.where(searching, self.previous(np.maximum(cur, 0)), -1)
            searching &= cur >= 0
        return out

    def _segment_of(self, agent: int, column: int) -> tuple[int, int]:
        start = 0
        for s, (d, _) in enumerate(self.obs_segments[agent]):
            if column < start + d:
                return s, column - start
            start += d
        raise ValueError(f"ReplayBuffer: agent {agent} has no column {column} (its observation has {start})")

    def _gather_obs(self, k: np.ndarray) -> list[np.ndarray]:
        return [np.concatenate([seg[k].astype(np.float32) for seg in segs], axis=1)
                if segs else np.zeros((len(k), 0), np.float32) for segs in self.obs]

    def sample_indices(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """Uniform sample of valid transition indices (rejection sampling over the frames)."""
        if self.num_valid == 0:
            raise ValueError("ReplayBuffer.sample: no transition stored")
        out = np.empty(0, dtype=np.int64)
        while out.size < batch_size:
            k = rng.integers(0, self.filled, size=2 * (batch_size - out.size) + 8)
            out = np.concatenate([out, k[self.valid[k]]])
        return out[:batch_size]

    def sample(self, batch_size: int, rng: np.random.Generator, n_step: int = 1,
               gamma: float = 0.99, previous: bool = False) -> TransitionBatch:
        idx = self.sample_indices(batch_size, rng)
        return self.gather(idx, n_step, gamma, previous)

    def gather(self, idx: np.ndarray, n_step: int = 1, gamma: float = 0.99, previous: bool = False
               ) -> TransitionBatch:
        """The (n-step) transitions starting at frame indices ``idx`` (all must be valid); with ``previous``, also
        the observations one step before (``TransitionBatch.previous_obs``)."""
        idx = np.asarray(idx, dtype=np.int64)
        m = idx.size
        rewards = self.reward if self.agent_rewards is None else self.agent_rewards
        ret = np.zeros((m, *rewards.shape[1:]), dtype=np.float64)
        g = np.ones(m, dtype=np.float64)
        done = np.zeros(m, dtype=bool)
        last = idx.copy()
        cur = idx.copy()
        alive = np.ones(m, dtype=bool)
        for _ in range(n_step):
            ret[alive] += (g[alive] * rewards[cur[alive]].T).T
            g[alive] *= gamma
            last[alive] = cur[alive]
            term = self.terminated[cur]
            done |= alive & term
            nxt = self.next[cur]
            alive = alive & ~term & self.valid[nxt]
            cur = np.where(alive, nxt, cur)
        nxt_frame = self.next[last]
        batch = TransitionBatch(
            obs=self._gather_obs(idx),
            actions=[a[idx].astype(np.float32) for a in self.actions],
            reward=ret.astype(np.float32),
            discount=(g * ~done).astype(np.float32),
            next_obs=self._gather_obs(nxt_frame),
            index=idx,
            next_index=nxt_frame)
        if previous:
            before = self.previous(idx)
            batch.has_previous = before >= 0
            batch.previous_obs = [np.where(batch.has_previous[:, None], o, 0.0).astype(np.float32)
                                  for o in self._gather_obs(np.maximum(before, 0))]
        return batch

    # ----------------------------------------------------------------- state
    def nbytes(self) -> int:
        """Bytes held by the preallocated arrays."""
        arrs = [a for segs in self.obs for a in segs] + self.actions + [
            self.reward, self.terminated, self.valid, self.next, self.prev]
        arrs += [] if self.agent_rewards is None else [self.agent_rewards]
        return int(sum(a.nbytes for a in arrs))

    def state_dict(self) -> dict:
        """Counters and the written part of every array (copies; unwritten frames are zeros)."""
        n = self.filled
        s: dict = {"head": self.head, "filled": self.filled, "current": self.current,
                   "open": dict(self.open), "num_valid": self.num_valid, "capacity": self.capacity,
                   "reward": self.reward[:n].copy(), "terminated": self.terminated[:n].copy(),
                   "valid": self.valid[:n].copy(), "next": self.next[:n].copy()}
        for i, segs in enumerate(self.obs):
            for j, a in enumerate(segs):
                s[f"obs_{i}_{j}"] = a[:n].copy()
        for i, a in enumerate(self.actions):
            s[f"act_{i}"] = a[:n].copy()
        if self.agent_rewards is not None:
            s["agent_rewards"] = self.agent_rewards[:n].copy()
        return s

    def load_state_dict(self, s: dict) -> None:
        if int(s["capacity"]) != self.capacity:
            raise ValueError(f"ReplayBuffer.load_state_dict: capacity {s['capacity']} "
                             f"!= {self.capacity}")
        n = int(s["filled"])
        self.head, self.filled = int(s["head"]), n
        self.open = {int(k): int(v) for k, v in s.get("open", {0: s["current"]}).items() if int(v) >= 0}
        self.num_valid = int(s["num_valid"])
        self.next[:] = (np.arange(self.capacity) + 1) % self.capacity  # older checkpoints: one stream
        if "next" in s:
            self.next[:n] = s["next"][:n]
        arrays = [(self.reward, "reward"), (self.terminated, "terminated"), (self.valid, "valid")]
        arrays += [(a, f"obs_{i}_{j}") for i, segs in enumerate(self.obs)
                   for j, a in enumerate(segs)]
        arrays += [(a, f"act_{i}") for i, a in enumerate(self.actions)]
        if self.agent_rewards is not None:
            if "agent_rewards" not in s:
                raise ValueError("ReplayBuffer.load_state_dict: the saved replay has no agents' own rewards, this one "
                                 "keeps them (CriticConfig.per_agent_rewards)")
            arrays.append((self.agent_rewards, "agent_rewards"))
        for a, key in arrays:
            a[:] = 0
            a[:n] = s[key][:n]
        self.rebuild_previous()
        self.drop_non_finite()

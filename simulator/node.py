"""The simulator node (``l2c sim``): the urban search env on the bus, in lockstep.

Per step id t (see ``protocol.keys`` for the whole contract) it publishes each
agent's ``state`` (empty for an agent without a vector observation) and
``image`` (agents with a camera), both onboard link, and one team ``outcome``; then
it waits for the ``command`` of step t from every actuated agent, steps the
env and publishes t + 1. A command that does not come within the timeout is
replaced by the safe fallback (zero: hover in place) and counted. When an
episode ends it resets at once and publishes t + 1 as the next episode's first
step. Episode e is reset with ``episode_seed(sim.seed, e)``, the rule the serial trainer
uses (``deploy.build.seeds.episode_seed``, given by ``l2c sim``), so a distributed run sees the
same episodes as a serial one. With ``real_time``
the steps follow a 10 Hz wall clock: commands are awaited until the next tick
at most. ``record_every`` writes every N-th episode as an MP4.

Bad input never stops the node: undecodable payloads are dropped by the inbox,
and commands for the wrong agent, with a wrong size, from a wrong sender, of another
epoch (``protocol.trust``: every message of this simulator's lifetime carries its epoch,
its start time in ns), for a past step or for a step more than ``simulator.protocol.COMMAND_WINDOW`` ahead
are counted, logged once per kind and dropped.

What the node keeps of the protocol (the step in flight, the commands for it, the trust checks, republishing
while it waits, the fallback) is the state machine ``simulator.protocol.SimProtocol`` (steps and commands in, what
to send out); the counters file is ``simulator.counters``. This node steps the env, records, and moves messages
between the machine and the bus.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from protocol import keys
from protocol.bus import Inbox, serve
from protocol.faults import Timeouts
from protocol.keys import Role
from protocol.layout import IMAGE, STATE
from protocol.node import NodeRuntime, Publishers
from protocol.outbox import Outgoing
from protocol.schemas import SpacesMessage
from simulator.counters import StepCounters
from simulator.env import UrbanSearchEnv
from simulator.node_config import SimNodeConfig
from simulator.protocol import SENDER, SimProtocol, SimStats

if TYPE_CHECKING:
    from simulator.recorder import EpisodeRecorder

log = logging.getLogger("l2c.sim")

__all__ = ["SimNode", "SimNodeConfig", "SimStats"]


class SimNode:
    """The simulator's process: the env and its recorder around a ``SimProtocol``, on the bus."""

    def __init__(self, config: SimNodeConfig, stop: threading.Event | None = None, *,
                 episode_seed: Callable[[int, int], int]) -> None:
        self.config = config
        self.episode_seed = episode_seed
        """(seed, episode index) -> the reset seed of that episode."""
        self.stop = stop or threading.Event()
        self.env = UrbanSearchEnv(config.sim)
        self.agents = list(self.env.possible_agents)
        self.stats = SimStats()
        self.timeouts = Timeouts(config.timeout_s)
        self.epoch = time.time_ns()
        """This simulator's lifetime: a restarted simulator has a larger one (``protocol.trust.EpochGate``);
        its step and episode counters still continue the earlier lifetime's (``state_path``)."""
        self.counters = StepCounters(config.state_path)
        self.protocol: SimProtocol | None = None
        """Built by run() with the node's bad-input log (the inbox's refusals and the machine's are counted as one)."""
        self._recorder: EpisodeRecorder | None = None
        self._first = (0, 0)
        """(first step id, first episode id) of this run (``StepCounters.load``)."""

    # -- helpers ----------------------------------------------------------------------
    def _space_parts(self, agent: str) -> tuple[Any, Any]:
        """(vector space, image space) of ``agent``'s observation (None: it has no such part)."""
        space = self.env.observation_space(agent)
        parts = dict(space.spaces) if hasattr(space, "spaces") else {STATE: space}
        return parts.get(STATE), parts.get(IMAGE)

    def _spaces_message(self, agent: str) -> SpacesMessage:
        vector, image = self._space_parts(agent)
        return SpacesMessage(
            run=self.config.run, sender=SENDER, episode=self.stats.episodes, step=self.stats.steps, epoch=self.epoch,
            vector_dim=int(vector.shape[0]) if vector is not None else 0,
            image_shape=np.array(image.shape if image is not None else (), dtype=np.int64),
            action_dim=int(self.env.action_space(agent).shape[0]),
            message_loss=float(self.config.sim.message_loss), message_outage=self.config.sim.message_outage,
            episode_steps=self.config.sim.max_episode_steps, seed=self.config.sim.seed,
        )

    def build(self, node: NodeRuntime) -> SimProtocol:
        """The protocol state of this lifetime, counting its refusals in ``node``'s bad-input log."""
        cameras = [a for a in self.agents if self._space_parts(a)[1] is not None]
        self.protocol = SimProtocol(
            self.config.run, node.bad, epoch=self.epoch, group=self.config.group, timeouts=self.timeouts,
            action_shapes={a: tuple(self.env.action_space(a).shape) for a in self.agents}, cameras=cameras,
            counters=self.counters, stats=self.stats)
        return self.protocol

    # -- the loop ---------------------------------------------------------------------
    def run(self) -> int:
        c = self.config
        g = c.group
        with NodeRuntime(c.run, Role.SIM, keys.ENV_ID, c.bus, announce_on_enter=False, group=g) as node:
            if node.stop_event is not self.stop:
                # One stop flag: signals (NodeRuntime) and callers (tests) both end the loop.
                node.stop_event = self.stop
            machine = self.build(node)
            # Every agent gets a state each step (an empty vector if it has none): it is
            # also the agent's signal that step t's observation is complete.
            topics = [(keys.STATE, a) for a in self.agents] + [
                (keys.IMAGE, a) for a in self.agents if a in machine.cameras] + [(keys.OUTCOME, keys.ENV_ID)]
            publishers = Publishers(node)
            for stream, entity in topics:
                publishers.declare(stream, entity, group=g)
            publishers.declare_metrics(keys.SIM_METRICS, keys.ENV_ID, group=g)
            commands = node.inbox(keys.COMMAND, "*", groups=(g,))

            # Before the spaces are served: they tell resumed peers the step the run goes on from, which anchors
            # their step windows (a resumed agent or critic judges the first step by it, not by its checkpoint).
            self._first = self.counters.load()
            self.stats.steps = self._first[0]
            queryables = [
                serve(node.session, keys.data_key(c.run, keys.SPACES, a, g),
                      lambda a=a: self._spaces_message(a))
                for a in self.agents
            ]
            node.announce()  # only now: agents that see the token find everything declared
            try:
                wanted = {(Role.AGENT, a) for a in self.agents}
                if not node.wait_for(wanted, timeout=c.start_timeout_s or None):
                    if self.stop.is_set():
                        return 0
                    log.error("agents %s did not come up; stopping", sorted(a for _, a in wanted))
                    return 1
                publishers.wait_matched(timeout=self.timeouts.command_s)
                self._loop(node, machine, publishers.put, commands)
            finally:
                self._stop_recording()
                for queryable in queryables:
                    queryable.undeclare()
                self.env.close()
        log.info("sim: %d steps, %d episodes (%d successes), %d missing commands, dropped %s",
                 self.stats.steps, self.stats.episodes, self.stats.successes,
                 self.stats.missing_commands, dict(self.stats.dropped_commands))
        return 0

    def _loop(self, node: NodeRuntime, machine: SimProtocol, put: Callable[[Outgoing], None],
              commands: Inbox) -> None:
        c = self.config
        dt = c.sim.decision_dt_s
        first_step, episode = self._first
        step = first_step
        tally = self.stats.tally
        observations, infos = self.env.reset(seed=self.episode_seed(c.sim.seed, episode))
        started = time.monotonic()
        tick = started
        put(machine.publish(step, episode, observations, infos, episode_start=True))
        self._start_recording(episode, infos)
        while not self.stop.is_set():
            if c.max_steps and step - first_step + 1 >= c.max_steps:
                break
            tick += dt
            deadline = tick if c.real_time else time.monotonic() + self.timeouts.command_s
            actions = self._collect(machine, put, commands, deadline)
            if actions is None:  # stopped while waiting: no step, no fallback counted
                break
            if c.real_time:
                time.sleep(max(0.0, tick - time.monotonic()))
            observations, rewards, terms, truncs, infos = self.env.step(actions)
            step += 1
            node.meter.count_step()
            first = infos[self.agents[0]]
            reward = float(first.get("team_reward", rewards[self.agents[0]]))
            own = np.array([rewards[a] for a in self.agents], np.float32) if "team_reward" in first else None
            ended = any(terms.values()) or any(truncs.values())
            finished = tally.step(reward, ended, bool(first["success"]))
            put(machine.publish(step, episode, observations, infos, reward=reward, terminated=any(terms.values()),
                                truncated=any(truncs.values()), agent_rewards=own))
            self.stats.steps = step
            if self._recorder is not None:
                self._capture(infos, tally.ret if finished is None else finished.ret)
            if finished is not None:
                self._stop_recording()
                put(machine.metrics(step, episode, time.monotonic() - started))
                if c.max_episodes and tally.episodes >= c.max_episodes:
                    break
                if c.max_steps and step - first_step + 1 >= c.max_steps:
                    break
                episode += 1
                observations, infos = self.env.reset(seed=self.episode_seed(c.sim.seed, episode))
                step += 1
                if c.real_time:
                    tick += dt
                    time.sleep(max(0.0, tick - time.monotonic()))
                put(machine.publish(step, episode, observations, infos, episode_start=True))
                self.stats.steps = step
                self._start_recording(episode, infos)
            elif step % c.metrics_every == 0:
                put(machine.metrics(step, episode, time.monotonic() - started))

    def _collect(self, machine: SimProtocol, put: Callable[[Outgoing], None], commands: Inbox,
                 deadline: float) -> dict[str, np.ndarray] | None:
        """Commands of the step in flight from every actuated agent, or the fallback after `deadline`;
        None if the node was stopped meanwhile."""
        machine.await_commands(time.monotonic())
        while not machine.complete and not self.stop.is_set():
            now = time.monotonic()
            remaining = deadline - now
            if remaining <= 0:
                break
            put(machine.tick(now))  # the step again, if a resend interval has passed
            received = commands.get(timeout=max(0.0, min(remaining, machine.resend_at - now, 0.5)))
            if received is not None:
                machine.on_command(received.key, received.message)
        if self.stop.is_set():
            return None
        return machine.take_actions()

    # -- recording ------------------------------------------------------------------
    def _start_recording(self, episode: int, infos: dict) -> None:
        every = self.config.record_every
        if not every or episode % every:
            return
        group = f"-g{self.config.group}" if self.config.group else ""
        path = Path(self.config.record_dir) / f"{self.config.run}{group}-episode{episode:06d}.mp4"
        from simulator.recorder import EpisodeRecorder  # OpenCV: only a run that records loads it

        self._recorder = EpisodeRecorder(self.env, path)
        self._capture(infos, 0.0)

    def _capture(self, infos: dict, total: float) -> None:
        assert self._recorder is not None
        info = infos[self.agents[0]]
        outcome = (info["reason"] or "") + (f" ({info['collision']})" if info["collision"] else "")
        self._recorder.capture(f"step {info['step']}  d={info['distance']:.1f} m  "
                               f"return={total:.1f}  {outcome}")

    def _stop_recording(self) -> None:
        if self._recorder is not None:
            self._recorder.close()
            log.info("sim: recorded %s (%d frames)", self._recorder.path, self._recorder.frames)
            self._recorder = None

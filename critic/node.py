"""The critic process: wires topics to the ``CentralCritic`` and its ``ReplayBuffer``.

One event loop, one inbox (every agent's observations and batch replies, the
simulator's outcomes). Per step ``t`` it stores the start of an episode or the
transition into ``t``, runs its update rounds (each: a batch request to every
agent, their replies with mu_i(o_i) and mu'_i(o'_i), one critic step, and on
the policy-delay cadence the Q-gradients back), then publishes its progress,
which agents in lockstep mode wait for before acting. The round itself, the
update-to-data credit and the episode figures are the pure ``critic.rounds`` and
``common.tally``, the very calls the serial trainer makes; what the critic keeps of the
protocol is the state machine ``critic.protocol.CriticProtocol`` (messages in, what to send
out): this node only moves messages between it and the bus.

Actors trained at the critic (``actors_learn_at = "critic"``): the round is ``critic.rounds.local_round`` with
the critic's copies of the actors, run here in place of the requests and replies, and every ``actor_sync_every``
transitions (``common.schedules.sync_due``) each agent gets its copy's weights (``ActorWeights``) before the progress
that reports the step; the progress counts them where it counts Q-gradients otherwise, so an agent in lockstep
acts on a step only with the weights sent for it. The weights go as a lossless delta against the sending before
(``protocol.weights_delta``); an agent that lacks that base asks (``WeightsWanted``) and gets the last sending whole.

Rollout groups (``groups`` > 1): one critic, one replay, one update round for every group; each
group's steps are assembled, stored and reported on their own (``critic.protocol.CriticLine``: its
assembler, epoch, continuity and progress), the replay keeps each group's episodes apart (one stream per group),
and the update-to-data credit counts every group's transitions.

What it believes follows ``protocol.trust``: messages of an older epoch (replays), step ids
outside the window, observations and replies of the wrong size, actions outside [-1, 1] and
second, different replies to one request are refused and counted (``node.bad``) and change
nothing; a copy of what it holds already (the simulator's republished step, an agent's resent
observation or reply: ``protocol.faults``) is no refusal. A checkpoint that cannot be read or
was made for other layouts is refused with ``CheckpointError`` naming the file: the role exits
(code 78, no restart) and never overwrites it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from common.schedules import ACTOR_HOMES
from critic.learner import CentralCritic
from critic.protocol import CriticProtocol
from critic.replay import ReplayBuffer
from critic.rounds import ActorCopy
from protocol import keys
from protocol.bus import ask
from protocol.keys import Role
from protocol.layout import AgentLayout
from protocol.node import NodeRuntime, Publishers
from protocol.schemas import AgentSpecMessage, SpacesMessage
from protocol.weights_delta import KEY_EVERY

log = logging.getLogger("l2c.critic")

INBOX_BATCH = 32
"""Messages taken from the inbox at most before the steps they complete are stored (a step is three or more)."""


@dataclass
class CriticNodeSettings:
    """What the critic node needs besides its learner (filled in by ``l2c critic``)."""

    team: list[str]
    """Every agent of the team, in the order of the critic's inputs."""
    seed: int = 0
    """Seed of the replay sampling (``deploy.build.seeds.sampling_seed``)."""
    learning_starts: int = 2_000
    """No updates until this many transitions were stored."""
    updates_per_step: float = 1.0
    """Update rounds per transition (update-to-data ratio)."""
    timeout_s: float = 30.0
    """The run's one timeout (``protocol.faults.Timeouts``): a round whose replies have not all come after a
    quarter of it is abandoned; requests and progress are sent again every ``resend_s`` meanwhile."""
    lockstep: bool = True
    """Agents wait for each step's update rounds; otherwise every step is stored as it comes and updates fit in."""
    max_backlog_rounds: int = 2
    """Without lockstep: update rounds owed at most (the rest of the update-to-data credit is dropped)."""
    send_slices: bool = False
    """Send the sampled observations themselves instead of their step ids (agents then keep nothing)."""
    update_wire_dtype: str = "float32"
    """How Q-gradients and observation slices travel (``LearnConfig.update_wire_dtype``): float32 or float16."""
    checkpoint_path: str = ""
    """Critic and counters are saved here on exit and every ``checkpoint_every`` transitions, once that step is done
    (its rounds in lockstep, its weights sent, the copies' statistics updated); the replay goes
    beside it (``<path>.replay/``, ``critic.replay_journal``): journaled before each progress report, compacted at
    each checkpoint, so a killed critic loses only the steps it had not yet reported."""
    checkpoint_every: int = 0
    """Save every this many transitions (0: only on exit)."""
    metrics_every: int = 100
    """Publish metrics at each step id of group 0 that is a multiple of this."""
    max_transitions: int = 0
    """Finish (checkpoint and exit) once this many transitions are stored and updated on (0: never)."""
    groups: int = 1
    """Rollout groups feeding this critic (simulators 0 .. groups - 1); their transitions share the replay."""
    actors_learn_at: str = "agents"
    """``LearnConfig.actors_learn_at``: agents (update rounds over the bus) or critic (its copies of the actors learn
    here; their weights go to the agents every ``actor_sync_every`` transitions)."""
    actor_sync_every: int = 1_000
    """``LearnConfig.actor_sync_every``."""
    actor_sync_key_every: int = KEY_EVERY
    """``LearnConfig.actor_sync_key_every``: every this many-th sending goes whole, the others as deltas."""

    def __post_init__(self) -> None:
        if not 1 <= self.groups <= keys.MAX_GROUPS:
            raise ValueError(f"groups must be in 1..{keys.MAX_GROUPS}, got {self.groups}")
        if self.actors_learn_at not in ACTOR_HOMES:
            raise ValueError(f"actors_learn_at must be one of {ACTOR_HOMES}, got {self.actors_learn_at!r}")
        if self.actor_sync_every < 1:
            raise ValueError(f"actor_sync_every must be >= 1, got {self.actor_sync_every}")
        if self.actor_sync_key_every < 0:
            raise ValueError(f"actor_sync_key_every must be >= 0, got {self.actor_sync_key_every}")


class CriticNode:
    """The critic's process: the bus around its ``CriticProtocol`` (the maths is ``critic.rounds``)."""

    def __init__(self, node: NodeRuntime, settings: CriticNodeSettings,
                 make_learner: Callable[[list[AgentLayout]], tuple[CentralCritic, ReplayBuffer]],
                 make_copies: Callable[[list[AgentLayout]], list[ActorCopy]] | None = None,
                 layout_of: Callable[[str, SpacesMessage], AgentLayout] | None = None) -> None:
        """``make_copies``: the copies of the agents' actors, with ``actors_learn_at = "critic"``. ``layout_of``: an
        agent's layout from its spaces as its simulator tells them (and the run's config); given, the critic asks the
        simulator, never the agents, so an agent's late or conflicting spec answer cannot hold its start-up (without
        it, each agent's spec answer is the layout)."""
        self.node = node
        self.s = settings
        self.team = list(settings.team)
        self.make_learner = make_learner
        self.layout_of = layout_of
        if settings.actors_learn_at == "critic" and make_copies is None:
            raise ValueError("actors_learn_at = critic needs make_copies")
        self.make_copies = make_copies if settings.actors_learn_at == "critic" else None
        self.protocol: CriticProtocol | None = None
        """Built by run() once every agent has told its layout (the learner's sizes depend on them)."""
        # Topics: subscribed before run() announces this node.
        self.publishers = Publishers(node)
        for g in range(settings.groups):
            self.publishers.declare(keys.CRITIC_PROGRESS, "main", group=g)
        wanted = [(keys.WEIGHTS_WANTED, "*")] if self.make_copies else []  # an agent asking for a key sending
        self.inbox = node.inbox(keys.OBSERVATION, "*", (keys.OUTCOME, keys.ENV_ID), (keys.BATCH_REPLY, "*"), *wanted,
                                groups=range(settings.groups), pull=True)
        streams = [keys.BATCH_REQUEST, keys.Q_GRADIENT] + ([keys.ACTOR_WEIGHTS] if self.make_copies else [])
        for stream in streams:
            for agent in self.team:
                self.publishers.declare(stream, agent)
        self.publishers.declare_metrics(keys.CRITIC_METRICS, "main")

    # ------------------------------------------------------------ what tests and reports read
    @property
    def critic(self) -> CentralCritic:
        return self.protocol.critic

    @property
    def replay(self) -> ReplayBuffer:
        return self.protocol.replay

    @property
    def copies(self) -> list[ActorCopy]:
        return self.protocol.copies

    @property
    def transitions(self) -> int:
        return self.protocol.transitions

    @property
    def action_dims(self) -> list[int]:
        return self.protocol.action_dims

    @property
    def counters(self) -> dict[str, int]:
        return self.protocol.counters

    @property
    def gradients_sent(self) -> int:
        return self.protocol.rounds.gradients_sent

    # ----------------------------------------------------------------- set-up
    def _ask_layouts(self) -> tuple[list[AgentLayout], list[tuple[int | None, int | None]]] | None:
        """Every agent's layout, and each group's simulator epoch and current step (asked of the simulator)."""
        if self.layout_of is not None:
            return self._layouts_from_simulator()
        specs: dict[str, AgentSpecMessage] = {}
        while not self.node.stopping and len(specs) < len(self.team):
            for agent in self.team:
                if agent not in specs:
                    key = keys.data_key(self.node.run, keys.AGENT_SPEC, agent)
                    spec = ask(self.node.session, key, AgentSpecMessage, self.node.bad, self.node.run, timeout=2.0)
                    if spec is not None:
                        specs[agent] = spec
            if len(specs) < len(self.team):
                log.info("critic: waiting for the specs of %s", sorted(set(self.team) - set(specs)))
        if len(specs) < len(self.team):
            return None
        starts = self._starts()
        if starts is None:
            return None
        return [dataclasses.replace(AgentLayout.from_spec_message(specs[a]), name=a) for a in self.team], starts

    def _spaces(self, agent: str, group: int) -> SpacesMessage | None:
        """What group ``group``'s simulator says of ``agent``'s spaces (asked until it answers; None: stopping)."""
        key = keys.data_key(self.node.run, keys.SPACES, agent, group)
        spaces = None
        while spaces is None and not self.node.stopping:
            spaces = ask(self.node.session, key, SpacesMessage, self.node.bad, self.node.run, timeout=2.0)
        return spaces

    def _starts(self) -> list[tuple[int | None, int | None]] | None:
        """Where the run is, each group's epoch and the step window's anchor: asked of its simulator, never taken
        from an agent (only the simulator's own messages may set an epoch: protocol.follower)."""
        starts: list[tuple[int | None, int | None]] = []
        for g in range(self.s.groups):
            spaces = self._spaces(self.team[0], g)
            if spaces is None:
                return None
            starts.append((spaces.epoch, spaces.step))
        return starts

    def _layouts_from_simulator(self) -> tuple[list[AgentLayout], list[tuple[int | None, int | None]]] | None:
        """Every agent's layout from what group 0's simulator says of its spaces (``layout_of``), and the starts."""
        layouts = []
        for agent in self.team:
            spaces = self._spaces(agent, 0)
            if spaces is None:
                return None
            layouts.append(self.layout_of(agent, spaces))
        starts = self._starts()
        return None if starts is None else (layouts, starts)

    def build(self, layouts: list[AgentLayout], starts: list[tuple[int | None, int | None]]) -> CriticProtocol:
        """The learner and the protocol state for ``layouts``, resumed from the checkpoint if there is one
        (``CheckpointError``: the role exits, code 78, and never overwrites the file)."""
        critic, replay = self.make_learner(layouts)
        copies = self.make_copies(layouts) if self.make_copies is not None else []
        self.protocol = CriticProtocol(self.s, self.node.run, self.node.bad, layouts, critic, replay, copies, starts)
        self.protocol.load_checkpoint()
        return self.protocol

    def run(self) -> int:
        self.node.announce()  # after subscribing: agents wait for this token before they start
        sims = {(Role.SIM, keys.instance_id(keys.ENV_ID, g)) for g in range(self.s.groups)}
        if not self.node.wait_for({(Role.AGENT, a) for a in self.team} | sims):
            return 0
        asked = self._ask_layouts()
        if asked is None:
            return 0
        machine = self.build(*asked)
        log.info("critic: ready (team %s, obs %s, actions %s, replay %d frames)", self.team, machine.obs_dims,
                 machine.action_dims, machine.replay.capacity)
        put = self.publishers.put
        with contextlib.ExitStack() as stack:
            stack.callback(machine.save_checkpoint)
            while not self.node.stopping and not machine.finished:
                due = machine.report_due()
                received = self.inbox.get(timeout=0.2 if due is None else max(0.0, due - time.monotonic()))
                if received is not None:
                    put(machine.handle(received.message, received.group))
                    for more in self.inbox.drain(limit=INBOX_BATCH - 1):  # what else waits: one advance for all
                        put(machine.handle(more.message, more.group))
                elif due is not None:
                    put(machine.send_unreported())  # caught up with the inbox: where it stands, in one message
                put(machine.advance())
                put(machine.heartbeat())
            put(machine.send_unreported())
        if machine.finished:
            log.info("critic: finished after %d transitions", machine.transitions)
        return 0

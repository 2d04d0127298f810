"""The agent process: wires topics to one ``AgentLearner`` (see ``protocol.keys`` for the contract).

One event loop, one inbox: the simulator's state/image/outcome for this agent,
the other agents' messages, and the critic's batch requests, Q-gradients and
progress all arrive in one queue, so the critic's requests are handled in the
order it sent them and nothing is ever waited for inside a Zenoh callback.

Per step ``t``: observe (abstract observation o_i(t), sent to the critic with
the action that led to it) -> in lockstep mode, serve the critic's update
round until its progress reaches ``t`` -> encoder update on its cadence ->
act (command on the onboard link, message to the others), unless ``t`` is
the last step of its episode. The numbers all come from pure calls the serial
trainer makes too: ``AgentLearner.round_actions`` / ``apply_q_gradient`` for the
update round and ``agents.messages`` for what the agent hears. What the agent keeps
of the protocol is the state machine ``agents.protocol.AgentProtocol`` (messages in,
what to send out): this node only moves messages between it and the bus.

Rollout groups (``groups`` > 1): the one agent process serves every group's simulator, one actor
for all (as in the paper). Everything of the lockstep is kept per group (``agents.lines.AgentLine``: the step
being assembled, the phase, the messages heard, the critic's progress, the epoch), the learner,
the update round and the store of what it sent (by ``protocol.keys.frame_key``) are shared,
and the groups that are ready to act together act in one batched forward pass.

What it believes follows ``protocol.trust``: messages of another epoch, step ids outside
the window, slices, images and gradients of the wrong shape, gradients that are not finite
or longer than ``max_q_gradient_norm``, and critic progress beyond what this agent has
observed are refused and counted (``node.bad``) and change nothing; a copy of what it holds
or handled lately (the simulator republishing the step it waits on, a peer resending its
message: ``protocol.faults``) is no refusal, and a republished step it has handled makes it
resend what it sent for it. A checkpoint that cannot be read or was made for other spaces is
refused with ``CheckpointError`` naming the file: the role exits (code 78, no restart) and
never overwrites it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from agents.learner import AgentLearner
from agents.protocol import AgentProtocol
from agents.sent_observations import SentObservations
from common.schedules import ACTOR_HOMES
from protocol import keys
from protocol.bus import ask, serve
from protocol.keys import Role
from protocol.node import NodeRuntime, Publishers
from protocol.schemas import AgentSpecMessage, SpacesMessage

log = logging.getLogger("l2c.agent")


@dataclass
class AgentNodeSettings:
    """What the agent node needs besides its learner (filled in by ``l2c agent``)."""

    agent_id: str
    """This agent's id (one of ``team``): the entity chunk of its keys and the sender of its messages."""
    team: list[str]
    """Every agent of the team in a fixed order; received messages are concatenated in it."""
    lockstep: bool = True
    """Wait for the critic's progress before acting (deterministic, same as the serial trainer)."""
    learning_starts: int = 2_000
    """Random actions until this many transitions were made."""
    encoder_every: int = 0
    """Encoder update every k transitions (0: none after the pre-training burst)."""
    timeout_s: float = 30.0
    """The run's one timeout (``protocol.faults.Timeouts``): a peer's message is given up after a quarter of
    it (zeros, the observation marked unheard), the critic's progress (lockstep) after half of it."""
    checkpoint_path: str = ""
    """Where the learner and counters are saved (on exit and every ``checkpoint_every``)."""
    checkpoint_every: int = 0
    """Save every this many transitions (0: only on exit)."""
    metrics_every: int = 100
    """Publish metrics every this many steps."""
    max_q_gradient_norm: float = 1e3
    """Refuse a Q-gradient with a per-sample norm above this (a forged or broken one)."""
    update_wire_dtype: str = "float32"
    """How the batch replies' actions travel (``LearnConfig.update_wire_dtype``): float32 or float16."""
    feature_dtype: str = "float16"
    """``LearnConfig.feature_dtype``: the observations sent to the critic carry their image features and heard
    messages rounded to it, as its replay stores them (the replay holds the same values; float16 travels at
    2 bytes a value)."""

    groups: int = 1
    """Rollout groups (simulators) this agent serves, each with its own lockstep; one learner for all."""
    actors_learn_at: str = "agents"
    """``LearnConfig.actors_learn_at``: agents (this agent serves the update rounds and steps its actor down the
    Q-gradients) or critic (it acts with the weights the critic sends, and refuses update-round traffic). With the
    actors at the critic the lockstep waits for the critic only at the steps whose weights are due
    (``common.schedules.sync_due``), and otherwise only while it is more than ``FREE_RUN_LEAD`` steps behind: nothing
    the critic does in between changes the actions, so the simulator and the agents step on while the critic stores
    and learns, and the run stays exactly the serial trainer's."""
    actor_sync_every: int = 1_000
    """``LearnConfig.actor_sync_every`` (with the actors at the critic)."""
    message_dropout: float = 0.0
    """``LearnConfig.message_dropout``: each message this agent would hear is dropped (zeros, the transition still
    stored) with this probability, on top of the task's link (``agents.link``)."""

    def __post_init__(self) -> None:
        if not 1 <= self.groups <= keys.MAX_GROUPS:
            raise ValueError(f"groups must be in 1..{keys.MAX_GROUPS}, got {self.groups}")
        if self.actors_learn_at not in ACTOR_HOMES:
            raise ValueError(f"actors_learn_at must be one of {ACTOR_HOMES}, got {self.actors_learn_at!r}")


class AgentNode:
    """One agent's process: the bus around its ``AgentProtocol`` (the maths is its ``AgentLearner``)."""

    def __init__(self, node: NodeRuntime, settings: AgentNodeSettings,
                 make_learner: Callable[[SpacesMessage], AgentLearner],
                 make_store: Callable[[AgentLearner], SentObservations] | None = None,
                 reset_seed: Callable[[int, int, int], int] | None = None) -> None:
        """``reset_seed``: (simulator seed, episode, group) -> the episode's reset seed (``deploy.build.seeds``), from
        which a lossy link's draws follow (``agents.protocol.AgentProtocol``)."""
        self.node = node
        self.reset_seed = reset_seed
        self.s = settings
        self.me = settings.agent_id
        self.make_learner = make_learner
        self.make_store = make_store
        self.protocol: AgentProtocol | None = None
        """Built by run() once the simulator has told this agent's spaces (the sizes depend on them)."""
        # Topics: subscribed before run() announces this node.
        self.inbox = node.inbox(keys.STATE, self.me, (keys.IMAGE, self.me), (keys.OUTCOME, keys.ENV_ID),
                                (keys.MESSAGE, "*"), (keys.BATCH_REQUEST, self.me), (keys.Q_GRADIENT, self.me),
                                (keys.ACTOR_WEIGHTS, self.me), (keys.CRITIC_PROGRESS, "main"),
                                groups=range(settings.groups))
        self.publishers = Publishers(node)
        for g in range(settings.groups):
            for stream in (keys.COMMAND, keys.MESSAGE, keys.OBSERVATION):
                self.publishers.declare(stream, self.me, group=g)
        self.publishers.declare(keys.BATCH_REPLY, self.me)
        if settings.actors_learn_at == "critic":
            self.publishers.declare(keys.WEIGHTS_WANTED, self.me)  # a delta it cannot decode: ask for it whole
        self.publishers.declare_metrics(keys.AGENT_METRICS, self.me)

    # ------------------------------------------------------------ what tests and reports read
    @property
    def learner(self) -> AgentLearner:
        return self.protocol.learner

    @property
    def counters(self) -> dict[str, int]:
        return self.protocol.counters

    @property
    def gradients_applied(self) -> int | None:
        return self.protocol.gradients_applied

    # ----------------------------------------------------------------- set-up
    def _learn_spaces(self) -> list[SpacesMessage] | None:
        """Every group's simulator's description of this agent's spaces (the same sizes in all groups)."""
        found: list[SpacesMessage] = []
        while not self.node.stopping and len(found) < self.s.groups:
            key = keys.data_key(self.node.run, keys.SPACES, self.me, len(found))
            spaces = ask(self.node.session, key, SpacesMessage, self.node.bad, self.node.run, timeout=2.0)
            if spaces is not None:
                found.append(spaces)
            else:
                log.info("%s: waiting for the simulator to describe my spaces (%s)", self.me, key)
        return found if len(found) == self.s.groups else None

    def build(self, spaces: SpacesMessage, *more: SpacesMessage) -> AgentProtocol:
        """The learner from group 0's ``spaces`` and the protocol state with each group's lockstep from its own
        (``more``: groups 1 ..), resumed from the checkpoint if there is one (``CheckpointError``: the role exits,
        code 78, and never overwrites the file)."""
        every = [spaces, *more]
        sizes = {(s.vector_dim, tuple(s.image_shape), s.action_dim) for s in every}
        if len(sizes) > 1:
            raise ValueError(f"{self.me}: the groups' simulators describe different spaces {sorted(sizes)}: "
                             "every group must run the same task")
        learner = self.make_learner(spaces)
        sent = self.make_store(learner) if self.make_store else None
        self.protocol = AgentProtocol(self.s, self.node.run, self.node.bad, learner, sent, every, self.reset_seed)
        self.protocol.load_checkpoint()
        return self.protocol

    def _spec(self) -> AgentSpecMessage:
        # The header carries where this agent is (group 0's epoch and step); the critic does not believe it: it asks
        # the simulator where the run is, and takes no epoch from an agent (protocol.follower).
        machine = self.protocol
        return dataclasses.replace(machine.learner.spec.spec_message(self.node.run), epoch=machine.epochs.epoch or 0,
                                   step=max(machine.assembler.current or 0, 0))

    # ------------------------------------------------------------------- run
    def run(self) -> int:
        if not self.node.wait_for({(Role.SIM, keys.instance_id(keys.ENV_ID, g)) for g in range(self.s.groups)}):
            return 0
        spaces = self._learn_spaces()
        if spaces is None:
            return 0
        machine = self.build(*spaces)
        put = self.publishers.put
        with contextlib.ExitStack() as stack:
            queryable = serve(self.node.session, keys.data_key(self.node.run, keys.AGENT_SPEC, self.me), self._spec)
            stack.callback(queryable.undeclare)
            if self.s.lockstep and not self.node.wait_for({(Role.CRITIC, "main")}):
                return 0
            stack.callback(machine.save_checkpoint)  # runs before the queryable goes
            # Only now may the simulator start stepping: everything this agent needs is subscribed.
            self.node.announce()
            spec = machine.learner.spec
            log.info("%s: ready (obs %d, action %d, message %d, camera %s, lockstep %s, groups %d)", self.me,
                     spec.obs_dim, spec.action_dim, spec.message_dim, machine.has_camera, self.s.lockstep,
                     self.s.groups)
            last_give_up = 0.0
            while not self.node.stopping:
                received = self.inbox.get(timeout=0.2)
                if received is not None:
                    put(machine.handle(received.message, received.group))
                # With nothing queued (a queued gradient is not lost), or at least every resend interval: a flood
                # keeps the inbox full, and giving up a gradient that then comes is corrected by the next request.
                if received is None or time.monotonic() - last_give_up > machine.timeouts.resend_s:
                    last_give_up = time.monotonic()
                    put(machine.give_up_lost_gradients(last_give_up))
                put(machine.advance())
        return 0

"""The encoder's pre-training burst on a thread, so that the agent (and, in a lockstep run, its peers) keeps
stepping while it runs.

At env step S (``AgentConfig.encoder_pretrain_step``) the learner hands a copy of its autoencoder, of the
autoencoder's optimiser and of the images it has seen to a thread, which runs the burst's N updates on them.
The learner goes on encoding with the autoencoder it had, and at step S + ``encoder_pretrain_lag`` takes the
trained copy. The thread runs as fast as the spare cores let it; at each step of the lag the agent makes sure
that it is not behind a steady pace (n/lag of the N updates done after n steps), and waits for it if it is.
So on a busy machine the agent's steps slow down for the lag instead of stopping the team for the whole burst
at its end, which a peer would wait out and then step without this agent's message.

Reproducible: the updates depend only on what was copied at S and on a seed drawn then from the learner's
generator, never on when the thread runs. The one-process trainer goes through the same calls, so it gets
the same encoders as the distributed run. A checkpoint taken while the thread runs holds the copied images
and the seed (``state_dict``), and the burst starts again from them on loading.
"""

from __future__ import annotations

import copy
import logging
import math
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from agents.image_buffer import ImageBuffer
from common.memory import release_freed_memory

if TYPE_CHECKING:
    from agents.learner import AgentLearner

log = logging.getLogger("l2c.agent")

AUTOENCODER_PARTS = ("encoder", "decoder", "feature_encoder", "ae_opt", "ae_sched", "target_mean")
"""What the burst trains, on its own copy, and hands back."""


class PretrainingBurst:
    """N autoencoder updates of a copy of ``learner``'s autoencoder on ``images``, on a thread."""

    def __init__(self, learner: AgentLearner, images: ImageBuffer, seed: int) -> None:
        self.images, self.seed = images, int(seed)
        self.updates = learner.config.encoder_pretrain_updates
        # A learner of its own, sharing nothing that the thread changes with the one that goes on acting:
        # the autoencoder parts are copied together, so the optimiser steps the copied parameters.
        self._copy = copy.copy(learner)
        for name, value in copy.deepcopy({name: getattr(learner, name) for name in AUTOENCODER_PARTS}).items():
            setattr(self._copy, name, value)
        self._copy.image_buffer = images
        self._copy.rng = np.random.default_rng(self.seed)
        self._copy.pretraining = None
        self.metrics: dict[str, float] = {}
        self.seconds = 0.0
        self.waited_s = 0.0
        """How long the agent waited for the thread to keep pace, in all."""
        self._done = 0
        self._progress = threading.Condition()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=f"pretrain-{learner.spec.name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        start = time.monotonic()
        try:
            for _ in range(self.updates):
                self.metrics = self._copy.encoder_step()
                with self._progress:
                    self._done += 1
                    self._progress.notify_all()
        except BaseException as err:  # handed to the learner's thread in keep_pace() or finish()
            self._error = err
        self.seconds = time.monotonic() - start
        with self._progress:
            self._progress.notify_all()

    def updates_done(self) -> int:
        with self._progress:
            return self._done

    def keep_pace(self, fraction: float) -> None:
        """Wait until ``fraction`` of the updates are done (or the thread has stopped)."""
        due = min(self.updates, math.ceil(fraction * self.updates))
        start = time.monotonic()
        with self._progress:
            self._progress.wait_for(lambda: self._done >= due or not self._thread.is_alive())
        self.waited_s += time.monotonic() - start

    def finish(self, learner: AgentLearner) -> dict[str, float]:
        """Wait for the thread, move the trained autoencoder into ``learner``; the burst's last metrics, with
        how long it ran and how long this call waited for it."""
        start = time.monotonic()
        self._thread.join()
        self.waited_s += time.monotonic() - start
        if self._error is not None:
            raise RuntimeError(f"{learner.spec.name}: the encoder's pre-training failed") from self._error
        for name in AUTOENCODER_PARTS:
            setattr(learner, name, getattr(self._copy, name))
        learner.encoder_updates += self.updates
        self._copy, self.images = None, ImageBuffer.closed_like(self.images)  # its images and working memory go,
        release_freed_memory()  # and are handed back to the system
        log.info("%s: the encoder's pre-training ran %.1f s beside the steps; the agent waited %.1f s for it to "
                 "keep pace", learner.spec.name, self.seconds, self.waited_s)
        return {**self.metrics, "s": self.seconds, "wait_s": self.waited_s}

    def state_dict(self) -> dict[str, Any]:
        """What restarts this burst: the copied images and the seed (the autoencoder is the learner's own,
        untouched until ``finish``)."""
        return {"seed": self.seed, "images": self.images.state_dict(), "capacity": self.images.capacity}

    @classmethod
    def resume(cls, learner: AgentLearner, state: dict[str, Any]) -> PretrainingBurst:
        images = ImageBuffer(int(state["capacity"]), learner.spec.image_shape)
        images.load_state_dict(state["images"])
        return cls(learner, images, state["seed"])

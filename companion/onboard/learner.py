"""Learning on board: PPO from the flight's own experience, beside the control loop.

The control loop acts with ``policy`` (sampled actions, as in training) and hands every
decision to ``record``; every ``learning.horizon`` decisions the batch goes to a learner
process (:mod:`companion.onboard.learner_process`), which runs the same ``PPO.update`` as offline
training on its own copy of the networks and optimiser, and writes the checkpoint. The
update used to run on a thread of this interpreter and stalled the setpoint stream for up
to 0.22 s through the GIL (issue 11 item 6); in another process no setpoint waits for it.

``poll`` (called by the control loop between decisions) copies the updated weights in
from shared memory when the learner has answered and adopts a newer global model when one
has come down. When the weights go to the server depends on ``rounds``:

- ``"update"`` (one long flight, ``companion fly --learn``): after every update, in the
  background, never blocking the loop;
- ``"episode"`` (many sorties, ``companion swarm``): at the end of every
  ``federation.round_period``-th episode (``end_episode``), with every update of those
  episodes in, as the offline trainer federates. The companion then waits (up to the
  round's deadline, on a synchronous server) for the round's global model and flies the
  next episode on it, as offline. Uploading after each update instead lost work: a
  synchronous round takes one upload per UAV, so a second update in the round was
  answered as a duplicate and overwritten by the global model, and an update running
  when the global model came was dropped.
A learner process that raises or dies is logged and restarted from the flying weights (its
optimiser state is lost), ``max_restarts`` times; after that the flight goes on without
learning. Nothing here raises into the control loop.
"""

from __future__ import annotations

import logging
import math
import threading
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from companion.core.policy import ActorCritic
from companion.core.ppo import PPOConfig, RolloutBuffer
from companion.core.step import arrival_value, learner_rewards
from companion.onboard.learner_process import LearnerFailed, LearnerProcess
from companion.onboard.tally import percentile
from fedserver.client import BackgroundClient
from fedserver.weights import NamedArrays
from missions import Mission

__all__ = ["OnboardLearner"]

log = logging.getLogger("companion.onboard.learner")

CLOSE_TIMEOUT_S = 120.0
"""How long ``close`` waits for a running update (s); one takes well under a second."""
ROUND_WAIT_MARGIN_S = 2.0
"""Seconds waited for a sync round's model beyond its deadline (the close, then the fetch)."""


class OnboardLearner:
    """PPO for one UAV in flight, with optional federation through a ``BackgroundClient``."""

    def __init__(
        self,
        policy: ActorCritic,
        mission: Mission,
        *,
        federation: BackgroundClient | None = None,
        checkpoint: Path | None = None,
        seed: int = 0,
        max_restarts: int = 3,
        rounds: Literal["update", "episode"] = "update",
    ) -> None:
        if policy.n_agents != 1:
            raise ValueError("the on-board learner flies one model")
        self.mission = mission
        self.policy = policy
        """The acting model (the control loop's)."""
        lc = mission.learning
        self.cfg = PPOConfig.from_learning(lc)
        self._buffer = RolloutBuffer(lc.horizon, 1, policy.obs_dim)
        self._arrival_value = arrival_value(lc)
        self._lock = threading.Lock()
        self._seed = seed
        self.federation = federation
        self.checkpoint = checkpoint
        self.max_restarts = max_restarts
        self.rounds = rounds
        self.global_version = 0
        self.updates = 0
        self.update_ms: list[float] = []
        self._diagnostics: list[dict[str, float | None]] = []
        self.uploads = 0
        self.globals_adopted = 0
        self.failures = 0
        """Learner processes that raised or died."""
        self.error: str | None = None
        """What the last failure was, for the flight's operator."""
        self._experience = 0
        self._gen = torch.Generator().manual_seed(seed)
        self._last: tuple[np.ndarray, int, float, float, bool] | None = None
        self._out = False  # an update is with the learner process
        self._global_while_out = False  # a global model came while it was
        self._proc: LearnerProcess | None = self._start()

    def _start(self) -> LearnerProcess:
        with self._lock:
            return LearnerProcess(
                self.policy, self.mission, checkpoint=self.checkpoint, seed=self._seed
            )

    @property
    def pid(self) -> int | None:
        """The learner process's pid (None once learning has stopped)."""
        return None if self._proc is None else self._proc.pid

    def act(self, state: np.ndarray) -> tuple[int, float, float]:
        """A sampled action for state (1, d): (action, log-prob, value)."""
        with self._lock:
            actions, logp, values = self.policy.act(state, self._gen)
        return int(actions[0]), float(logp[0]), float(values[0])

    def value(self, state: np.ndarray) -> float:
        with self._lock:
            return float(self.policy.values(state)[0])

    def record(
        self, state: np.ndarray, action: int, logp: float, value: float, learnable: bool
    ) -> None:
        """One decision: (1, d) state and the action flown.

        The transition is stored once the next state is known (``next_state``), with the
        action's reward, which needs the next ranging to tell a collision.
        """
        self._last = (state, action, logp, value, learnable)

    @property
    def pending(self) -> bool:
        """A recorded decision waits for its next state."""
        return self._last is not None

    def next_state(
        self,
        state: np.ndarray,
        *,
        reward: float,
        collided: bool,
        arrived: bool,
        cut: bool = False,
    ) -> None:
        """The state after the last recorded decision and that decision's Algorithm 2
        reward (collision penalty included: ``companion.core.perception.reward``, as offline);
        stores the transition, paid the arrived state's value when it arrived
        (``companion.core.step.learner_rewards``, as offline). ``cut``: the episode's time
        limit ended the trajectory at ``state``, whose value is bootstrapped (as offline)."""
        if self._last is None:
            return
        s, a, logp, v, learnable = self._last
        self._last = None
        terminal = collided or arrived
        done = terminal or cut
        r = float(learner_rewards(np.array([reward]), np.array([arrived]), self._arrival_value)[0])
        self._buffer.add(
            s,
            np.array([a]),
            np.array([logp], dtype=np.float32),
            np.array([v], dtype=np.float32),
            np.array([r], dtype=np.float32),
            np.array([done]),
            np.array([learnable]),
            np.array([self.value(state) if cut and not terminal else 0.0]),
        )
        self._experience += int(learnable)
        if not self._buffer.full:
            return
        if self._proc is not None and not self._out:
            last = 0.0 if done else self.value(state)
            try:
                self._proc.send_update(self._buffer, last)
                self._out = True
            except LearnerFailed as err:
                self._failed(err)
        # Sent, or dropped: the learner is still busy (or gone), so fly on.
        self._buffer.reset()

    @property
    def updating(self) -> bool:
        """An update is with the learner process, its result not yet taken in by ``poll``."""
        return self._out

    def poll(self) -> None:
        """Between decisions: adopt a finished update, upload it, adopt a newer global."""
        if self._proc is not None:
            try:
                answer = self._proc.reply()
                if answer is not None:
                    self._adopt_update(*answer)
            except LearnerFailed as err:
                self._failed(err)
        if self.federation is not None and not self._out:
            model = self.federation.latest()
            if model is not None and model.version > self.global_version:
                self.adopt_global(model.arrays, model.version)

    def _adopt_update(self, ms: float, stats: dict[str, float]) -> None:
        assert self._proc is not None  # only called with an answer from it
        self._out = False
        self.update_ms.append(ms)
        self.updates += 1
        log.debug("update %d: %.0f ms, %s", self.updates, ms, stats)
        finite = {k: v if math.isfinite(v) else None for k, v in stats.items()}
        self._diagnostics.append({"update": self.updates, "ms": round(ms, 1), **finite})
        if self._global_while_out:
            # The update started from the weights a global model has since replaced: its
            # result is dropped and the learner starts over from the global model.
            self._global_while_out = False
            with self._lock:
                self._proc.send_weights()
            return
        with self._lock:
            self._proc.take_weights()
        if self.rounds == "update":
            self._upload()

    def _upload(self) -> None:
        """The flying weights to the server (in the background), weighted by the learnable
        steps since the last upload. In a round with no update of its own a UAV still sends
        its weights, as offline, so that a synchronous round is never left waiting."""
        if self.federation is None:
            return
        self.federation.submit(
            self.policy.get_weights(0),
            base_version=self.global_version,
            experience=float(max(1, self._experience)),
        )
        self._experience = 0
        self.uploads += 1

    def settle(self) -> None:
        """Wait for the update with the learner process, if one is out, and take it in (a
        flight's end: its summary and log then count it). The first update of a flight
        waits for the process to start (importing torch: seconds on a busy computer), so
        a short flight can end with it still out."""
        if self._proc is None:
            return
        try:
            self._take_running_update(self._proc)
        except LearnerFailed as err:
            self._failed(err)

    def end_episode(self, episode: int) -> None:
        """After episode ``episode`` (0-based): the decision left without a next state is
        dropped and a running update is waited for and taken in. With ``rounds="episode"``,
        when a round is due (every ``federation.round_period`` episodes) the weights go up
        and, on a synchronous server, the round's global model is waited for up to the
        round's deadline and adopted; the next episode flies on it."""
        self._last = None
        self.settle()
        fed = self.mission.federation
        if self.rounds != "episode" or self.federation is None or (episode + 1) % fed.round_period:
            return  # ("update": the updates went up as they came)
        self._upload()
        if fed.server.mode != "sync":
            return
        # The round closes at the latest its deadline after its first upload (this one's,
        # if it was first): waited for that long and a little more for the fetch.
        wait_s = fed.server.round_deadline_s + ROUND_WAIT_MARGIN_S
        model = self.federation.wait_for_model(self.global_version, wait_s)
        if model is None:
            log.warning(
                "no global model newer than version %d within the round's deadline (%g s); "
                "flying on the local model",
                self.global_version,
                wait_s,
            )
            return
        self.adopt_global(model.arrays, model.version)

    def summary(self) -> dict[str, Any]:
        """The flight summary's ``learning`` part."""
        return {
            "updates": self.updates,
            "update_ms_p50": percentile(self.update_ms, 50),
            "uploads": self.uploads,
            "globals_adopted": self.globals_adopted,
            "global_version": self.global_version,
        }

    def take_diagnostics(self) -> list[dict[str, float | None]]:
        """The updates taken in since the last call, one record each for the flight log:
        ``update``, ``ms``, ``samples`` and PPO's diagnostics by CleanRL's names (NaN as None)."""
        taken, self._diagnostics = self._diagnostics, []
        return taken

    def adopt_global(self, weights: NamedArrays, version: int) -> None:
        """Fly and learn from a global model from now on."""
        with self._lock:
            self.policy.set_weights(0, weights)
        if self._out:
            self._global_while_out = True  # handed over when the update comes back
        elif self._proc is not None:
            try:
                with self._lock:
                    self._proc.send_weights()
            except LearnerFailed as err:
                self._failed(err)
        self.global_version = version
        self.globals_adopted += 1
        log.info("adopted global model version %d", version)

    def close(self) -> None:
        """Wait for a running update and keep the final weights; end the learner process."""
        proc = self._proc
        if proc is None:
            return
        try:
            self._take_running_update(proc)
        except LearnerFailed as err:
            self.failures += 1
            self.error = str(err)
            log.error("on-board learning: %s", err)
        self._proc = None
        self._out = False
        proc.stop()  # after any checkpoint write and load it was sent

    def _take_running_update(self, proc: LearnerProcess) -> None:
        """Wait (up to ``CLOSE_TIMEOUT_S``) for the update with the learner process, if
        any, and take it in; ``LearnerFailed`` when it does not answer."""
        if not self._out:
            return
        answer = proc.reply(CLOSE_TIMEOUT_S)
        if answer is None:
            raise LearnerFailed(
                f"the learner process (pid {proc.pid}) did not answer in "
                f"{CLOSE_TIMEOUT_S:.0f} s; its last update is lost"
            )
        self._adopt_update(*answer)

    def _failed(self, err: LearnerFailed) -> None:
        """Log a failed learner process; start a fresh one or stop learning."""
        self.failures += 1
        self.error = str(err)
        self._out = self._global_while_out = False
        if self._proc is not None:
            self._proc.kill()
        if self.failures > self.max_restarts:
            self._proc = None
            log.error(
                "on-board learning stopped after %d failure%s; the flight goes on with the "
                "current policy. %s",
                self.failures,
                "" if self.failures == 1 else "s",
                err,
            )
            return
        log.error(
            "on-board learning failed; restarting it from the flying weights, without its "
            "optimiser state (restart %d of %d). %s",
            self.failures,
            self.max_restarts,
            err,
        )
        try:
            self._proc = self._start()
        except Exception as exc:  # a learner that cannot start must not end the flight
            self._proc = None
            log.error("on-board learning stopped: the learner process did not start: %s", exc)

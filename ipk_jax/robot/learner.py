"""The learner of the robot's actor/learner split: the control loop (the actor) acts at its fixed
period with the newest parameters the learner published, and hands each transition to the
learner's queue; the learner runs the algorithm's jitted `observe` on every transition, in the
order they were taken (store, G SAC updates, model training and rollouts when due), and publishes
the state it reaches.

A thread, not a process. XLA runs a compiled program without holding the GIL, so the actor's
Python (serial I/O, detection, the small jitted `act`) goes on while an update or an ensemble
training runs: on this 2-core CPU a pure-Python loop beside a thread running ten 0.17 s jitted
calls kept its steps at p99 0.09 ms, max 12 ms (`benchmarks/realtime.py gil`). A thread shares the state without
copies: publishing is one reference assignment to an immutable pytree (the swap is atomic), and
what a checkpoint saves is the learner's state itself. A process would copy the networks (and,
for checkpoints, the replay buffers) across at every publication, compile every program twice and
need its own handling of Ctrl-C and faults.

Priority. By default the learner runs at the actor's priority (`--learner-nice 0`). One below it
is also below every other job on the host: when they take the cores, it is starved, and whenever
it is stopped while holding the GIL (flattening the state for a call, publishing) the actor waits
for it, a priority inversion. Beside two busy processes this cost the actor periods of up to
0.6 s and the learner most of its updates, against 0.25 s and G kept with the learner at the
actor's nice (docs/realtime.md, "Python's garbage collector, and other jobs on the host"). The actor's own work is small, and the
scheduler runs a thread that wakes from sleep ahead of busy ones.

For `--learner-nice N > 0`, XLA's threads follow the learner's nice: XLA:CPU runs a program's large
operations on its intra-op pool (`tf_XLAEigen`, one thread per core), which the learner thread's
nice does not reach, and with asynchronous dispatch (JAX's default on the CPU) the rest of each
program runs on a dispatch thread, not on the thread that called it. So the learner lowers XLA's
pool to its own nice while it runs (`lower_xla_pool`, undone by `close` where the OS allows), and
a robot process turns asynchronous dispatch off before JAX starts
(`compile_cache.configure_xla_flags(robot=True)`): each program then runs on the thread that
calls it, with no parallel work of its own left on the pool.

Pacing: the learner takes the transitions one by one, so it is paced by env steps. Each `observe`
runs the algorithm's G updates, so whenever the queue is empty the learner has done exactly G
updates per env step, as the lock-step loop does; while it is behind (an ensemble training takes
seconds), transitions wait in the queue and are learned from when it catches up. None is dropped
or merged: the replay buffer receives each transition exactly once, in order. The loop reports
what the learner achieved while each episode ran (`updates_per_step`, the queue's longest backlog)
and waits between episodes, for a logged time, until the queue is empty before a checkpoint.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from typing import Any, Callable


def nice_below_caller(levels: int) -> int:
    """The nice `levels` above the calling thread's (the actor's), at most 19 (Linux gives each
    thread its own nice), so that it is relative to however the process was started."""
    return min(19, os.getpriority(os.PRIO_PROCESS, 0) + levels)


XLA_POOL_THREAD = "tf_XLAEigen"  # the name XLA:CPU gives the threads of its intra-op pool


def xla_pool_threads() -> list[int]:
    """Native ids of XLA:CPU's intra-op pool threads in this process (Linux /proc; [] elsewhere or
    before JAX's backend starts)."""
    tids = []
    try:
        names = os.listdir("/proc/self/task")
    except OSError:
        return tids
    for tid in names:
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                if f.read().strip() == XLA_POOL_THREAD:
                    tids.append(int(tid))
        except (OSError, ValueError):
            pass  # a thread that ended meanwhile
    return tids


def lower_xla_pool(nice: int) -> dict[int, int]:
    """Set XLA's pool threads to at least `nice`; {thread: its previous nice} of those changed."""
    changed = {}
    for tid in xla_pool_threads():
        try:
            before = os.getpriority(os.PRIO_PROCESS, tid)
            if before < nice:
                os.setpriority(os.PRIO_PROCESS, tid, nice)
                changed[tid] = before
        except OSError:
            pass
    return changed


def restore_nice(previous: dict[int, int]) -> None:
    """Put threads back to their previous nice (raising priority again needs CAP_SYS_NICE or
    RLIMIT_NICE: without them the pool stays lowered, which only matters on a busy CPU)."""
    for tid, nice in previous.items():
        try:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
        except OSError:
            pass


class LearnerFailed(RuntimeError):
    """The learner's `observe` raised; the actor stops the run with this."""


class LearnerStalled(RuntimeError):
    """The learner did not empty its queue within the allowed wait."""


class Learner:
    """`observe(agent, transition, key, env_steps) -> (agent, metrics)` on every transition `put`,
    in a daemon thread, `nice_below` nice levels below the thread that makes it. `latest()` is the
    newest published (agent, transitions learned from). While it runs, XLA's pool threads are at
    the learner's nice (`lower_pool=False`: left as they are)."""

    lower_pool = True

    def __init__(self, observe: Callable, agent: Any, env_steps: int, nice_below: int = 0, name: str = "learner"):
        self._observe = observe
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._changed = threading.Condition()
        self._published = (agent, 0)
        self.env_steps = int(env_steps)  # of the last transition learned from
        self.submitted = 0
        self.learned = 0
        self.metrics: list[dict] = []  # of each `observe`, until `take_metrics`
        self.error: BaseException | None = None
        self.native_id: int | None = None  # the learner thread's, once it runs
        self.nice = nice_below_caller(nice_below)
        self._pool_nice = lower_xla_pool(self.nice) if self.lower_pool else {}
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    # ----------------------------------------------------------------------------------- actor
    def latest(self) -> tuple[Any, int]:
        """(the newest published agent, how many transitions it has learned from). One read of one
        reference: the actor never sees a half-swapped state."""
        self.check()
        return self._published

    @property
    def agent(self) -> Any:
        return self._published[0]

    def snapshot(self) -> tuple[Any, int]:
        """(the published agent, the env-step count of the last transition it learned from)."""
        with self._changed:
            return self._published[0], self.env_steps

    def put(self, transition, key, env_steps: int) -> None:
        """Queue one transition (with the key and the env-step count its `observe` takes)."""
        self.check()
        self.submitted += 1
        self._queue.put((transition, key, int(env_steps)))

    def backlog(self) -> int:
        """Transitions handed over and not yet learned from (the one in progress included)."""
        return self.submitted - self.learned

    def wait(self, timeout_s: float) -> float:
        """Block until every transition handed over is learned from; the seconds waited.
        LearnerStalled after `timeout_s`, LearnerFailed if `observe` raised."""
        t0 = time.perf_counter()
        with self._changed:
            done = self._changed.wait_for(lambda: self.error is not None or self.learned == self.submitted, timeout_s)
        self.check()
        if not done:
            raise LearnerStalled(
                f"the learner did not catch up within {timeout_s:g} s ({self.backlog()} transitions still queued)"
            )
        return time.perf_counter() - t0

    def take_metrics(self) -> list[dict]:
        with self._changed:
            taken, self.metrics = self.metrics, []
        return taken

    def check(self) -> None:
        if self.error is not None:
            raise LearnerFailed(f"the learner failed: {type(self.error).__name__}: {self.error}") from self.error

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=30.0)
        restore_nice(self._pool_nice)
        self._pool_nice = {}

    # --------------------------------------------------------------------------------- learner
    def _run(self) -> None:
        import jax

        self.native_id = threading.get_native_id()
        try:  # below the actor on a busy CPU (Linux sets a thread's own nice value)
            os.setpriority(os.PRIO_PROCESS, self.native_id, self.nice)
        except (OSError, AttributeError):
            pass
        agent = self._published[0]
        while True:
            item = self._queue.get()
            if item is None:
                return
            transition, key, env_steps = item
            try:
                agent, metrics = self._observe(agent, transition, key, env_steps)
                # Publish computed arrays only: an actor handed a state still being computed would
                # wait on the update in its own `act`.
                jax.block_until_ready((agent, metrics))
            except BaseException as err:  # noqa: BLE001  reported to the actor, which stops the run
                with self._changed:
                    self.error = err
                    self._changed.notify_all()
                return
            with self._changed:
                self.learned += 1
                self._published = (agent, self.learned)
                self.env_steps = env_steps
                self.metrics.append(metrics)
                self._changed.notify_all()

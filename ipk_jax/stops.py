"""Stop signals: Ctrl-C (SIGINT), and SIGTERM and SIGHUP taken as Ctrl-C is (what SLURM and other
schedulers send before a kill or at preemption, a closed terminal).

The handler only records a signal; the run acts on it at its own stop points (`check`, between an
epoch's chunks, between epochs, once a save is done), where a `KeyboardInterrupt` (`Terminated` for
SIGTERM and SIGHUP) is raised. An exception raised by a handler itself would be lost wherever Python
swallows one (a garbage-collector callback, `__del__`, a weakref callback) and could cut a write in
half; a recorded signal is neither. Only code written to be cut anywhere asks to be (`cuttable`:
a robot's episode, which stops its motors and keeps what it did).

A thread woken through `signal.set_wakeup_fd` answers at once, even while the main thread waits in
a compiled call: the first signal prints what will happen (`expect`), a second stops now (`exiting`:
after any save in flight, with the run's last words) where the run said how.

Only the standard library is imported here: `python -m ipk_jax.train` takes the signals before its
imports (which take seconds).
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from typing import Callable

from ipk_jax.exits import INTERRUPTED

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, taken as Ctrl-C is: the epoch under way is abandoned, the last finished
    one kept. The process then exits with status 128 + the signal's number (143, 129)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def stop_error(signum: int) -> KeyboardInterrupt:
    """What a stop signal raises: KeyboardInterrupt for Ctrl-C's SIGINT, `Terminated` for the others."""
    return KeyboardInterrupt() if signum == signal.SIGINT else Terminated(signum)


def signum_of(err: BaseException | None) -> int:
    """The signal a stop error stands for: `Terminated`'s, else Ctrl-C's SIGINT."""
    return err.signum if isinstance(err, Terminated) else signal.SIGINT


def exit_status(signum: int) -> int:
    """130 after Ctrl-C, 128 + the signal's number after SIGTERM (143) or SIGHUP (129)."""
    return INTERRUPTED if signum == signal.SIGINT else 128 + signum


def stopped_by(signum: int) -> str:
    """ "interrupted" after Ctrl-C, "terminated by SIGTERM" (SIGHUP) after a signal."""
    return "interrupted" if signum == signal.SIGINT else f"terminated by {signal.Signals(signum).name}"


class StopSignals:
    """The handler of the stop signals (see the module's docstring). `pending` is the first signal
    not yet taken (`take`); inside `held()` (a save) no stop point acts; inside `cuttable()` the
    handler raises at once."""

    def __init__(self):
        self.pending: int | None = None
        self.holding = 0
        self.cutting = 0
        self.stopping = False  # a stop was taken: the run is on its way out, later signals change nothing
        self.calls = 0  # of the handler
        self.seen = 0  # signals the watcher was woken by
        self.lock = threading.RLock()  # held by `held()` blocks: a stop now waits for the save in flight
        self.what: Callable[[], str] = lambda: "the run stops once the step under way ends"
        self.last_words: Callable[[int], str] | None = None
        self.answered = False
        self._answering = threading.Lock()
        self.watching = False  # whether a watcher thread answers (set_wakeup_fd was free)

    # ----------------------------------------------------------------------- the main thread
    def __call__(self, signum, frame):
        self.calls += 1
        if self.pending is None and not self.stopping:
            self.pending = signum
        # a second one stops now: the watcher ends the process where the run said how, else it is raised
        now = self.calls > 1 and not self.stopping and (self.last_words is None or not self.watching)
        if not self.holding and (self.cutting or now):
            raise stop_error(signum)

    def check(self) -> None:
        """A stop point: raise the pending stop signal's error (outside `held()`)."""
        if self.pending is not None and not self.holding and not self.stopping:
            raise stop_error(self.pending)

    def take(self) -> None:
        """The pending stop is being acted on: no stop point raises it again. Its line is said
        first where the watcher has not said it yet."""
        if self.pending is not None and not self.cutting:
            self.answer(self.pending)
        self.pending, self.stopping = None, True

    @contextlib.contextmanager
    def held(self):
        """Inside, a stop signal waits for the block to end (a save in flight finishes, and a second
        Ctrl-C's stop now waits for it), then is raised as at a stop point. One that left by an
        error stays pending."""
        with self.lock:
            self.holding += 1
            try:
                yield
            finally:
                self.holding -= 1
        self.check()

    @contextlib.contextmanager
    def cuttable(self):
        """Inside, the handler raises at once (outside `held()`): code written to be cut anywhere."""
        self.check()
        self.cutting += 1
        try:
            yield
        finally:
            self.cutting -= 1

    def expect(self, what: Callable[[], str]) -> None:
        """What the first signal's line says will happen (called when it comes), e.g. "the epoch
        under way ends in about 4 s and is dropped"."""
        self.what = what

    @contextlib.contextmanager
    def exiting(self, last_words: Callable[[int], str]):
        """Inside, a second signal stops the process now (status `exit_status`): after the save in
        flight, `last_words(signum)` (which may clean up) is printed and the process exits."""
        before, self.last_words = self.last_words, last_words
        try:
            yield
        finally:
            with self.lock:
                self.last_words = before

    # ----------------------------------------------------------------------- the watcher thread
    def answer(self, signum: int) -> None:
        """The first signal's line, once: what happens now. Printed from the watcher thread or by
        `take` in the main thread, never from the handler (which may run inside a write to stderr)."""
        with self._answering:
            if self.answered:
                return
            self.answered = True
        try:
            what = self.what()
        except Exception:  # noqa: BLE001  the line must come whatever the estimate's state
            what = "the run stops at its next stop point"
        again = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
        print(f"stopping: {what}; {again} again to stop now", file=sys.stderr, flush=True)

    def woken(self, signum: int) -> None:
        if signum not in STOP_SIGNALS or self.cutting or self.stopping:
            return  # another signal's wake-up, a cut-anywhere block's own, or a run already stopping
        self.seen += 1
        if self.seen == 1:
            self.answer(signum)
            return
        with self.lock:  # a save in flight finishes first; no other one starts
            if self.last_words is None or self.stopping:
                return
            line = self.last_words(signum)
            sys.stdout.flush()
            print(line, file=sys.stderr, flush=True)
            os._exit(exit_status(signum))

    def watch(self, fd: int) -> None:
        while True:
            try:
                data = os.read(fd, 64)
            except OSError:
                return
            if not data:  # the write end closed: the handlers are gone
                return
            for signum in data:
                self.woken(signum)


def current() -> StopSignals | None:
    """The `StopSignals` this process has installed (in the main thread), or None."""
    if threading.current_thread() is not threading.main_thread():
        return None
    for sig in STOP_SIGNALS:
        handler = signal.getsignal(sig)
        if isinstance(handler, StopSignals):
            return handler
    return None


def stop_point() -> None:
    """Act on a recorded stop signal here (raise its error), where one is installed and pending."""
    stops = current()
    if stops is not None:
        stops.check()


@contextlib.contextmanager
def stop_signals():
    """Inside, SIGINT, SIGTERM and SIGHUP are recorded by a `StopSignals` (yielded) and acted on at
    its stop points; a signal that is ignored (`nohup`, a background job's SIGINT) stays ignored.
    Nested, the one installed already is yielded (a signal it recorded is still pending). Elsewhere
    than the main thread (a thread of the Python API) nothing changes. The handlers before are
    restored after."""
    installed = current()
    if installed is not None:
        yield installed
        return
    stops = StopSignals()
    if threading.current_thread() is not threading.main_thread():
        yield stops
        return
    before = {}
    for sig in STOP_SIGNALS:
        old = signal.getsignal(sig)
        if old is not signal.SIG_IGN and (sig != signal.SIGINT or old is signal.default_int_handler):
            before[sig] = signal.signal(sig, stops)
    read, write = os.pipe()
    os.set_blocking(write, False)
    try:
        old_fd = signal.set_wakeup_fd(write, warn_on_full_buffer=False)
    except ValueError:
        old_fd = None
    if old_fd is not None and old_fd != -1:  # someone else's: leave it theirs, answer when the stop is taken
        signal.set_wakeup_fd(old_fd)
        old_fd = None
    watcher = None
    if old_fd is not None:
        stops.watching = True
        watcher = threading.Thread(target=stops.watch, args=(read,), name="stop-signals", daemon=True)
        watcher.start()
    try:
        yield stops
    finally:
        for sig, old in before.items():
            signal.signal(sig, old)
        if old_fd is not None:
            signal.set_wakeup_fd(old_fd)
        os.close(write)  # the watcher reads the end and returns
        if watcher is not None:
            watcher.join(timeout=5.0)  # it says what it read before the pipe closed
        os.close(read)


def seconds_left(at: float) -> str:
    """ "about N s" until the `time.perf_counter()` time `at` (at least 1)."""
    return f"about {max(1, round(at - time.perf_counter()))} s"

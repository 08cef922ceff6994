"""Signals during a run: the first Ctrl-C asks for a safe pause, the second aborts, SIGTERM aborts at once.

Signals reach only the main thread; a runner in a worker thread (``benchctl serve``) is asked for the same safe
pause through :meth:`Interrupts.request_stop`, which any thread may call.
"""

from __future__ import annotations

import contextlib
import threading


class Terminated(BaseException):
    """SIGTERM: raised in the main thread by the signal handler so that every safe-state block runs."""


class PromptInterrupted(BaseException):
    """A first Ctrl-C while the runner waits for the operator's answer: raised to cut the wait short (``input()``
    would otherwise go on reading, and the Ctrl-C would show nothing until the answer)."""


class Interrupts:
    """Signal state shared with the handlers: first Ctrl-C asks for a safe pause, the second aborts at once
    (KeyboardInterrupt), SIGTERM aborts at once (Terminated). ``armed`` False: only count (final bookkeeping)."""

    def __init__(self):
        self.sigint_count = 0
        self.handled = 0
        self.armed = True
        self._previous: dict = {}
        self._depth = 0
        self._deferred: BaseException | None = None
        self._waiting = 0
        self._lock = threading.Lock()
        self.source = "Ctrl-C"  # what asked for the pause: "Ctrl-C", or the caller of request_stop

    def _raise(self, exc: BaseException) -> None:
        if self._depth:
            self._deferred = self._deferred or exc  # raised when the critical section ends
        else:
            raise exc

    def on_sigint(self, signum=None, frame=None) -> None:
        self.source = "Ctrl-C"
        self.sigint_count += 1
        if not self.armed:
            return
        if self.sigint_count - self.handled >= 2:
            self._raise(KeyboardInterrupt())
        elif self._waiting:
            self._raise(PromptInterrupted())

    def request_stop(self, source: str = "Abort") -> None:
        """From any thread: ask for the safe pause a first Ctrl-C asks for (the runner brings the table to rest
        at its next check and asks its operator whether to go on)."""
        with self._lock:
            self.source = source
            self.sigint_count += 1

    @contextlib.contextmanager
    def waiting(self):
        """The runner waits for an answer inside: a first Ctrl-C raises :class:`PromptInterrupted` at once."""
        self._waiting += 1
        try:
            yield
        finally:
            self._waiting -= 1

    def mark_handled(self) -> None:
        """Every interrupt so far has been answered: the next Ctrl-C is a first one again."""
        self.handled = self.sigint_count

    def on_sigterm(self, signum=None, frame=None) -> None:
        if self.armed:
            self.armed = False
            self._raise(Terminated())

    @contextlib.contextmanager
    def critical(self):
        """A block a signal must not cut in two (a line being written to the run directory): an abort that
        arrives inside is raised when the block ends. Only the main thread (where handlers run) counts."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1
            if not self._depth and self._deferred is not None:
                exc, self._deferred = self._deferred, None
                raise exc

    def pending(self) -> bool:
        return self.sigint_count > self.handled

    def install(self) -> None:
        import signal

        self._previous = {signal.SIGINT: signal.signal(signal.SIGINT, self.on_sigint),
                          signal.SIGTERM: signal.signal(signal.SIGTERM, self.on_sigterm)}

    def restore(self) -> None:
        import signal

        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}

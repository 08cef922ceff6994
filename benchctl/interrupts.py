"""Signals during a run: the first Ctrl-C asks for a safe pause, the second aborts, SIGTERM aborts at once."""

from __future__ import annotations

import contextlib
import threading


class Terminated(BaseException):
    """SIGTERM: raised in the main thread by the signal handler so that every safe-state block runs."""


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

    def _raise(self, exc: BaseException) -> None:
        if self._depth:
            self._deferred = self._deferred or exc  # raised when the critical section ends
        else:
            raise exc

    def on_sigint(self, signum=None, frame=None) -> None:
        self.sigint_count += 1
        if self.armed and self.sigint_count - self.handled >= 2:
            self._raise(KeyboardInterrupt())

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

"""Stopping long work cleanly on Ctrl-C (SIGINT) or SIGTERM.

Inside `stop_on_signals()` either signal raises `Stopped`, a BaseException like
KeyboardInterrupt, so `except Exception` handlers never take it for a data problem. A
transaction written inside `signals_deferred()` is never cut short: a signal that arrives
meanwhile takes effect right after it, so the work stops between transactions and can say
exactly what it kept.

DuckDB turns an exception raised by a signal handler during a query into an error of its own
(`RuntimeError: Query interrupted`, or an InvalidInputException naming the Arrow scan it
stopped); `stopped_by` recognises it for what it is.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from dataclasses import dataclass

EXIT_BY_SIGNAL_BASE = 128  # the shell's convention: 130 after SIGINT, 143 after SIGTERM
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Stopped(BaseException):
    """The user (Ctrl-C) or the system (SIGTERM) asked the work to stop."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        """The shell's exit code for the signal: 128 + signum."""
        return EXIT_BY_SIGNAL_BASE + self.signum

    @property
    def how(self) -> str:
        """How the work stopped, for messages: "interrupted (Ctrl-C)" or "stopped by SIGTERM"."""
        return "interrupted (Ctrl-C)" if self.signum == signal.SIGINT else f"stopped by {signal.Signals(self.signum).name}"


class WorkStopped(Exception):
    """Long work (an ingest, a feature build) stopped before its end and kept what it had committed;
    the message says what, `exit_code` is the command's (130 after Ctrl-C, 143 after SIGTERM, 2 for a
    failing database). Not an FmaeError: a command reports it with that exit code. Each kind of work
    raises its subclass (`IngestStopped`, `FeatureBuildStopped`)."""

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code


@dataclass
class StopRequest:
    """The first stop signal received inside `stop_on_signals`, if any."""
    signum: int | None = None  # the first stop signal received, if any

    def check(self) -> None:
        """Raises Stopped if a stop signal was received. The handler's exception can be lost where it
        lands: DuckDB drops one raised while a query imports a module (waiting on the import lock of a
        module another thread is importing), and the query goes on. Long work calls this between its
        steps, so such a stop still ends it there."""
        if self.signum is not None:
            raise Stopped(self.signum)


# the requests of the stop_on_signals sections now open, innermost last: a nested section shares its
# enclosing one's request, so a stop received (and perhaps lost) outside is still seen inside
_open_requests: list[StopRequest] = []


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def stop_on_signals(signals: tuple[int, ...] = STOP_SIGNALS) -> Iterator[StopRequest]:
    """`signals` (SIGINT and SIGTERM) raise Stopped inside (main thread only; elsewhere a no-op); a
    signal left out keeps its handler (SIGINT: Python's KeyboardInterrupt). Nested inside
    another such section, the request is the enclosing one's (the handlers are put in again: code run
    in between, Ray's init, may have replaced them)."""
    if not _in_main_thread():
        yield StopRequest()
        return
    request = _open_requests[-1] if _open_requests else StopRequest()

    def handler(signum: int, frame) -> None:
        if request.signum is None:
            request.signum = signum
        raise Stopped(signum)

    # a signal ignored by whoever started us (nohup, a background job) stays ignored
    previous = {s: signal.signal(s, handler) for s in signals if signal.getsignal(s) is not signal.SIG_IGN}
    _open_requests.append(request)
    try:
        yield request
    finally:
        _open_requests.pop()
        for s, h in previous.items():
            signal.signal(s, h)


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """A stop signal received inside takes effect (through the handler installed before) on the way out."""
    if not _in_main_thread():
        yield
        return
    received: list[int] = []
    previous = {
        s: signal.signal(s, lambda signum, frame: received.append(signum))
        for s in STOP_SIGNALS
        if signal.getsignal(s) is not signal.SIG_IGN
    }
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        if received:
            handler = signal.getsignal(received[0])
            if callable(handler):
                # called here rather than re-raised: the interpreter runs a raised signal's handler at
                # its next check, which may fall in a finaliser that swallows the handler's exception
                handler(received[0], None)
            else:
                signal.raise_signal(received[0])  # the default action, by the disposition just restored


def stopped_by(exc: BaseException, request: StopRequest) -> Stopped | None:
    """The stop behind `exc`: exc itself, KeyboardInterrupt, or whatever error a stop signal caused
    on its way out (DuckDB wraps an exception raised in a query, "Query interrupted" or
    "... failed: Stopped: SIGINT"): once a stop was asked for, stopping is the story."""
    if isinstance(exc, Stopped):
        return exc
    if isinstance(exc, KeyboardInterrupt):
        return Stopped(signal.SIGINT)
    if request.signum is not None:
        return Stopped(request.signum)
    return None

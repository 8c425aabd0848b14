"""stop_on_signals / signals_deferred: a stop signal becomes Stopped, never inside a deferred section."""

from __future__ import annotations

import os
import signal

import duckdb
import pytest

from fmae_eval.stopping import (
    Stopped,
    StopRequest,
    signals_deferred,
    stop_on_signals,
    stopped_by,
)

pytestmark = pytest.mark.slow  # signals


def test_a_deferred_signal_takes_effect_on_the_way_out() -> None:
    done = []
    with stop_on_signals() as request, pytest.raises(Stopped) as stopped:
        with signals_deferred():
            os.kill(os.getpid(), signal.SIGTERM)
            done.append("the transaction finished")
        done.append("never")
    assert done == ["the transaction finished"]
    assert stopped.value.exit_code == 143 and request.signum == signal.SIGTERM
    assert stopped.value.how == "stopped by SIGTERM"


def test_handlers_are_restored() -> None:
    before = signal.getsignal(signal.SIGINT)
    with stop_on_signals(), signals_deferred():
        pass
    assert signal.getsignal(signal.SIGINT) is before
    with pytest.raises(KeyboardInterrupt):  # the usual Ctrl-C again
        os.kill(os.getpid(), signal.SIGINT)


def test_an_ignored_signal_stays_ignored() -> None:
    previous = signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        with stop_on_signals():
            os.kill(os.getpid(), signal.SIGTERM)
            with signals_deferred():
                os.kill(os.getpid(), signal.SIGTERM)
    finally:
        signal.signal(signal.SIGTERM, previous)


def test_errors_a_stop_caused_are_the_stop() -> None:
    asked = StopRequest(signal.SIGINT)
    wrapped = duckdb.InvalidInputException("counting the rows of the object registered as 'x' failed: Stopped: SIGINT")
    assert stopped_by(wrapped, asked).exit_code == 130
    assert stopped_by(RuntimeError("Query interrupted"), asked).exit_code == 130
    assert stopped_by(KeyboardInterrupt(), StopRequest()).exit_code == 130
    assert stopped_by(ValueError("a real error"), StopRequest()) is None

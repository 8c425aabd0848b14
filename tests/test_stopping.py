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



@pytest.mark.parametrize("raised", [KeyboardInterrupt(), duckdb.InterruptException("INTERRUPT Error"),
                                    RuntimeError("Query interrupted")], ids=["python", "duckdb", "duckdb-arrow"])
def test_ctrl_c_inside_a_command_is_one_line(raised: BaseException, capsys) -> None:
    """However Ctrl-C surfaces (Python, or DuckDB mid-query), a command's user_errors says it in one line."""
    import typer

    from fmae_eval.commands.common import user_errors

    with pytest.raises(typer.Exit) as leaving:
        with user_errors(interrupted="the query was stopped"):
            raise raised
    assert leaving.value.exit_code == 130
    assert capsys.readouterr().err.strip() == "error: interrupted (Ctrl-C): the query was stopped"


def test_other_errors_are_not_taken_for_ctrl_c() -> None:
    from fmae_eval.commands.common import user_errors

    with pytest.raises(RuntimeError, match="something else"):
        with user_errors(interrupted="the query was stopped"):
            raise RuntimeError("something else")


def test_ctrl_c_while_starting_is_one_line(monkeypatch, capsys) -> None:
    """Ctrl-C during the command line's imports (they take a moment) ends in one line, exit 130."""
    import importlib.abc
    import sys

    from fmae_eval.__main__ import main

    class Interrupting(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "fmae_eval.cli":
                raise KeyboardInterrupt
            return None

    monkeypatch.delitem(sys.modules, "fmae_eval.cli", raising=False)
    monkeypatch.setattr(sys, "meta_path", [Interrupting(), *sys.meta_path])
    with pytest.raises(SystemExit) as leaving:
        main()
    assert leaving.value.code == 130
    assert capsys.readouterr().err == "error: interrupted (Ctrl-C) while starting; nothing was done\n"


def test_a_stop_lost_where_it_landed_is_still_seen_by_a_nested_section() -> None:
    """The handler's exception swallowed (as DuckDB swallows it inside a query): the request keeps the stop,
    and a section opened inside (the writing loop inside the engine's) shares that request."""
    import contextlib

    with stop_on_signals() as outer:
        with contextlib.suppress(Stopped):
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(1000):
                pass
        with stop_on_signals() as inner:
            assert inner is outer
            with pytest.raises(Stopped) as stopped:
                inner.check()
    assert stopped.value.exit_code == 143
    with stop_on_signals() as fresh:
        fresh.check()  # a new section outside starts with no stop
        assert fresh.signum is None


@pytest.mark.parametrize("signum, exit_code, how", [(signal.SIGINT, 130, "interrupted (Ctrl-C)"),
                                                    (signal.SIGTERM, 143, "stopped by SIGTERM")])
def test_a_stop_signal_during_a_query_is_one_line(signum, exit_code, how, tmp_path) -> None:
    """`fmae sql` mid-query: Ctrl-C or SIGTERM ends it in one line, 130 / 143. DuckDB usually cuts the query at
    once; sometimes (seen under load with SIGTERM) the stop takes effect only when the query returns, so the
    query is one of seconds (6-7 s on this project's machines), never minutes."""
    import threading
    import time

    from typer.testing import CliRunner

    from fmae_eval.cli import app
    from fmae_eval.database.db import connect

    db = tmp_path / "q.duckdb"
    connect(db).close()  # fmae's tables in place: the command goes straight to the query
    before = signal.getsignal(signal.SIGTERM)

    def stop_once_running() -> None:
        deadline = time.monotonic() + 60
        # the command's own SIGTERM handler in place: it has started, its query comes next
        while signal.getsignal(signal.SIGTERM) is before and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.5)  # the query running
        if signal.getsignal(signal.SIGTERM) is not before:
            os.kill(os.getpid(), signum)

    stopper = threading.Thread(target=stop_once_running)
    stopper.start()
    try:
        result = CliRunner().invoke(app, ["sql", "select count(*) from range(1500000000) t(i) where i % 7 = 3",
                                          "--db", str(db)])
    finally:
        stopper.join()
    assert signal.getsignal(signal.SIGTERM) is before  # restored
    assert result.exit_code == exit_code, result.output
    assert result.output.strip() == f"error: {how}: the query was stopped; a single statement is undone whole"


def test_ctrl_c_inside_a_migration_takes_effect_once_the_schema_is_whole(tmp_path, monkeypatch) -> None:
    """Ctrl-C landing while a new database's migrations run: KeyboardInterrupt once they are all applied
    (not a migration's aborted transaction reported as a broken schema file), and the schema is whole."""
    from fmae_eval import sql
    from fmae_eval.database import schema

    real = sql.migrations()
    middle = real[len(real) // 2].version

    class CtrlCInTheMiddle(list):
        def __iter__(self):
            for migration in super().__iter__():
                if migration.version == middle:
                    os.kill(os.getpid(), signal.SIGINT)
                    for _ in range(1000):  # the interpreter's next check: here, were the signal not deferred
                        pass
                yield migration

    monkeypatch.setattr(schema.sql, "migrations", lambda: CtrlCInTheMiddle(real))
    con = duckdb.connect(str(tmp_path / "new.duckdb"))
    with pytest.raises(KeyboardInterrupt):
        schema.apply_schema(con, tmp_path / "new.duckdb")
    applied = [row[0] for row in con.execute("select version from schema_version order by 1").fetchall()]
    assert applied == [m.version for m in real]
    con.close()

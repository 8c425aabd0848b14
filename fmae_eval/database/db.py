"""The one handle on an fmae DuckDB file: `Database`.

The CLI makes a `Database` from `--db` and passes it down; every layer opens the file through
it, read-only (any number of processes at once) or for writing (one process), so the checks
live in one place:

- the path must be a DuckDB database file or a new path: never `:memory:`, a URL such as
  ``md:name`` (DuckDB would fetch an extension for it), a folder, or a file of another kind
  (checked by its magic bytes before DuckDB sees it);
- a lock held by another process raises `DatabaseLockedError` naming the holder;
- every open goes through sandbox.py's `open_duckdb`: no replacement scans or extension autoload,
  and a read-only open (or a write open asked `closed=True`) reaches no file but the database;
- a write open applies the schema: the SQL constants (macros such as ``av2_miss_threshold_m()``),
  the table migrations of ``schemas/`` not yet recorded in ``schema_version`` (each once, in its
  own transaction, with the backfill of what it adds from the rows already there, `BACKFILLS`),
  then the views of ``schemas/views/``; constants and views are re-created every time so a fixed
  definition reaches existing databases. A read-only open defines the same constants and
  views as temporary objects, which take precedence over the stored ones, so readers of an old
  file see current definitions too. A database made by a newer fmae is refused.

Schema application lives in schema.py, a Parquet export folder's reading in parquet_folder.py,
and `transaction` / `registered`, the two context managers every writer uses, in transaction.py.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import duckdb

from fmae_eval.database import parquet_folder
from fmae_eval.database.holders import process_command
from fmae_eval.database.sandbox import open_duckdb
from fmae_eval.database.schema import (
    apply_schema,
    check_version,
    define_sql_objects,
    known_versions,
    missing_metric_columns,
    pending_migrations,
)
from fmae_eval.errors import FmaeError, first_line
from fmae_eval.files import DUCKDB_MAGIC, DUCKDB_MAGIC_OFFSET, is_duckdb_file

_LOCK_HOLDER = re.compile(r"Conflicting lock is held in (.+?) \(PID (\d+)\)")
_URL_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]+:")

class DatabaseLockedError(FmaeError):
    """Another process holds the file (DuckDB allows one writer or many readers)."""

    def __init__(self, path: Path, holder: str | None, pid: int | None) -> None:
        who = f" ({holder}, PID {pid})" if holder else ""
        super().__init__(f"{path}: the database is locked by another process{who}; wait for it to finish or "
                         "stop it, then retry")
        self.path = path
        self.holder = holder
        self.pid = pid


def explain_open_error(path: Path, exc: duckdb.Error) -> FmaeError:
    """The FmaeError for a failed DuckDB open of `path`: locked (naming the holder), not a database, or other."""
    text = str(exc)
    lock = _LOCK_HOLDER.search(text)
    if lock is not None:
        pid = int(lock.group(2))  # DuckDB names the holder by its executable: the interpreter, for Python
        return DatabaseLockedError(path, process_command(pid) or lock.group(1), pid)
    if "lock" in text.lower():
        return DatabaseLockedError(path, None, None)
    if "different configuration" in text:
        return FmaeError(f"{path}: already open in this process for another use (DuckDB shares one open per file); "
                         "close that connection first")
    if "not a valid DuckDB database" in text or "Unable to open database" in text or "database file" in text:
        return FmaeError(f"{path}: not a DuckDB database file; pass a new path or an fmae .duckdb file")
    return FmaeError(f"{path}: cannot open the database: {first_line(exc)}")


@dataclass(frozen=True)
class Database:
    """An fmae database file. Cheap to make and to pickle (it holds only the path)."""

    path: Path

    def __init__(self, path: Path | str) -> None:
        text = str(path)
        if text == ":memory:" or text.startswith(":memory:"):
            raise FmaeError(f"--db {text}: an in-memory database would be lost when the command ends; "
                            "pass a file path such as fmae.duckdb")
        if _URL_SCHEME.match(text) and not Path(text).exists():
            raise FmaeError(f"--db {text}: looks like a URL; fmae works on local DuckDB files only, "
                            "pass a file path such as fmae.duckdb")
        object.__setattr__(self, "path", Path(path))

    def __str__(self) -> str:
        return str(self.path)

    def __fspath__(self) -> str:
        return str(self.path)

    @property
    def wal_path(self) -> Path:
        """The DuckDB write-ahead log beside the file (`<name>.wal`)."""
        return self.path.with_name(self.path.name + ".wal")

    def exists(self) -> bool:
        """Whether the path is a database file or a Parquet export folder."""
        return self.path.is_file() or self.is_export()

    def is_export(self) -> bool:
        """A folder written by `fmae export parquet`: opened read-only, as DuckDB views over its files."""
        return parquet_folder.is_export(self.path)

    def require(self) -> "Database":
        """Raises unless the database exists (commands that read what ingest wrote)."""
        if not self.exists():
            raise FmaeError(f"{self.path}: no such database; create it with `fmae ingest av2 PATH --db {self.path}`")
        return self

    def check_file(self) -> None:
        """Raises unless the path is a DuckDB file or a new file in an existing folder (opens nothing)."""
        path = self.path
        if path.is_dir() and self.is_export():
            return
        if path.is_dir():
            raise FmaeError(f"{path}: is a folder, not a database file; pass a file path such as {path}/fmae.duckdb")
        if not path.exists():
            if not path.parent.is_dir():
                raise FmaeError(f"{path}: folder {path.parent} does not exist; create it first")
            return
        if not path.is_file():  # a FIFO or a device: never opened, a read could block or never end
            raise FmaeError(f"{path}: not a regular file, so not a database file; pass a new path or an fmae .duckdb file")
        try:
            with open(path, "rb") as handle:
                head = handle.read(DUCKDB_MAGIC_OFFSET + len(DUCKDB_MAGIC))
        except OSError as exc:
            raise FmaeError(f"{path}: cannot read the file ({exc.strerror}); check its permissions") from None
        if head and head[DUCKDB_MAGIC_OFFSET:] != DUCKDB_MAGIC:
            raise FmaeError(f"{path}: not a DuckDB database file; pass a new path or an fmae .duckdb file")

    def connect(self, *, read_only: bool, closed: bool | None = None, folders: Sequence[Path] = (),
                files: Sequence[Path] = (), sql_objects: bool = True) -> duckdb.DuckDBPyConnection:
        """Opens the file; the caller closes the connection (or use `reader()` / `writer()`).

        A write open creates the file if needed and brings its schema up to date. A read-only
        open is *closed* (sandbox.py): SQL on it reads and writes nothing but this database and
        the `folders` and `files` named (no other file, URL or extension; no ATTACH, COPY or
        INSTALL), and cannot change a setting. ``closed=True`` closes a write open the same way
        (`fmae sql --write`, `fmae merge`); ``closed=False`` opens a read-only one without it.
        ``sql_objects=False``: a read-only open without fmae's constants, macros and views (a read of the
        stored tables alone, such as predict's chunk reads; defining them is most of an open's cost).
        """
        if closed is None:
            closed = read_only
        if read_only:
            self.require()
        self.check_file()
        if self.is_export():
            return self._open_export(read_only, folders, files)
        con = self._open(read_only, closed, folders, files)
        try:
            check_version(con, self.path)
            if read_only and (pending_migrations(con) or missing_metric_columns(con)):
                # made by an older fmae: the current views need its newer tables and columns, so the
                # schema is brought up to date once (a short write open), then the file is read
                con.close()
                self.connect(read_only=False).close()
                con = self._open(read_only, closed, folders, files)
            if not read_only:
                apply_schema(con, self.path)
            elif sql_objects:
                define_sql_objects(con, temporary=True)
        except BaseException:
            con.close()
            raise
        return con

    def _open(self, read_only: bool, closed: bool, folders: Sequence[Path],
              files: Sequence[Path]) -> duckdb.DuckDBPyConnection:
        try:
            return open_duckdb(str(self.path), read_only=read_only, closed=closed, folders=folders, files=files)
        except duckdb.Error as exc:
            raise explain_open_error(self.path, exc) from exc

    def _open_export(self, read_only: bool, folders: Sequence[Path], files: Sequence[Path]) -> duckdb.DuckDBPyConnection:
        if not read_only:
            raise FmaeError(f"{self.path}: is a Parquet export (`fmae export parquet`), which is read-only; write to "
                            "the database it was exported from")
        newer = [v for v in parquet_folder.read_manifest(self.path).get("schema_versions", []) if v not in known_versions()]
        if newer and max(newer) > max(known_versions()):
            raise FmaeError(f"{self.path}: exported by a newer fmae (schema version {max(newer)}, this one knows up "
                            f"to {max(known_versions())}); upgrade fmae to read it")
        return parquet_folder.open_export(self.path, folders=folders, files=files)

    @contextmanager
    def reader(self, *, folders: Sequence[Path] = ()) -> Iterator[duckdb.DuckDBPyConnection]:
        """A read-only connection (closed to everything but the database and `folders`), closed on exit."""
        con = self.connect(read_only=True, folders=folders)
        try:
            yield con
        finally:
            con.close()

    @contextmanager
    def writer(self) -> Iterator[duckdb.DuckDBPyConnection]:
        """A writable connection, closed on exit."""
        con = self.connect(read_only=False)
        try:
            yield con
        finally:
            con.close()

    def refuse_as_output(self, out: Path, option: str = "--out", inputs: tuple[Path, ...] = (),
                         force: bool | None = None) -> None:
        """Raises when writing `out` would overwrite this database, its WAL or one of `inputs`, or
        another DuckDB database unless `force` (`refuse_database_overwrite`)."""
        protected = [(self.path, "the database"), (self.wal_path, "the database's write-ahead log")]
        protected += [(Path(p), "an input of this command") for p in inputs]
        target = Path(out)
        for path, what in protected:
            if _same_file(target, path):
                raise FmaeError(f"{option} {out}: is {what} ({path}); choose another output file")
        refuse_database_overwrite(target, option, force)


def refuse_database_overwrite(out: Path, option: str = "--out", force: bool | None = None) -> None:
    """Raises FmaeError when `out` is an existing DuckDB database (its header's magic bytes), which
    no output of fmae may replace unless `force`. `force` None: the command has no --force (the
    error then only says to choose another file)."""
    if force or not is_duckdb_file(out):
        return
    how = "choose another file" + (", or pass --force to overwrite it" if force is not None else "")
    raise FmaeError(f"{option} {out}: is an existing DuckDB database, which this would overwrite; {how}")


def _same_file(a: Path, b: Path) -> bool:
    try:
        if a.exists() and b.exists():
            return a.samefile(b)
    except OSError:
        pass
    return a.resolve() == b.resolve()


def connect(path: Path | str, read_only: bool = False) -> duckdb.DuckDBPyConnection:
    """`Database(path).connect(read_only=...)`: for scripts, benchmarks and tests."""
    return Database(path).connect(read_only=read_only)

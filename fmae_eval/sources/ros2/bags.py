"""ROS 2 bags as logs: a `.mcap` file, a `.db3` file, or a rosbag2 folder (metadata.yaml and its
`.mcap` or `.db3` files, read in the order metadata.yaml lists them).

`BagReader` is the log reader of MCAP files (fmae_eval/ingest/logs: sorting, 10 Hz alignment, the
same errors) with the bag's files as its record source: an MCAP file's records as they are, a
`.db3` file's topics as Schema and Channel records (the definition from its
`message_definitions` table, Iron and later, else none: the decoder then uses the shipped ones)
and its rows, in timestamp order, as Message records. Offsets in messages are byte offsets in
an MCAP file and message row ids in a `.db3` file, with the file named when the bag has several.
"""

from __future__ import annotations

import os
import sqlite3
from collections.abc import Iterator, Sequence
from pathlib import Path

from fmae_eval.errors import FmaeError
from fmae_eval.failures import one_line
from fmae_eval.files import METADATA_SIZE_LIMIT_BYTES, check_regular, display_path, open_regular, read_regular
from fmae_eval.ingest.logs.decoding import Decoder
from fmae_eval.ingest.logs.mcap_files import McapFileReader, count_mcap_frames
from fmae_eval.ingest.logs.stream import LogProblem, LogSettings, MetadataRule
from fmae_eval.sources.ros2.decoders import AUTOWARE

METADATA = "metadata.yaml"
BAG_FILES = (".mcap", ".db3")


def _read_only_uri(path: Path) -> str:
    """A read-only SQLite URI for `path`: percent-encoded, so `?`, `#` or `%` in a name stay part of it."""
    return Path(path).absolute().as_uri() + "?mode=ro"


def discover_bags(paths: list[Path]) -> list[Path]:
    """The bags given: `.mcap` / `.db3` files and rosbag2 folders, or those inside the folders given."""
    bags: list[Path] = []
    for path in paths:
        if not path.exists():
            raise FmaeError(f"{display_path(path)}: no such file or folder; give ROS 2 bags (.mcap, .db3 or "
                            "rosbag2 folders with metadata.yaml)")
        if path.is_dir() and (path / METADATA).is_file():
            found = [path]
        elif path.is_dir():
            folders = sorted(p.parent for p in path.rglob(METADATA))
            loose = sorted(p for p in path.rglob("*") if p.suffix in BAG_FILES
                           and not any(f in p.parents for f in folders))
            found = sorted([*folders, *loose])
            if not found:
                raise FmaeError(f"{display_path(path)}: no ROS 2 bag in it (.mcap, .db3, or a folder with "
                                f"{METADATA})")
        else:
            found = [path]
        bags.extend(Path(os.path.abspath(p)) for p in found)
    return list(dict.fromkeys(bags))


def _bag_information(bag: Path) -> dict:
    """metadata.yaml's rosbag2_bagfile_information (read only as a regular file of at most
    METADATA_SIZE_LIMIT_BYTES); raises LogProblem naming the bag when it cannot be used."""
    from ruamel.yaml import YAML  # lazy: ruamel.yaml: only for rosbag2 folders

    try:
        text = read_regular(bag / METADATA, METADATA_SIZE_LIMIT_BYTES, f"a rosbag2 {METADATA}").decode("utf-8")
        info = YAML(typ="safe").load(text)["rosbag2_bagfile_information"]
        if not isinstance(info, dict):
            raise ValueError("rosbag2_bagfile_information is not a mapping")
        return info
    except Exception as exc:
        raise LogProblem("read_log", f"{METADATA} of {display_path(bag)} cannot be read ({one_line(exc)}); a "
                                     "rosbag2 folder's metadata.yaml lists its files") from exc


def _listed_file(bag: Path, folder: Path, entry: str) -> Path:
    """The file a relative_file_paths entry names: a regular file inside the bag's folder once every
    link is resolved; raises LogProblem naming the bag and the entry otherwise."""
    where = f"{METADATA} of {display_path(bag)} lists"
    if not entry:
        raise LogProblem("read_log", f"{where} an empty name in relative_file_paths; each entry names a file of "
                                     "the bag's folder")
    try:
        path = (bag / entry).resolve()
    except (OSError, ValueError, RuntimeError) as exc:  # a NUL in the name, a loop of links
        raise LogProblem("read_log", f"{where} {display_path(entry)}, which cannot be resolved ({one_line(exc)})"
                         ) from exc
    if not path.is_relative_to(folder):
        raise LogProblem("read_log", f"{where} {display_path(entry)}, which is {display_path(path)}, outside the "
                                     "bag's folder; a bag's files must lie in its folder")
    if not path.exists():
        raise LogProblem("read_log", f"the bag lists {display_path(entry)}, which is not in {display_path(bag)}")
    try:
        check_regular(path)
    except OSError as exc:
        raise LogProblem("read_log", f"{where} {display_path(entry)}: {exc}") from exc
    return bag / entry


def bag_parts(bag: Path) -> list[Path]:
    """The files of a bag, in order; raises LogProblem for a folder whose metadata.yaml cannot be
    used: unreadable, listing no file, or a file that is missing, outside the folder (links
    resolved) or not a regular file."""
    if not bag.is_dir():
        return [bag]
    entries = _bag_information(bag).get("relative_file_paths")
    odd = [entries] if not isinstance(entries, list) else [n for n in entries if not isinstance(n, str)]
    if odd:
        raise LogProblem("read_log", f"{METADATA} of {display_path(bag)}: relative_file_paths holds "
                                     f"{_yaml_kind(odd[0])} where a list of file names is expected; list the bag's files "
                                     "there, one name each")
    if not entries:
        raise LogProblem("read_log", f"{METADATA} of {display_path(bag)} lists no files")
    folder = bag.resolve()
    return [_listed_file(bag, folder, entry) for entry in entries]


def _yaml_kind(value: object) -> str:
    """What a YAML value is, for messages: "a list", "a mapping", "the number 3", ..."""
    if isinstance(value, list):
        return "a list"
    if isinstance(value, dict):
        return "a mapping"
    if value is None:
        return "an empty entry"
    return f"{type(value).__name__} {str(value)[:40]!r}"


def _metadata_count(bag: Path, topic: str) -> int | None:
    try:
        info = _bag_information(bag)
        return sum(int(t["message_count"]) for t in info["topics_with_message_count"]
                   if t["topic_metadata"]["name"] == topic)
    except Exception:
        return None


def count_bag_frames(bags: list[Path], objects_topic: str) -> int | None:
    """Objects messages in the bags (for a progress total), or None when one cannot say."""
    total = 0
    for bag in bags:
        if bag.is_dir():
            n = _metadata_count(bag, objects_topic)
        elif bag.suffix == ".db3":
            try:
                check_regular(bag)
                con = sqlite3.connect(_read_only_uri(bag), uri=True)
                try:
                    n = con.execute("select count(*) from messages m join topics t on m.topic_id = t.id "
                                    "where t.name = ?", [objects_topic]).fetchone()[0]
                finally:
                    con.close()
            except (OSError, sqlite3.Error):
                n = None
        else:
            n = count_mcap_frames([bag], objects_topic)
        if n is None:
            return None
        total += n
    return total


class BagReader(McapFileReader):
    """One ROS 2 bag as a log (see the module's docstring); its messages read by `decoders`, its
    metadata taken from the record `metadata` names, if any."""

    def __init__(self, path: Path, settings: LogSettings, decoders: Sequence[Decoder] = (AUTOWARE,),
                 metadata: MetadataRule | None = None) -> None:
        super().__init__(path, settings, decoders, metadata)
        self.parts: list[Path] = []

    def open(self) -> None:
        """Finds the bag's files; a single .mcap file gets its summary checked now."""
        self.parts = bag_parts(self.path)
        if len(self.parts) == 1 and self.parts[0].suffix == ".mcap" and not self.path.is_dir():
            super().open()  # the summary's checks (topics, schemas) before anything is read

    def content_files(self) -> list[Path]:
        """The bag's files (its parts, found by `open()`)."""
        return list(self.parts) or [self.path]

    def close(self) -> None:
        """Closes the current file, if open."""
        super().close()
        self._stream = None

    def _records(self) -> Iterator[tuple[object, int]]:
        for part in self.parts:
            self._decoders, self._schemas = {}, {}  # ids are the file's own
            self.part_name = part.name if len(self.parts) > 1 else None
            if part.suffix == ".db3":
                self.offset_unit = "message row"
                yield from self._db3_records(part)
                continue
            self.offset_unit = "byte offset"
            if self._stream is None or self.path.is_dir():
                self.close()
                try:
                    self._stream = open_regular(part)
                except OSError as exc:
                    raise LogProblem("read_log", f"cannot open {display_path(part)} ({one_line(exc)})") from exc
            else:
                self._stream.seek(0)
            yield from self._mcap_records(self._stream)

    def _db3_records(self, part: Path) -> Iterator[tuple[object, int]]:
        from mcap.records import Channel, Message, Schema  # lazy: the mcap package loads when a bag is read

        where = f"{display_path(part)}"
        row = 0
        try:
            check_regular(part)
            con = sqlite3.connect(_read_only_uri(part), uri=True)
        except (OSError, sqlite3.Error) as exc:
            raise LogProblem("read_log", f"cannot open {where} as a rosbag2 sqlite3 file ({one_line(exc)})") from exc
        try:
            tables = {r[0] for r in con.execute("select name from sqlite_master where type = 'table'")}
            if not {"topics", "messages"} <= tables:
                raise LogProblem("read_log", f"{where} is not a rosbag2 sqlite3 file (no topics and messages tables)")
            definitions = {}
            if "message_definitions" in tables:
                definitions = {t: (e, d) for t, e, d in con.execute(
                    "select topic_type, encoding, encoded_message_definition from message_definitions")}
            wanted = set(self.settings.topics().values())
            ids = []
            for topic_id, name, typename, encoding in con.execute(
                    "select id, name, type, serialization_format from topics"):
                if name not in wanted:
                    continue
                ids.append(topic_id)
                schema_encoding, text = definitions.get(typename, ("", ""))
                yield Schema(id=topic_id, name=typename, encoding=schema_encoding or "",
                             data=(text or "").encode()), 0
                yield Channel(id=topic_id, schema_id=topic_id, topic=name, message_encoding=encoding,
                              metadata={}), 0
            if not ids:
                return
            marks = ",".join("?" * len(ids))
            for row, topic_id, timestamp, data in con.execute(
                    f"select id, topic_id, timestamp, data from messages where topic_id in ({marks}) "
                    "order by timestamp, id", ids):
                yield Message(channel_id=topic_id, sequence=0, log_time=timestamp, publish_time=timestamp,
                              data=data), row
        except sqlite3.Error as exc:
            raise LogProblem("read_log", f"the bag is truncated or corrupt at {where} after message row {row} "
                                         f"({one_line(exc)}); it was read up to there") from exc
        finally:
            con.close()

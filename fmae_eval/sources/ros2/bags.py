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
from fmae_eval.files import display_path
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


def bag_parts(bag: Path) -> list[Path]:
    """The files of a bag, in order; raises LogProblem for a folder whose metadata.yaml cannot be used."""
    if not bag.is_dir():
        return [bag]
    from ruamel.yaml import YAML  # lazy: ruamel.yaml: only for rosbag2 folders

    try:
        info = YAML(typ="safe").load((bag / METADATA).read_text())["rosbag2_bagfile_information"]
        names = info["relative_file_paths"]
    except Exception as exc:
        raise LogProblem("read_log", f"{METADATA} of {display_path(bag)} cannot be read ({one_line(exc)}); a "
                                     "rosbag2 folder's metadata.yaml lists its files") from exc
    odd = [names] if not isinstance(names, list) else [n for n in names if not isinstance(n, str)]
    if odd:
        raise LogProblem("read_log", f"{METADATA} of {display_path(bag)}: relative_file_paths holds "
                                     f"{_yaml_kind(odd[0])} where a list of file names is expected; list the bag's files "
                                     "there, one name each")
    files = [bag / f for f in names]
    missing = [f.name for f in files if not f.is_file()]
    if missing:
        raise LogProblem("read_log", f"the bag lists {', '.join(missing)}, which is not in {display_path(bag)}")
    if not files:
        raise LogProblem("read_log", f"{METADATA} of {display_path(bag)} lists no files")
    return files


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
    from ruamel.yaml import YAML  # lazy: ruamel.yaml: only for rosbag2 folders

    try:
        info = YAML(typ="safe").load((bag / METADATA).read_text())["rosbag2_bagfile_information"]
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
                con = sqlite3.connect(_read_only_uri(bag), uri=True)
                try:
                    n = con.execute("select count(*) from messages m join topics t on m.topic_id = t.id "
                                    "where t.name = ?", [objects_topic]).fetchone()[0]
                finally:
                    con.close()
            except sqlite3.Error:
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
                    self._stream = open(part, "rb")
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
            con = sqlite3.connect(_read_only_uri(part), uri=True)
        except sqlite3.Error as exc:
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

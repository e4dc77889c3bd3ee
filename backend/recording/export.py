"""Sessions as tables for analysis: one CSV or Parquet file per topic.

Each table starts with ``log_time_s`` and ``publish_time_s`` (host receive and device time, in
seconds from the session's start, the ``start_time_epoch_s`` of its ``session`` metadata, so
the two are comparable) and ``sequence`` (the device's, as MCAP holds it), then the message body
flattened:

- nested objects as ``a.b``; arrays by index, ``position_mm.0``;
- a list of records that all carry a distinct ``name`` by that name, ``tools.distal.position_mm.0``
  (the name is then in the column, not in a cell of its own);
- ragged arrays (an FBG channel's peaks) by index up to the widest row; a cell a row does not
  have is empty (CSV) or null (Parquet);
- a field that is null (or an empty array) in some rows and a structure in others only gives the
  structure's columns; one that is never more than null keeps a column of its own, all empty.

Rows keep the file's order, which is the order the bus published them. ``sequence`` is MCAP's
(32 bits); the record's own ``seq`` column, when it has one, is whole. CSV spells null as an
empty cell, booleans as ``true``/``false`` and floats so that they read back to the same double;
Parquet columns are typed from what the data holds (int and float mixed: float; a column that
mixes text with anything else: text; only nulls: Parquet's null type).

The columns come from a first streaming pass over the data, not from the channel's schema: the
recorder infers the schema from a topic's first message (``backend.recording.encode``), so it
cannot know the widest FBG channel, a tool that appears later, or what a field null at first
holds. Both passes read the file chunk by chunk and rows are written as they come (CSV row by
row, Parquet in row groups of at most ``ROW_GROUP_ROWS`` rows), so memory does not grow with the
session's length. Ultrasound frames (``foxglove.CompressedImage``) are not tabular: their table
is an index (times, sequence, format, bytes) and, when asked, the images go into a folder.

A malformed message (not JSON, not an object, nested absurdly deep, an image that is not base64)
is counted and reported with its topic, sequence and reason, and the export goes on; so does a
chunk that cannot be read (reported by its offset). A file without a summary is an unfinished
session: ``needlebench recording repair`` makes it whole first.
"""

from __future__ import annotations

import base64
import binascii
import csv
import json
import os
import re
import shutil
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from decimal import Decimal
from fnmatch import fnmatchcase
from pathlib import Path
from typing import IO, Any, Literal

from mcap.data_stream import ReadDataStream
from mcap.reader import McapReader, make_reader
from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.summary import Summary

Format = Literal["csv", "parquet"]

IMAGE_SCHEMA = "foxglove.CompressedImage"
MCAP_MAGIC = b"\x89MCAP0\r\n"
FIXED_COLUMNS = ("log_time_s", "publish_time_s", "sequence")
FRAME_COLUMNS = (*FIXED_COLUMNS, "format", "bytes")
ROW_GROUP_ROWS = 10_000
ROW_GROUP_CELLS = 2_000_000  # a wide topic gets shorter row groups: the buffer stays bounded
MAX_DEPTH = 32  # deeper than any record of ours; a body nested deeper is malformed
MAX_COLUMNS = 10_000  # a topic whose keys never repeat (names made up per message) stops here
LISTED_BAD_PER_TOPIC = 20  # reasons listed in the report; every bad message is counted
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]")


class ExportError(Exception):
    """The session cannot be exported as asked; the message says which file and why."""


@dataclass(frozen=True)
class BadMessage:
    topic: str
    sequence: int
    log_time_s: float
    why: str

    def as_dict(self) -> dict[str, object]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class TopicExport:
    topic: str
    kind: Literal["table", "frames"]
    output: str
    rows: int
    columns: tuple[str, ...]
    bad_messages: int
    dropped_cells: int  # values of columns past MAX_COLUMNS (zero unless a topic runs away)
    images: str | None  # the frames' folder, when images were asked for

    def as_dict(self) -> dict[str, object]:
        out: dict[str, object] = {
            "topic": self.topic,
            "rows": self.rows,
            "columns": len(self.columns),
            "bad": self.bad_messages,
            "output": self.output,
        }
        if self.dropped_cells:
            out["dropped_cells"] = self.dropped_cells
        if self.images is not None:
            out["images"] = self.images
        return out


@dataclass(frozen=True)
class ExportReport:
    source: str
    out_dir: str
    format: Format
    session_start_epoch_s: float
    time_origin: str  # where session_start_epoch_s comes from
    topics: tuple[TopicExport, ...]
    bad: tuple[BadMessage, ...]  # at most LISTED_BAD_PER_TOPIC per topic
    unreadable: tuple[str, ...]  # chunks that could not be read, and why

    @property
    def bad_messages(self) -> int:
        return sum(t.bad_messages for t in self.topics)

    def as_dict(self) -> dict[str, object]:
        return {
            "source": self.source,
            "out_dir": self.out_dir,
            "format": self.format,
            "session_start_epoch_s": self.session_start_epoch_s,
            "time_origin": self.time_origin,
            "rows": sum(t.rows for t in self.topics),
            "bad_messages": self.bad_messages,
            "topics": [t.as_dict() for t in self.topics],
            "bad": [b.as_dict() for b in self.bad],
            "unreadable_chunks": list(self.unreadable),
        }


class _MalformedError(ValueError):
    """A message body that cannot become a row."""


# -- reading -----------------------------------------------------------------------------------
def _open_reader(f: IO[bytes], path: Path) -> tuple[McapReader, Summary]:
    """A reader of a finished session and its summary (its channels, chunk index, metadata)."""
    if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        raise ExportError(f"{path}: not an MCAP file (it does not start with the MCAP magic)")
    repair = f"run `needlebench recording repair {path}` and export the repaired file"
    f.seek(-min(len(MCAP_MAGIC), f.seek(0, os.SEEK_END)), os.SEEK_END)
    if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        raise ExportError(f"{path}: unfinished session (it does not end in a footer); {repair}")
    f.seek(0)
    reader = make_reader(f)
    try:
        summary = reader.get_summary()
    except Exception as exc:  # a cut file ends in any of the reader's errors
        raise ExportError(
            f"{path}: unfinished session (no readable footer: {type(exc).__name__}); {repair}"
        ) from None
    if summary is None:
        raise ExportError(f"{path}: unfinished session (no summary); {repair}")
    return reader, summary


def _session_start_ns(reader: McapReader, summary: Summary) -> tuple[int, str]:
    """The origin of the tables' times: the session's start, else its first message."""
    try:
        for record in reader.iter_metadata():
            if record.name == "session" and "start_time_epoch_s" in record.metadata:
                value = Decimal(record.metadata["start_time_epoch_s"])
                if value.is_finite():
                    return int(value * 1_000_000_000), "session metadata start_time_epoch_s"
    except Exception:  # unreadable metadata or start time: the fallback below says so
        pass
    if summary.statistics is not None and summary.statistics.message_count:
        return summary.statistics.message_start_time, "first message (no session start in file)"
    return 0, "epoch (no session start in file)"


def _messages(
    f: IO[bytes], summary: Summary, channel_ids: set[int], unreadable: dict[int, str]
) -> Iterator[Message]:
    """Every message of ``channel_ids``, in file order, one chunk in memory at a time. A chunk
    that cannot be read is noted in ``unreadable`` (by its offset) and skipped."""
    if not summary.chunk_indexes:
        yield from _unchunked_messages(f, channel_ids, unreadable)
        return
    size = f.seek(0, os.SEEK_END)
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        if ci.message_index_offsets and not channel_ids & ci.message_index_offsets.keys():
            continue
        try:
            if ci.chunk_start_offset + ci.chunk_length > size:
                raise ExportError(f"it runs past the end of the file ({size} bytes)")
            f.seek(ci.chunk_start_offset + 1 + 8)  # past the opcode and the record length
            records = breakup_chunk(Chunk.read(ReadDataStream(f)), validate_crc=True)
        except Exception as exc:  # corrupt data fails in any of the reader's ways
            unreadable[ci.chunk_start_offset] = (
                f"chunk at byte {ci.chunk_start_offset}: {type(exc).__name__}: {exc}"
            )
            continue
        for record in records:
            if isinstance(record, Message) and record.channel_id in channel_ids:
                yield record


def _unchunked_messages(
    f: IO[bytes], channel_ids: set[int], unreadable: dict[int, str]
) -> Iterator[Message]:
    f.seek(0)
    try:
        for record in StreamReader(f, skip_magic=False).records:
            if isinstance(record, Message) and record.channel_id in channel_ids:
                yield record
    except Exception as exc:  # as above: the rest of the file is lost, and said to be
        unreadable[-1] = f"records after byte {f.tell()}: {type(exc).__name__}: {exc}"


def _parse(message: Message, channel: Channel) -> dict[str, Any]:
    if channel.message_encoding != "json":
        raise _MalformedError(f"message encoding {channel.message_encoding!r} is not JSON")
    try:
        body = json.loads(message.data)
    except RecursionError:
        raise _MalformedError(f"nested deeper than {MAX_DEPTH} levels") from None
    except ValueError as exc:
        raise _MalformedError(f"not JSON: {exc}") from None
    if not isinstance(body, dict):
        raise _MalformedError(f"the body is a JSON {type(body).__name__}, not an object")
    return body


# -- flattening --------------------------------------------------------------------------------
Path_ = tuple[str, ...]
_INDEX = tuple(str(i) for i in range(1024))
_NULL = type(None)


class _BigInt:
    """The kind of an integer outside int64 (Parquet holds it as text)."""


def flatten(body: dict[str, Any]) -> list[tuple[str, Any]]:
    """A message body as (column name, scalar) pairs; a null or an empty structure is a
    ``None`` cell at its name (see the module's docstring)."""
    out: list[tuple[str, Any]] = []
    for key, value in body.items():
        _flatten(value, key, 1, out, _join)
    return out


def _paths(body: dict[str, Any]) -> list[tuple[Path_, Any]]:
    """``flatten`` with each name as the tuple of its keys (a key may hold a dot)."""
    out: list[tuple[Path_, Any]] = []
    for key, value in body.items():
        _flatten(value, (key,), 1, out, _append)
    return out


def _join(name: str, key: str) -> str:
    return f"{name}.{key}"


def _append(path: Path_, key: str) -> Path_:
    return (*path, key)


def _flatten(
    value: Any, at: Any, depth: int, out: list[Any], extend: Callable[[Any, str], Any]
) -> None:
    kind = type(value)
    if (kind is not dict and kind is not list) or not value:
        out.append((at, None if kind is dict or kind is list else value))
        return
    if depth >= MAX_DEPTH:
        raise _MalformedError(f"nested deeper than {MAX_DEPTH} levels")
    items: Iterable[tuple[str, Any]] = value.items() if kind is dict else _list_items(value)
    for key, item in items:
        inner = type(item)
        if inner is dict or inner is list:
            _flatten(item, extend(at, key), depth + 1, out, extend)
        else:
            out.append((extend(at, key), item))


def _list_items(values: list[Any]) -> Iterable[tuple[str, Any]]:
    """A list's items keyed by their ``name`` when each is a record with a distinct one (tools
    of a tracker frame), else by index."""
    if type(values[0]) is dict:
        names = [v.get("name") if type(v) is dict else None for v in values]
        if all(type(n) is str and n for n in names) and len(set(names)) == len(names):
            return [
                (str(n), {k: x for k, x in v.items() if k != "name"})
                for n, v in zip(names, values, strict=True)
            ]
    if len(values) <= len(_INDEX):
        return zip(_INDEX, values, strict=False)  # _INDEX is the longer
    return ((str(i), v) for i, v in enumerate(values))


def _kind(value: Any) -> type:
    kind = type(value)
    if kind is int and not -(2**63) <= value < 2**63:
        return _BigInt
    return kind


@dataclass
class _Node:
    children: dict[str, _Node] = field(default_factory=dict)
    kinds: set[type] = field(default_factory=set)  # of the values seen at this path itself


class _Columns:
    """What the first pass learns of one table topic: its columns, in the order the structure
    first showed them (so ``.0.2`` of a late, wider row sits after ``.0.1``), and the kinds of
    value each holds (for Parquet's column types)."""

    def __init__(self) -> None:
        self.root = _Node()
        self.nodes = 0
        self.full = False  # MAX_COLUMNS reached: later new paths are not columns
        self._seen: dict[str, set[type]] = {}  # by column name: the common case, no tree walk

    def add(self, body: dict[str, Any]) -> None:
        """Learn from one message (the tree is walked only when it shows a new name)."""
        seen = self._seen
        for name, value in flatten(body):
            kinds = seen.get(name)
            if kinds is None:
                self._add_paths(body)
                return
            kind = type(value)
            kinds.add(_BigInt if kind is int and not -(2**63) <= value < 2**63 else kind)

    def _add_paths(self, body: dict[str, Any]) -> None:
        for path, value in _paths(body):
            node = self.root
            for key in path:
                child = node.children.get(key)
                if child is None:
                    if self.nodes >= MAX_COLUMNS:
                        self.full = True
                        break
                    child = node.children[key] = _Node()
                    self.nodes += 1
                node = child
            else:
                node.kinds.add(_kind(value))
                self._seen.setdefault(".".join(path), node.kinds)

    def leaves(self) -> list[tuple[str, set[type]]]:
        out: list[tuple[str, set[type]]] = []
        self._walk(self.root, (), out)
        merged: dict[str, set[type]] = {}  # keys with dots can spell one name two ways
        for name, kinds in out:
            merged.setdefault(name, set()).update(kinds)
        return list(merged.items())

    def _walk(self, node: _Node, path: Path_, out: list[tuple[str, set[type]]]) -> None:
        # a path that was only ever null where other rows had a structure is that structure
        if node.kinds and (node.kinds != {_NULL} or not node.children):
            out.append((".".join(path), node.kinds))
        for key, child in node.children.items():
            self._walk(child, (*path, key), out)


# -- sinks ---------------------------------------------------------------------------------------
class _Sink(ABC):
    """One output table, written to ``NAME.partial`` and renamed when complete."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.partial = path.with_name(path.name + ".partial")
        self.rows = 0

    @abstractmethod
    def write(self, row: list[Any]) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...

    def close(self) -> None:
        self._close()
        self.partial.replace(self.path)

    def abort(self) -> None:
        try:
            self._close()
        finally:
            self.partial.unlink(missing_ok=True)


class _CsvSink(_Sink):
    def __init__(self, path: Path, columns: Sequence[str]) -> None:
        super().__init__(path)
        # a JSON string may hold a lone surrogate (an escape that is no character): spelled out
        self._file = self.partial.open("w", newline="", encoding="utf-8", errors="backslashreplace")
        self._csv = csv.writer(self._file)
        self._csv.writerow(columns)

    def write(self, row: list[Any]) -> None:
        # inline, per cell: empty for null, JSON's booleans, floats as repr (the shortest text
        # that reads back to the same double)
        self._csv.writerow(
            [
                ""
                if v is None
                else repr(v)
                if type(v) is float
                else ("true" if v else "false")
                if type(v) is bool
                else v
                for v in row
            ]
        )
        self.rows += 1

    def _close(self) -> None:
        self._file.close()


def _arrow_type(kinds: set[type]) -> tuple[Any, Callable[[Any], Any] | None]:
    """Parquet's type for a column of these kinds of value, and how to convert a cell to it
    (``None``: as it is). Numbers that mix int and float are float; anything else mixed is
    text (JSON's spelling of each value)."""
    import pyarrow as pa

    kinds = kinds - {_NULL}
    if not kinds:
        return pa.null(), None
    if kinds == {bool}:
        return pa.bool_(), None
    if kinds == {int}:
        return pa.int64(), None
    if kinds <= {int, float}:
        return pa.float64(), None
    return pa.string(), _as_text


def _as_text(value: Any) -> str | None:
    if value is None:
        return None
    if isinstance(value, str):
        return _utf8(value)
    return json.dumps(value)


def _utf8(text: str) -> str:
    """``text`` as UTF-8 can hold it: a lone surrogate (JSON's escapes allow one) spelled out."""
    if text.isascii():
        return text
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return text.encode("utf-8", "backslashreplace").decode("utf-8")
    return text


class _ParquetSink(_Sink):
    def __init__(
        self, path: Path, columns: Sequence[str], types: Sequence[tuple[Any, Any]]
    ) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        super().__init__(path)
        self._pa = pa
        self._schema = pa.schema(
            [(_utf8(c), t) for c, (t, _conv) in zip(columns, types, strict=True)]
        )
        self._convert = [conv for _t, conv in types]
        self._writer = pq.ParquetWriter(str(self.partial), self._schema)
        self._group_rows = max(1, min(ROW_GROUP_ROWS, ROW_GROUP_CELLS // max(1, len(columns))))
        self._buffer: list[list[Any]] = [[] for _ in columns]

    def write(self, row: list[Any]) -> None:
        for buf, conv, value in zip(self._buffer, self._convert, row, strict=True):
            buf.append(value if conv is None else conv(value))
        self.rows += 1
        if len(self._buffer[0]) >= self._group_rows:
            self._flush()

    def _flush(self) -> None:
        if not self._buffer or not self._buffer[0]:
            return
        arrays = [
            self._pa.array(buf, type=f.type)
            for buf, f in zip(self._buffer, self._schema, strict=True)
        ]
        self._writer.write_batch(self._pa.record_batch(arrays, schema=self._schema))
        for buf in self._buffer:
            buf.clear()

    def _close(self) -> None:
        try:
            self._flush()
        finally:
            self._writer.close()


def _require_pyarrow() -> None:
    try:
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        raise ExportError(
            "Parquet export needs pyarrow, which is not installed: pip install pyarrow "
            "(or export --format csv)"
        ) from None


# -- topics --------------------------------------------------------------------------------------
def select_topics(available: Sequence[str], wanted: Sequence[str] | None, path: Path) -> list[str]:
    """The topics named (exactly, or by a glob such as ``devices/*``), sorted; a name or glob
    that matches nothing is an error that lists what the file has."""
    if not wanted:
        return sorted(available)
    chosen: set[str] = set()
    unknown: list[str] = []
    for pattern in wanted:
        hits = (
            [pattern] if pattern in available else [t for t in available if fnmatchcase(t, pattern)]
        )
        if not hits:
            unknown.append(pattern)
        chosen.update(hits)
    if unknown:
        raise ExportError(
            f"{path}: no topic {', '.join(repr(u) for u in unknown)} in this session; "
            f"it has: {', '.join(sorted(available)) or 'no topics'}"
        )
    return sorted(chosen)


def table_name(topic: str) -> str:
    """A file name for a topic: ``/`` becomes ``__``, anything a file system might mind ``_``."""
    return _UNSAFE.sub("_", topic.replace("/", "__")) or "_"


@dataclass
class _Topic:
    name: str
    kind: Literal["table", "frames"]
    file: Path
    image_dir: Path | None
    columns: _Columns = field(default_factory=_Columns)
    bad: int = 0
    listed: list[BadMessage] = field(default_factory=list)
    dropped_cells: int = 0
    names: list[str] = field(default_factory=list)
    index: dict[str, int] = field(default_factory=dict)
    sink: _Sink | None = None

    def note_bad(self, message: Message, log_time_s: float, why: str) -> None:
        self.bad += 1
        if len(self.listed) < LISTED_BAD_PER_TOPIC:
            self.listed.append(BadMessage(self.name, message.sequence, log_time_s, why))


# -- the export ----------------------------------------------------------------------------------
def export_session(
    path: Path,
    out_dir: Path,
    fmt: Format = "csv",
    topics: Sequence[str] | None = None,
    images: bool = False,
    overwrite: bool = False,
) -> ExportReport:
    """Write one table per selected topic of the session ``path`` into ``out_dir`` (see the
    module's docstring); ``images`` also writes the frames of image topics into a folder per
    topic. Raises ``ExportError`` (unfinished file, unknown topic, outputs that exist and
    ``overwrite`` is off, no pyarrow for Parquet), ``FileNotFoundError``."""
    if fmt not in ("csv", "parquet"):
        raise ExportError(f"unknown export format {fmt!r}: csv or parquet")
    if fmt == "parquet":
        _require_pyarrow()
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    with path.open("rb") as f:
        reader, summary = _open_reader(f, path)
        channels: dict[str, list[Channel]] = {}
        for channel in summary.channels.values():
            channels.setdefault(channel.topic, []).append(channel)
        selected = select_topics(list(channels), topics, path)
        start_ns, origin = _session_start_ns(reader, summary)
        plan = _plan(summary, channels, selected, out_dir, fmt, images)
        unreadable: dict[int, str] = {}
        by_channel = {c.id: (c, plan[c.topic]) for t in selected for c in channels[t]}
        try:
            _check_targets(plan, overwrite)
            out_dir.mkdir(parents=True, exist_ok=True)
            _discover(f, summary, by_channel, start_ns, unreadable)
            _write(f, summary, by_channel, plan, fmt, start_ns, unreadable)
        except BaseException as exc:
            for topic in plan.values():
                if topic.sink is not None:
                    topic.sink.abort()
            if isinstance(exc, OSError):
                raise ExportError(f"{path}: cannot write the export into {out_dir}: {exc}") from exc
            raise
    return ExportReport(
        source=str(path),
        out_dir=str(out_dir),
        format=fmt,
        session_start_epoch_s=start_ns / 1e9,
        time_origin=origin,
        topics=tuple(_topic_report(t) for t in plan.values()),
        bad=tuple(b for t in plan.values() for b in t.listed),
        unreadable=tuple(unreadable[k] for k in sorted(unreadable)),
    )


def _plan(
    summary: Summary,
    channels: dict[str, list[Channel]],
    selected: list[str],
    out_dir: Path,
    fmt: Format,
    images: bool,
) -> dict[str, _Topic]:
    plan: dict[str, _Topic] = {}
    used: set[str] = set()
    for topic in selected:
        base = table_name(topic)
        name, n = base, 1
        while name.lower() in used:  # two topics that sanitise alike (or differ in case only)
            n += 1
            name = f"{base}~{n}"
        used.add(name.lower())
        first = channels[topic][0]
        schema = summary.schemas.get(first.schema_id)
        frames = schema is not None and schema.name == IMAGE_SCHEMA
        plan[topic] = _Topic(
            topic,
            "frames" if frames else "table",
            out_dir / f"{name}.{fmt}",
            out_dir / name if frames and images else None,
        )
    return plan


def _check_targets(plan: dict[str, _Topic], overwrite: bool) -> None:
    there = [
        p
        for t in plan.values()
        for p in (t.file, t.image_dir)
        if p is not None and (p.exists() or p.is_symlink())
    ]
    if there and not overwrite:
        listed = ", ".join(str(p) for p in there[:3]) + (" ..." if len(there) > 3 else "")
        raise ExportError(f"{listed} exists: choose another output directory or overwrite")
    for t in plan.values():
        if t.image_dir is not None and t.image_dir.is_dir():
            shutil.rmtree(t.image_dir)


def _seconds(time_ns: int, start_ns: int) -> float:
    return (time_ns - start_ns) / 1e9


def _discover(
    f: IO[bytes],
    summary: Summary,
    by_channel: dict[int, tuple[Channel, _Topic]],
    start_ns: int,
    unreadable: dict[int, str],
) -> None:
    """Pass one: the columns of every table topic, and its malformed messages."""
    ids = {cid for cid, (_c, t) in by_channel.items() if t.kind == "table"}
    if not ids:
        return
    for message in _messages(f, summary, ids, unreadable):
        channel, topic = by_channel[message.channel_id]
        try:
            topic.columns.add(_parse(message, channel))
        except _MalformedError as exc:
            topic.note_bad(message, _seconds(message.log_time, start_ns), str(exc))


def _open_table(topic: _Topic, fmt: Format) -> _Sink:
    leaves = topic.columns.leaves()
    body = [name if name not in FIXED_COLUMNS else f"body.{name}" for name, _k in leaves]
    topic.names = [*FIXED_COLUMNS, *body]
    topic.index = {name: i + len(FIXED_COLUMNS) for i, (name, _k) in enumerate(leaves)}
    if fmt == "csv":
        return _CsvSink(topic.file, topic.names)
    import pyarrow as pa

    fixed = [(pa.float64(), None), (pa.float64(), None), (pa.int64(), None)]
    return _ParquetSink(topic.file, topic.names, [*fixed, *(_arrow_type(k) for _n, k in leaves)])


def _open_frames(topic: _Topic, fmt: Format) -> _Sink:
    topic.names = [*FRAME_COLUMNS, *(["file"] if topic.image_dir is not None else [])]
    if topic.image_dir is not None:
        topic.image_dir.mkdir(parents=True)
    if fmt == "csv":
        return _CsvSink(topic.file, topic.names)
    import pyarrow as pa

    types = [pa.float64(), pa.float64(), pa.int64(), pa.string(), pa.int64(), pa.string()]
    converters = [None, None, None, _as_text, None, None]
    return _ParquetSink(
        topic.file, topic.names, list(zip(types, converters, strict=True))[: len(topic.names)]
    )


def _write(
    f: IO[bytes],
    summary: Summary,
    by_channel: dict[int, tuple[Channel, _Topic]],
    plan: dict[str, _Topic],
    fmt: Format,
    start_ns: int,
    unreadable: dict[int, str],
) -> None:
    """Pass two: every row, as it comes."""
    for topic in plan.values():
        topic.sink = _open_table(topic, fmt) if topic.kind == "table" else _open_frames(topic, fmt)
    for message in _messages(f, summary, set(by_channel), unreadable):
        channel, topic = by_channel[message.channel_id]
        assert topic.sink is not None
        times = [
            _seconds(message.log_time, start_ns),
            _seconds(message.publish_time, start_ns),
            message.sequence,
        ]
        if topic.kind == "table":
            _table_row(message, channel, topic, times)
        else:
            _frame_row(message, channel, topic, times)
    for topic in plan.values():
        assert topic.sink is not None
        topic.sink.close()


def _table_row(message: Message, channel: Channel, topic: _Topic, times: list[Any]) -> None:
    try:
        cells = flatten(_parse(message, channel))
    except _MalformedError:
        return  # counted by pass one: the same bytes fail the same way
    row: list[Any] = [*times, *([None] * len(topic.index))]
    index = topic.index
    for name, value in cells:
        i = index.get(name)
        if i is not None:
            row[i] = value
        elif value is not None and topic.columns.full:
            topic.dropped_cells += 1
    assert topic.sink is not None
    topic.sink.write(row)


def _frame_row(message: Message, channel: Channel, topic: _Topic, times: list[Any]) -> None:
    try:
        body = _parse(message, channel)
        data, fmt = body.get("data"), body.get("format", "")
        if not isinstance(data, str):
            raise _MalformedError("an image without its data (a base64 string)")
        if not isinstance(fmt, str):
            raise _MalformedError(f"an image format that is not a string: {fmt!r}")
        try:
            image = base64.b64decode(data, validate=True)
        except binascii.Error as exc:
            raise _MalformedError(f"image data is not base64: {exc}") from None
    except _MalformedError as exc:
        topic.note_bad(message, times[0], str(exc))
        return
    assert topic.sink is not None
    row = [*times, fmt, len(image)]
    if topic.image_dir is not None:
        ext = {"jpeg": "jpg"}.get(fmt, fmt if re.fullmatch(r"[a-z0-9]{1,8}", fmt) else "bin")
        name = f"{topic.sink.rows:08d}.{ext}"
        (topic.image_dir / name).write_bytes(image)
        row.append(f"{topic.image_dir.name}/{name}")
    topic.sink.write(row)


def _topic_report(topic: _Topic) -> TopicExport:
    return TopicExport(
        topic=topic.name,
        kind=topic.kind,
        output=str(topic.file),
        rows=topic.sink.rows if topic.sink is not None else 0,
        columns=tuple(topic.names),
        bad_messages=topic.bad,
        dropped_cells=topic.dropped_cells,
        images=str(topic.image_dir) if topic.image_dir is not None else None,
    )

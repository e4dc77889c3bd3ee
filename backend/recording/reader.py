"""Sessions read back for replay: messages in file order, seeks, and timeline series, streaming
chunk by chunk.

A session (``backend.recording.writer``) holds one channel per bus topic, JSON bodies
(``encode.to_plain``) under ``needlebench.<Class>`` schemas and frames as
``foxglove.CompressedImage`` JPEG; log time = host receive time and publish time = device time,
both epoch ns (the bench clock plus the ``session`` metadata's ``clock_offset_s``); sequence =
``seq & 0xFFFFFFFF``.

Order. The order of the messages in the file is the order the bus published them in the live
run (one FIFO from the bus's tap to the file); replay and software in the loop depend on it, so
everything here walks the file in that order, never re-sorted by time. Log times are nearly, not strictly,
monotone in it (a stream device's sample received before a tick's motor reading is published
after it), so the chunks' time ranges overlap by a few milliseconds. Nothing assumes sorted
times: at open, from the summary's chunk indexes alone, the reader keeps the running maximum of
the chunks' end times and the running minimum (from the end) of their start times; a time bound
maps to the first or last chunk that can hold it by bisection, exactly. A chunk's topics are in
its index too, so a chunk without the topics asked for is never read, and MCAP's message indexes
(written after each chunk) say where each topic's records start: numpy reads all their heads at
once, and the records between them (a chunk's schemas and channels) are walked to prove that
the indexes left no message out. Memory stays one decompressed chunk (~256 KiB) plus the chunk
indexes, whatever the session's length.

Time bounds are resolved to ``TIME_TOLERANCE_NS``: log times are integer ns made from the bench
clock in float arithmetic on the epoch scale (about 0.24 us resolution today), so a sample at
exactly ``t_s`` must not fall on the wrong side of ``t_s`` by rounding.

Decoding the messages back into the bus's records: ``backend.recording.decode``.
"""

from __future__ import annotations

import bisect
import dataclasses
import decimal
import functools
import logging
import os
import struct
import threading
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import lz4.frame
import msgspec
import numpy as np
import numpy.typing as npt
import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import ChunkIndex
from mcap.records import Message as McapMessage

from backend.recording.decode import (
    IMAGE_SCHEMA,
    BodyDecoder,
    Channel,
    fast_decoder,
    frame_decoder,
    generic_decoder,
    kind_of,
    opaque_decoder,
    plain_decoder,
    record_classes,
)
from backend.records import OperatorEvent

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
TIME_TOLERANCE_NS = 1_000
LOOKBACK_S = 30.0  # how far back a seek looks for a topic's latest sample
SERIES_BATCH = 8192  # samples binned at once
EVENTS_TOPIC = "events"

# MCAP records (MCAP specification, "Records"): opcodes and fixed layouts, little endian
_OP_CHUNK = 0x06
_OP_MESSAGE = 0x05
_OP_MESSAGE_INDEX = 0x07
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, length, channel id, byte length of the entries
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, content length
# a message record's head: opcode, length, channel id, sequence, log time, publish time
_MESSAGE_RECORD = struct.Struct("<BQHIQQ")
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, uncompressed size, crc
# the same head as numpy reads it from many records at once (packed: 31 bytes)
_HEAD = np.dtype(
    [("op", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"),
     ("log_time", "<u8"), ("publish_time", "<u8")]
)  # fmt: skip
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")


class SessionReadError(ValueError):
    """The file is not a session this reader can read: what, where and why."""


class UnfinishedSessionError(SessionReadError):
    """The file has no summary section: the recording did not finish."""


class SessionMessage(NamedTuple):
    """One message as replay sees it: ``log_time_s`` on the bench clock."""

    topic: str
    log_time_s: float
    sample: Any


class SessionEvent(NamedTuple):
    """An operator's mark; ``t_s`` on the bench clock."""

    t_s: float
    label: str
    note: str


@dataclass(frozen=True, slots=True)
class TopicInfo:
    name: str
    schema_name: str
    message_encoding: str
    message_count: int


@dataclass(frozen=True)
class Series:
    """A numeric field of one topic over a window, for a timeline plot. Binned: per non-empty
    bin its start time ``t_s`` (bench clock), the ``min``, ``max`` and ``last`` value;
    ``full_rate``: the window held fewer than 2 x bins samples, and these are the samples
    themselves (``min`` = ``max`` = ``last`` = the value, ``t_s`` their log times)."""

    topic: str
    field: str
    start_s: float
    end_s: float
    bin_width_s: float
    full_rate: bool
    samples: int  # samples of the window that had the field
    t_s: npt.NDArray[np.float64]
    min: npt.NDArray[np.float64]
    max: npt.NDArray[np.float64]
    last: npt.NDArray[np.float64]


# -- the reader -----------------------------------------------------------------------------


def _decimal_ns(text: str) -> int:
    """Seconds written as decimal text, as exact integer ns (a float would lose ~0.2 us)."""
    try:
        value = decimal.Decimal(text.strip())
    except decimal.InvalidOperation:
        raise ValueError(f"not a number: {text!r}") from None
    if not value.is_finite():
        raise ValueError(f"not a finite number: {text!r}")
    return int(value.scaleb(9).to_integral_value())


def _field_path(field: str) -> list[str | int]:
    return [int(p) if p.isdigit() else p for p in field.split(".")]


@functools.cache
def _head_decoder(head: str) -> Callable[[Any], Any]:
    """A decoder of one top-level field of a JSON object (``.value``; ``msgspec.UNSET`` when
    absent): msgspec steps over the other fields without building them, which is most of the
    cost of a series over a long session."""
    field = msgspec.field(default=msgspec.UNSET, name=head)
    struct = msgspec.defstruct("Head", [("value", Any, field)])
    return msgspec.json.Decoder(struct).decode


def _lookup(plain: Any, path: list[str | int]) -> Any:
    """The value at a dotted path, None where the sample lacks it."""
    value = plain
    for part in path:
        if isinstance(part, int):
            if not isinstance(value, list) or part >= len(value):
                return None
            value = value[part]
        else:
            if not isinstance(value, dict):
                return None
            value = value.get(part)
    return value


class _Bins:
    """min, max and last per bin of [start, start + bins x width), built from batches of
    samples as they stream (numpy per batch: a Python step per sample costs more than the
    decoding)."""

    def __init__(self, start_ns: int, end_ns: int, bins: int) -> None:
        self.start_ns = start_ns
        self.bins = bins
        self.per_ns = bins / max(1, end_ns - start_ns)
        self.min = np.full(bins, np.inf)
        self.max = np.full(bins, -np.inf)
        self.last = np.full(bins, np.nan)
        self.count = np.zeros(bins, np.int64)

    def add(self, times_ns: list[int], values: list[float]) -> None:
        """A batch, in file order (the last of a bin is the last of the file's)."""
        if not times_ns:
            return
        t = np.array(times_ns, np.int64)
        v = np.array(values, np.float64)
        k = ((t - self.start_ns) * self.per_ns).astype(np.int64)
        np.clip(k, 0, self.bins - 1, out=k)
        np.minimum.at(self.min, k, v)
        np.maximum.at(self.max, k, v)
        np.add.at(self.count, k, 1)
        filled, last_at = np.unique(k[::-1], return_index=True)
        self.last[filled] = v[::-1][last_at]


def _within(log_ns: npt.NDArray[np.uint64], lo: int, hi: int) -> npt.NDArray[np.bool_] | None:
    """``lo <= log ns < hi`` per message (None: all of them), compared as uint64 whatever the
    bounds (an open end is -1 or 2**64, beyond the type)."""
    top = 2**64 - 1
    if lo <= 0 and hi > top:
        return None
    keep = np.ones(log_ns.size, np.bool_)
    if lo > top:
        keep[:] = False
    elif lo > 0:
        keep &= log_ns >= np.uint64(lo)
    if hi <= top:
        keep &= log_ns < np.uint64(max(hi, 0))
    return None if keep.all() else keep


def _bench_s(log_ns: npt.NDArray[np.uint64], offset_ns: int) -> list[float]:
    """Log times on the bench clock, ``(log ns - offset ns) / 1e9`` each, exactly as Python
    computes it for one: the integer difference (exact in int64 here), then one rounding to a
    float and one division."""
    if not log_ns.size or (int(log_ns.max()) < 2**62 and abs(offset_ns) < 2**62):
        return ((log_ns.astype(np.int64) - offset_ns) / 1e9).tolist()
    return [(t - offset_ns) / 1e9 for t in log_ns.tolist()]


def _frozen(values: list[float]) -> npt.NDArray[np.float64]:
    arr = np.array(values, dtype=np.float64)
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, slots=True)
class _Messages:
    """The messages of one chunk (of the channels asked for) in file order, column by column:
    numpy reads their heads from the records at once, and the loops step through plain lists
    of the columns, not a tuple per message. ``start``/``stop``: where each body lies in
    ``records``, the chunk's decompressed records."""

    records: bytes
    start: npt.NDArray[np.int64]
    stop: npt.NDArray[np.int64]
    channel: npt.NDArray[np.uint16]
    sequence: npt.NDArray[np.uint32]
    log_ns: npt.NDArray[np.uint64]
    publish_ns: npt.NDArray[np.uint64]

    @staticmethod
    def none(records: bytes) -> _Messages:
        empty = np.zeros(0, np.int64)
        return _Messages(
            records, empty, empty, np.zeros(0, np.uint16), np.zeros(0, np.uint32),
            np.zeros(0, np.uint64), np.zeros(0, np.uint64),
        )  # fmt: skip

    def take(self, keep: npt.NDArray[np.bool_]) -> _Messages:
        return _Messages(
            self.records, self.start[keep], self.stop[keep], self.channel[keep],
            self.sequence[keep], self.log_ns[keep], self.publish_ns[keep],
        )  # fmt: skip

    def bodies(self) -> list[bytes]:
        buf = self.records
        return [buf[a:b] for a, b in zip(self.start.tolist(), self.stop.tolist(), strict=True)]

    def rows(self) -> list[tuple[int, int, int, int, bytes]]:
        """(channel, sequence, log ns, publish ns, body) per message."""
        return list(
            zip(
                self.channel.tolist(), self.sequence.tolist(), self.log_ns.tolist(),
                self.publish_ns.tolist(), self.bodies(), strict=True,
            )
        )  # fmt: skip


class SessionReader:
    """A finished session (its summary section present), read chunk by chunk.

    Safe to use from several threads: reads are positional (``os.pread``), and each iterator
    holds its own chunk."""

    def __init__(self, path: Path | str, extra_records: Iterable[type] = ()) -> None:
        self.path = Path(path)
        self._classes = record_classes(extra_records)
        self.chunks_read = 0  # how many chunks were decompressed: what a seek cost
        self.malformed: dict[str, int] = {}  # topic -> messages skipped (skip_malformed)
        self.corrupt_chunks = 0  # chunks skipped (skip_malformed): unreadable
        self._lock = threading.Lock()
        try:
            self._fd: int | None = os.open(self.path, os.O_RDONLY)
        except OSError as exc:
            raise SessionReadError(f"{self.path}: cannot open: {exc.strerror}") from None
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    # -- opening --------------------------------------------------------------------------
    def _open(self) -> None:
        size = os.fstat(self._require_fd()).st_size
        if size < 2 * len(MAGIC) or self._read_at(0, len(MAGIC)) != MAGIC:
            raise SessionReadError(f"{self.path}: not an MCAP file (no MCAP magic at its start)")
        if self._read_at(size - len(MAGIC), len(MAGIC)) != MAGIC:
            raise self._unfinished("it does not end with the MCAP footer")
        with self.path.open("rb") as f:
            try:
                reader = make_reader(f)
                summary = reader.get_summary()
                metadata = (
                    {}
                    if summary is None
                    else {m.name: dict(m.metadata) for m in reader.iter_metadata()}
                )
            except (McapError, struct.error, EOFError, KeyError, ValueError) as exc:
                why = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                raise SessionReadError(
                    f"{self.path}: summary section unreadable ({why}); if the recording did not "
                    f"finish, recover it with `needlebench recording repair {self.path}`"
                ) from None
        if summary is None:
            raise self._unfinished("its footer says it has no summary section")
        self.metadata: dict[str, dict[str, str]] = metadata
        raw_offset = metadata.get("session", {}).get("clock_offset_s")
        try:
            self._offset_ns = 0 if raw_offset is None else _decimal_ns(raw_offset)
        except ValueError as exc:
            raise SessionReadError(f"{self.path}: session metadata clock_offset_s: {exc}") from None
        self._channels: dict[int, Channel] = {}
        self._by_schema: dict[tuple[str, str], tuple[Callable[[Any], Any] | None, BodyDecoder]]
        self._by_schema = {}
        for cid, channel in summary.channels.items():
            schema = summary.schemas.get(channel.schema_id)
            name = schema.name if schema is not None else ""
            self._channels[cid] = Channel(
                cid, channel.topic, name, channel.message_encoding,
                self._decoders(name, channel.message_encoding),
            )  # fmt: skip
        stats = summary.statistics
        counts = stats.channel_message_counts if stats is not None else {}
        self.topics: dict[str, TopicInfo] = {}
        for ch in self._channels.values():
            known = self.topics.get(ch.topic)
            n = counts.get(ch.id, 0) + (known.message_count if known else 0)
            self.topics[ch.topic] = TopicInfo(ch.topic, ch.schema_name, ch.encoding, n)
        self._chunks: list[ChunkIndex] = sorted(
            (
                c
                for c in summary.chunk_indexes
                if c.message_index_offsets or c.message_start_time or c.message_end_time
            ),
            key=lambda c: c.chunk_start_offset,
        )
        if stats is not None and stats.message_count and not self._chunks:
            raise SessionReadError(
                f"{self.path}: its messages are not in indexed chunks (the recorder always "
                "chunks them); rewrite it with `needlebench recording repair`"
            )
        ends = [c.message_end_time for c in self._chunks]
        starts = [c.message_start_time for c in self._chunks]
        # running max of the ends (forward) and running min of the starts (from the end): both
        # monotone, so a time maps to a chunk position by bisection even where ranges overlap
        self._max_end: list[int] = []
        top = -1
        for e in ends:
            top = max(top, e)
            self._max_end.append(top)
        self._min_start: list[int] = [0] * len(starts)
        low = 2**64
        for k in range(len(starts) - 1, -1, -1):
            low = min(low, starts[k])
            self._min_start[k] = low
        self._span_ns = (
            (stats.message_start_time, stats.message_end_time)
            if stats is not None and stats.message_count
            else None
        )
        self._events: list[SessionEvent] | None = None

    def _unfinished(self, why: str) -> UnfinishedSessionError:
        return UnfinishedSessionError(
            f"{self.path}: not a finished session: {why} (still being recorded, or cut short "
            "by a crash or a kill); if it is not being recorded, recover it with "
            f"`needlebench recording repair {self.path}`"
        )

    def _decoders(
        self, schema_name: str, encoding: str
    ) -> tuple[Callable[[Any], Any] | None, BodyDecoder]:
        if encoding != "json":
            return None, opaque_decoder(encoding)
        if schema_name == IMAGE_SCHEMA:
            return None, frame_decoder(self._offset_ns)
        cls = self._classes.get(schema_name)
        if cls is None:
            return None, plain_decoder
        return fast_decoder(cls), generic_decoder(cls)

    # -- what the file says about itself -------------------------------------------------
    @property
    def clock_offset_s(self) -> float:
        """Epoch time minus bench clock time during the session."""
        return self._offset_ns / 1e9

    def _meta_ns(self, record: str, key: str) -> int | None:
        raw = self.metadata.get(record, {}).get(key)
        try:
            return None if raw is None else _decimal_ns(raw)
        except ValueError:
            log.warning("%s: metadata %s.%s unreadable: %r", self.path.name, record, key, raw)
            return None

    @property
    def start_epoch_ns(self) -> int:
        """When the session started (the recorder's start, else its first message)."""
        start = self._meta_ns("session", "start_time_epoch_s")
        if start is None:
            start = self._span_ns[0] if self._span_ns else self._offset_ns
        return start

    @property
    def end_epoch_ns(self) -> int:
        """When the session stopped (the recorder's stop, else its last message)."""
        end = self._meta_ns("session_end", "stop_time_epoch_s")
        if end is None:
            end = self._span_ns[1] if self._span_ns else self.start_epoch_ns
        if self._span_ns is not None:
            end = max(end, self._span_ns[1])
        return end

    @property
    def start_epoch_s(self) -> float:
        return self.start_epoch_ns / 1e9

    @property
    def end_epoch_s(self) -> float:
        return self.end_epoch_ns / 1e9

    @property
    def start_s(self) -> float:
        """The session's start on the bench clock."""
        return (self.start_epoch_ns - self._offset_ns) / 1e9

    @property
    def end_s(self) -> float:
        return (self.end_epoch_ns - self._offset_ns) / 1e9

    @property
    def duration_s(self) -> float:
        return (self.end_epoch_ns - self.start_epoch_ns) / 1e9

    @property
    def chunk_count(self) -> int:
        return len(self._chunks)

    @property
    def events(self) -> list[SessionEvent]:
        """The operator's marks (the ``events`` topic); only the chunks holding them are read.
        A mark that does not decode is left out and logged."""
        if self._events is None:
            out: list[SessionEvent] = []
            for topic, t_s, ev in self.messages(topics=[EVENTS_TOPIC], skip_malformed=True):
                if isinstance(ev, OperatorEvent):
                    out.append(SessionEvent(t_s, ev.label, ev.note))
                elif isinstance(ev, dict):
                    out.append(SessionEvent(t_s, str(ev.get("label", "")), str(ev.get("note", ""))))
                else:
                    log.warning("%s: %s at %.3f s is not an event", self.path.name, topic, t_s)
            self._events = out
        return self._events

    # -- reading chunks ---------------------------------------------------------------------
    def _require_fd(self) -> int:
        if self._fd is None:
            raise ValueError(f"{self.path}: the reader is closed")
        return self._fd

    def _read_at(self, offset: int, size: int) -> bytes:
        fd = self._require_fd()
        if hasattr(os, "pread"):
            return os.pread(fd, size, offset)
        with self._lock:  # no positional reads here: one seek-and-read at a time
            os.lseek(fd, offset, os.SEEK_SET)
            return os.read(fd, size)

    def _chunk_records(self, index: ChunkIndex) -> bytes:
        """The decompressed records of one chunk."""
        at = index.chunk_start_offset
        raw = self._read_at(at, index.chunk_length)
        where = f"{self.path}: chunk at byte {at}"
        if len(raw) < _CHUNK_HEAD.size + 4 or raw[0] != _OP_CHUNK:
            raise SessionReadError(f"{where}: not a chunk record (the chunk index is wrong)")
        pos = _CHUNK_HEAD.size
        usize = _CHUNK_HEAD.unpack_from(raw, 0)[4]
        (name_len,) = _U32.unpack_from(raw, pos)
        pos += 4
        compression = raw[pos : pos + name_len].decode("ascii", "replace")
        pos += name_len
        if pos + 8 > len(raw):
            raise SessionReadError(f"{where}: cut short")
        (records_len,) = _U64.unpack_from(raw, pos)
        pos += 8
        data = memoryview(raw)[pos : pos + records_len]  # no copy of the compressed bytes
        if len(data) != records_len:
            raise SessionReadError(f"{where}: cut short ({len(data)} of {records_len} bytes)")
        self.chunks_read += 1
        try:
            if compression == "zstd":
                return zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
            if compression == "lz4":
                return bytes(lz4.frame.decompress(data))
        except (zstandard.ZstdError, RuntimeError) as exc:
            raise SessionReadError(f"{where}: {compression} data corrupt: {exc}") from None
        if compression == "":
            return bytes(data)
        raise SessionReadError(f"{where}: unknown compression {compression!r}")

    def _chunk_messages(self, index: ChunkIndex, channels: set[int]) -> _Messages:
        """The messages of ``channels`` in one chunk, in file order. The chunk's message indexes
        (MCAP's, written after each chunk) say where every message starts, so numpy reads all
        their heads at once (``_indexed``); a chunk without them, or whose indexes disagree with
        its records, is walked record by record (``_walked``), which is the truth: a corrupt
        chunk raises SessionReadError there."""
        buf = self._chunk_records(index)
        found = self._indexed(index, buf) if index.message_index_offsets else None
        if found is None:
            found = self._walked(index, buf)
        keep = np.isin(found.channel, np.fromiter(channels, np.uint16, len(channels)))
        return found if keep.all() else found.take(keep)

    def _indexed(self, index: ChunkIndex, buf: bytes) -> _Messages | None:
        """Every message of a chunk found through its message indexes, each head checked (a
        message record, inside the chunk, not overlapping the next) and the records between
        them walked (a chunk's schemas and channels): they must fill the chunk exactly and hold
        no message the indexes left out. The channel of a message is its record's, whichever
        index listed it. None: the indexes and the records disagree."""
        base = index.chunk_start_offset + index.chunk_length
        raw = self._read_at(base, index.message_index_length)
        offsets: list[npt.NDArray[np.uint64]] = []
        for where in index.message_index_offsets.values():
            rel = where - base
            if rel < 0 or rel + _INDEX_HEAD.size > len(raw):
                return None
            op, _length, _cid, size = _INDEX_HEAD.unpack_from(raw, rel)
            if op != _OP_MESSAGE_INDEX or size % 16 or rel + _INDEX_HEAD.size + size > len(raw):
                return None
            pairs = np.frombuffer(raw, "<u8", size // 8, rel + _INDEX_HEAD.size)
            offsets.append(pairs[1::2])  # (log time, offset in the chunk's records)
        end = len(buf)
        at = np.sort(np.concatenate(offsets))
        if not at.size:
            none = _Messages.none(buf)
            return none if self._only_other_records(buf, none.start, none.stop) else None
        if int(at[-1]) > end - _HEAD.itemsize:
            return None
        pos = at.astype(np.int64)
        # the records' heads at every byte (overlapping), of which numpy takes those at pos
        heads = np.ndarray((end - _HEAD.itemsize + 1,), _HEAD, buf, 0, (1,))[pos]
        length = heads["length"]
        if np.any(
            (heads["op"] != _OP_MESSAGE)
            | (length < _MESSAGE_RECORD.size - _RECORD_HEAD.size)
            | (length > end)
        ):
            return None
        stop = pos + _RECORD_HEAD.size + length.astype(np.int64)
        if np.any(stop > end) or np.any(stop[:-1] > pos[1:]):  # overlapping, or the same twice
            return None
        if not self._only_other_records(buf, pos, stop):
            return None
        return _Messages(
            buf, pos + _MESSAGE_RECORD.size, stop, heads["channel"], heads["sequence"],
            heads["log_time"], heads["publish_time"],
        )  # fmt: skip

    @staticmethod
    def _only_other_records(
        buf: bytes, pos: npt.NDArray[np.int64], stop: npt.NDArray[np.int64]
    ) -> bool:
        """Whether the records around the messages at ``pos`` (ending at ``stop``) fill the
        rest of the chunk exactly and hold no message: the schemas and channels a chunk
        carries where a channel first appears."""
        ends = np.concatenate(([0], stop))  # where each gap starts
        starts = np.concatenate((pos, [len(buf)]))  # and where it must end
        for k in np.flatnonzero(ends != starts).tolist():
            at, until = int(ends[k]), int(starts[k])
            while at < until:
                if at + _RECORD_HEAD.size > until:
                    return False
                op, length = _RECORD_HEAD.unpack_from(buf, at)
                if op == _OP_MESSAGE:
                    return False
                at += _RECORD_HEAD.size + length
            if at != until:
                return False
        return True

    def _walked(self, index: ChunkIndex, buf: bytes) -> _Messages:
        """Every message of a chunk, its records walked one by one (one ``struct`` call each,
        rather than the mcap package's record objects, several times dearer)."""
        columns: list[tuple[int, int, int, int, int, int]] = []
        append = columns.append
        message_record = _MESSAGE_RECORD.unpack_from
        full = _MESSAGE_RECORD.size
        end = len(buf)
        pos = 0
        while pos < end:
            if pos + full <= end:
                op, length, cid, seq, log_ns, pub_ns = message_record(buf, pos)
            else:
                op, length = self._short_record(index, buf, pos)
            stop = pos + _RECORD_HEAD.size + length
            if stop > end or (op == _OP_MESSAGE and stop < pos + full):
                raise self._bad_record(index, pos, length, end)
            if op == _OP_MESSAGE:
                append((pos + full, stop, cid, seq, log_ns, pub_ns))
            pos = stop
        table = np.array(columns, np.uint64).reshape(-1, 6)
        return _Messages(
            buf, table[:, 0].astype(np.int64), table[:, 1].astype(np.int64),
            table[:, 2].astype(np.uint16), table[:, 3].astype(np.uint32), table[:, 4], table[:, 5],
        )  # fmt: skip

    def _messages_in(
        self, index: ChunkIndex, channels: set[int]
    ) -> list[tuple[int, int, int, int, bytes]]:
        """(channel, sequence, log ns, publish ns, body) of the messages of ``channels`` in one
        chunk, in file order."""
        return self._chunk_messages(index, channels).rows()

    def _short_record(self, index: ChunkIndex, buf: bytes, pos: int) -> tuple[int, int]:
        """The head of a record too short to be a message (the chunk's last)."""
        if pos + _RECORD_HEAD.size > len(buf):
            raise SessionReadError(
                f"{self.path}: chunk at byte {index.chunk_start_offset}: a record header cut "
                f"at byte {pos} of {len(buf)}"
            )
        op, length = _RECORD_HEAD.unpack_from(buf, pos)
        return int(op), int(length)

    def _bad_record(self, index: ChunkIndex, pos: int, length: int, end: int) -> SessionReadError:
        return SessionReadError(
            f"{self.path}: chunk at byte {index.chunk_start_offset}: the record at byte {pos} "
            f"({length} bytes) does not fit the chunk ({end} bytes) or is no message"
        )

    def _ns(self, t_s: float) -> int:
        """Bench clock seconds as epoch ns."""
        return round(t_s * 1e9) + self._offset_ns

    def _channel_ids(self, topics: Iterable[str] | None) -> set[int]:
        """The channels of ``topics`` (None: all); a topic the session lacks selects nothing."""
        if isinstance(topics, str):
            topics = [topics]
        if topics is None:
            return set(self._channels)
        wanted = set(topics)
        return {cid for cid, ch in self._channels.items() if ch.topic in wanted}

    @staticmethod
    def _may_hold(index: ChunkIndex, channels: set[int]) -> bool:
        offsets = index.message_index_offsets
        return not offsets or not channels.isdisjoint(offsets)

    # -- messages ---------------------------------------------------------------------------
    def messages(
        self,
        start_s: float | None = None,
        end_s: float | None = None,
        topics: Iterable[str] | None = None,
        *,
        skip_malformed: bool = False,
    ) -> Iterator[SessionMessage]:
        """Decoded messages with ``start_s <= log time < end_s`` (bench clock, None: open), in
        file order, chunk by chunk. Starting late costs one bisection and about one chunk's
        read. A malformed message raises ValueError (topic, sequence, reason) and a corrupt
        chunk SessionReadError (which chunk, why); with ``skip_malformed`` they are counted
        (``malformed`` per topic, ``corrupt_chunks``), logged, and the rest is read."""
        lo = -1 if start_s is None else self._ns(start_s) - TIME_TOLERANCE_NS
        hi = 2**64 if end_s is None else self._ns(end_s) - TIME_TOLERANCE_NS
        wanted = self._channel_ids(topics)
        if not wanted or hi <= lo:
            return
        first = bisect.bisect_left(self._max_end, lo)
        last = bisect.bisect_left(self._min_start, hi)  # chunks from here start at or after hi
        route = {cid: (ch.topic, ch.fast, ch) for cid, ch in self._channels.items()}
        make = tuple.__new__
        undecoded = _UNDECODED
        for k in range(first, last):
            index = self._chunks[k]
            if index.message_end_time < lo or index.message_start_time >= hi:
                continue
            if not self._may_hold(index, wanted):
                continue
            try:
                found = self._chunk_messages(index, wanted)
            except SessionReadError as exc:
                if not skip_malformed:
                    raise
                self.corrupt_chunks += 1
                log.warning("%s: skipped a chunk: %s", self.path.name, exc)
                continue
            keep = _within(found.log_ns, lo, hi)
            if keep is not None:
                found = found.take(keep)
            records = found.records
            starts = found.start.tolist()
            # the hot loop: a step per message, over plain lists (numpy's scalars cost more)
            times = _bench_s(found.log_ns, self._offset_ns)
            for cid, t_s, start, stop in zip(
                found.channel.tolist(), times, starts, found.stop.tolist(), strict=True
            ):
                topic, fast, ch = route[cid]
                body = records[start:stop]
                sample = undecoded
                if fast is not None:
                    try:  # noqa: SIM105 (suppress() costs a context manager per message)
                        sample = fast(body)  # msgspec, in C
                    except ValueError:
                        pass  # a null for a NaN, or malformed: the generic builder decides
                if sample is undecoded:  # no fast path, or it refused
                    at = bisect.bisect_left(starts, start)  # the starts increase
                    seq, log_ns = int(found.sequence[at]), int(found.log_ns[at])
                    try:
                        sample = ch.fallback(body, seq, log_ns, int(found.publish_ns[at]))
                    except ValueError as exc:
                        if not skip_malformed:
                            raise
                        self._skipped(topic, exc)
                        continue
                yield make(SessionMessage, (topic, t_s, sample))

    def _skipped(self, topic: str, exc: ValueError) -> None:
        if topic not in self.malformed:
            log.warning("%s: skipped (and any more of its topic): %s", self.path.name, exc)
        self.malformed[topic] = self.malformed.get(topic, 0) + 1

    def decode(self, schema_name: str, message: McapMessage, topic: str | None = None) -> Any:
        """One MCAP message as its record: the class the schema names, a ``FrameSample`` for a
        CompressedImage, a plain dict for a schema this reader does not know. A malformed body
        raises ValueError naming the topic, the sequence and the reason."""
        channel = self._channels.get(message.channel_id)
        encoding = channel.encoding if channel is not None else "json"
        name = topic if topic is not None else (channel.topic if channel is not None else "?")
        decoders = self._by_schema.get((schema_name, encoding))
        if decoders is None:  # building msgspec's decoder costs more than a message
            decoders = self._by_schema[schema_name, encoding] = self._decoders(
                schema_name, encoding
            )
        ch = Channel(message.channel_id, name, schema_name, encoding, decoders)
        return ch.decode(message.data, message.sequence, message.log_time, message.publish_time)

    # -- seeking ----------------------------------------------------------------------------
    def latest_before(
        self, t_s: float, topics: Iterable[str] | None = None, lookback_s: float = LOOKBACK_S
    ) -> dict[str, Any]:
        """For a seek to ``t_s``: the latest sample of each topic logged at or before it. Walks
        the chunks back from ``t_s`` until every topic is found for certain or ``lookback_s`` of
        session is exhausted; a topic not seen in the look-back is absent. Only the chunks that
        hold a topic still sought are read."""
        t_ns = self._ns(t_s) + TIME_TOLERANCE_NS
        floor_ns = t_ns - round(lookback_s * 1e9) - 2 * TIME_TOLERANCE_NS
        pending = self._channel_ids(topics)
        # per channel: (log ns, sequence, publish ns, body) of the best candidate so far
        best: dict[int, tuple[int, int, int, bytes]] = {}
        k = bisect.bisect_right(self._min_start, t_ns) - 1  # the last chunk starting <= t
        while k >= 0 and pending:
            reach = self._max_end[k]  # no chunk at or before k holds anything later
            if reach < floor_ns:
                break
            for cid in [c for c in pending if c in best and best[c][0] >= reach]:
                pending.discard(cid)  # found: nothing earlier in the file can beat it
            index = self._chunks[k]
            k -= 1
            if not pending or index.message_end_time < floor_ns:
                continue
            if index.message_start_time > t_ns or not self._may_hold(index, pending):
                continue
            local: dict[int, tuple[int, int, int, bytes]] = {}
            for cid, seq, log_ns, pub_ns, body in self._messages_in(index, pending):
                if floor_ns <= log_ns <= t_ns:
                    held = local.get(cid)
                    if held is None or log_ns >= held[0]:  # a tie: the later in the file
                        local[cid] = (log_ns, seq, pub_ns, body)
            for cid, cand in local.items():
                held = best.get(cid)
                if held is None or cand[0] > held[0]:
                    best[cid] = cand
        out: dict[str, Any] = {}
        chosen: dict[str, int] = {}
        for cid, (log_ns, seq, pub_ns, body) in best.items():
            ch = self._channels[cid]
            if ch.topic in chosen and chosen[ch.topic] >= log_ns:
                continue
            chosen[ch.topic] = log_ns
            out[ch.topic] = ch.decode(body, seq, log_ns, pub_ns)
        return out

    # -- timeline ---------------------------------------------------------------------------
    def series(
        self,
        topic: str,
        field: str,
        start_s: float | None = None,
        end_s: float | None = None,
        bins: int = 1000,
    ) -> Series:
        """A numeric ``field`` (dotted path: ``measured_deg``, ``tools.0.position_mm.2``) of
        ``topic`` over [start_s, end_s) (default: all of the session), downsampled to per-bin min, max
        and last for a timeline plot, or the samples themselves when the window holds fewer
        than 2 x bins. One streaming pass; memory bounded by ``bins``. Samples without the
        field (a tool missing, a null) are left out; a field the topic's records do not have
        at all, or one that is not a number, raises ValueError."""
        if bins < 1:
            raise ValueError(f"bins must be at least 1, got {bins}")
        if topic not in self.topics:
            raise ValueError(
                f"{self.path.name} has no topic {topic!r} (it has {sorted(self.topics)})"
            )
        samples = 0
        path = _field_path(field)
        if isinstance(path[0], int):
            raise ValueError(f"field {field!r}: a path starts with a field name")
        # open ends: the whole session, and every message of it (a stream's first samples
        # were received before the recording started; the last one is in)
        first_ns, last_ns = self.start_epoch_ns, self.end_epoch_ns
        if self._span_ns is not None:
            first_ns, last_ns = min(first_ns, self._span_ns[0]), max(last_ns, self._span_ns[1])
        t0_s = (first_ns - self._offset_ns) / 1e9 if start_s is None else start_s
        t1_s = (last_ns - self._offset_ns) / 1e9 if end_s is None else end_s
        if not t1_s > t0_s:
            raise ValueError(f"series window [{t0_s}, {t1_s}) is empty")
        lo = first_ns if start_s is None else self._ns(t0_s) - TIME_TOLERANCE_NS
        hi = last_ns + 1 if end_s is None else self._ns(t1_s) - TIME_TOLERANCE_NS
        limit = 2 * bins
        times: list[int] = []  # the samples not binned yet: all of them, at full rate
        values: list[float] = []
        binned: _Bins | None = None
        checked = False
        for cid, seq, log_ns, raw in self._field_values(topic, path, lo, hi):
            if not checked:
                checked = True
                if raw is _NO_FIELD:
                    raise ValueError(
                        f"topic {topic!r} has no field {path[0]!r} "
                        f"(its records have {self._fields_of(cid)})"
                    )
            if raw is None or raw is _NO_FIELD:
                continue
            if type(raw) is float:
                values.append(raw)
            elif isinstance(raw, int) and not isinstance(raw, bool):
                values.append(float(raw))
            else:
                raise ValueError(
                    f"topic {topic!r}, sequence {seq}: field {field!r} is {kind_of(raw)}, "
                    "not a number"
                )
            times.append(log_ns)
            if len(times) >= (SERIES_BATCH if binned is not None else limit):
                if binned is None:  # too many for full rate: bins from now on
                    binned = _Bins(self._ns(t0_s), self._ns(t1_s), bins)
                samples += len(times)
                binned.add(times, values)
                times, values = [], []
        samples += len(times)
        if binned is None:
            offset = self._offset_ns
            at_full = _frozen(values)
            stamps = _frozen([(t - offset) / 1e9 for t in times])
            return Series(
                topic, field, t0_s, t1_s, 0.0, True, samples, stamps, at_full, at_full, at_full
            )
        binned.add(times, values)
        filled = np.flatnonzero(binned.count)
        width_s = (t1_s - t0_s) / bins
        return Series(
            topic, field, t0_s, t1_s, width_s, False, samples,
            _frozen((t0_s + filled * width_s).tolist()),
            _frozen(binned.min[filled].tolist()),
            _frozen(binned.max[filled].tolist()),
            _frozen(binned.last[filled].tolist()),
        )  # fmt: skip

    def _field_values(
        self, topic: str, path: list[str | int], lo: int, hi: int
    ) -> Iterator[tuple[int, int, int, Any]]:
        """(channel, sequence, log ns, value at ``path``) of the topic's messages in [lo, hi):
        decoded as plain JSON, not as records (a plot needs one number of each)."""
        wanted = self._channel_ids([topic])
        decode_head = _head_decoder(str(path[0]))
        rest = path[1:]
        first = bisect.bisect_left(self._max_end, lo)
        last = bisect.bisect_left(self._min_start, hi)
        for k in range(first, last):
            index = self._chunks[k]
            if index.message_end_time < lo or not self._may_hold(index, wanted):
                continue
            for cid, seq, log_ns, _pub, body in self._messages_in(index, wanted):
                if cid not in wanted or not lo <= log_ns < hi:
                    continue
                ch = self._channels[cid]
                if ch.encoding != "json":
                    raise ValueError(f"topic {topic!r} is {ch.encoding}, not JSON: no fields")
                try:
                    value = decode_head(body).value
                except msgspec.ValidationError:  # JSON, but not an object
                    value = msgspec.UNSET
                except msgspec.DecodeError as exc:
                    raise ValueError(
                        f"topic {topic!r}, sequence {seq}: malformed message: not JSON: {exc}"
                    ) from None
                if value is msgspec.UNSET:
                    yield cid, seq, log_ns, _NO_FIELD
                else:
                    yield cid, seq, log_ns, _lookup(value, rest)

    def _fields_of(self, cid: int) -> list[str]:
        cls = self._classes.get(self._channels[cid].schema_name)
        return [f.name for f in dataclasses.fields(cls)] if cls is not None else ["?"]

    # -- closing ----------------------------------------------------------------------------
    def close(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)

    def __enter__(self) -> SessionReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_NO_FIELD: Any = object()  # a record without the series' top-level field
_UNDECODED: Any = object()

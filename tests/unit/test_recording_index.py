"""The session reader finds a chunk's messages through MCAP's message indexes: it reads the
same messages as a walk of the records, in the same order, and an index that disagrees with
the records (an entry left out, pointing astray, twice the same) costs a walk, never a message;
the log times on the bench clock are exactly Python's arithmetic."""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.writer import CompressionType, IndexType, Writer

from backend.recording import reader as reader_module
from backend.recording.encode import encode
from backend.recording.reader import SessionReader, SessionReadError
from hardware.samples import FbgSample, MotorSample

OFFSET_NS = 1_700_000_000_123_456_789  # epoch minus bench clock
TICKS = 120


def _samples() -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k in range(TICKS):
        t = 10.0 + 0.002 * k
        out.append(("devices/motor", MotorSample(seq=k, host_time_s=t, position=0.01 * k,
                                                 velocity=0.5, current_a=0.02)))  # fmt: skip
        for j in range(2):
            peaks = [[1540.0 + c + 0.001 * k + 0.1 * j, 1545.0 + c] for c in range(3)]
            out.append(("devices/fbg", FbgSample.from_lists(
                peaks, seq=2 * k + j, host_time_s=t - 0.001 + 0.0005 * j)))  # fmt: skip
        if k % 3 == 0:
            out.append(("devices/other", MotorSample(seq=k // 3, host_time_s=t, position=-1.0,
                                                     velocity=0.0, current_a=0.0)))  # fmt: skip
    return out


def _write(
    path: Path,
    compression: CompressionType = CompressionType.ZSTD,
    index_types: IndexType = IndexType.ALL,
) -> None:
    """The samples in an MCAP file as the recorder lays it out (schemas and channels in the
    chunk where they first appear), in small chunks."""
    with path.open("wb") as f:
        w = Writer(f, chunk_size=2048, compression=compression, index_types=index_types)
        w.start(profile="needlebench", library="test")
        w.add_metadata("session", {"clock_offset_s": f"{OFFSET_NS / 1e9:.9f}"})
        channels: dict[str, int] = {}
        for topic, sample in _samples():
            enc = encode(sample, frame_id=topic)
            if topic not in channels:
                sid = w.register_schema(
                    enc.schema_name, "jsonschema", json.dumps(enc.schema).encode()
                )
                channels[topic] = w.register_channel(topic, "json", sid)
            t_ns = round(sample.host_time_s * 1e9) + OFFSET_NS
            w.add_message(channels[topic], t_ns, enc.data, t_ns, sample.seq)
        w.finish()


def _read(path: Path, **kw: Any) -> list[tuple[str, float, str]]:
    """Every message as (topic, log time, repr of the sample): arrays by value."""
    with SessionReader(path) as r:
        return [(m.topic, m.log_time_s, _plain(m.sample)) for m in r.messages(**kw)]


def _plain(sample: Any) -> str:
    if isinstance(sample, FbgSample):
        return f"{sample!r} {[a.tolist() for a in sample.wavelengths_nm]}"
    return repr(sample)


@pytest.fixture(scope="module")
def walked(tmp_path_factory: pytest.TempPathFactory) -> list[tuple[str, float, str]]:
    """What a walk of every record reads: the file written without message indexes."""
    path = tmp_path_factory.mktemp("index") / "no-index.mcap"
    _write(path, index_types=IndexType.CHUNK | IndexType.METADATA | IndexType.ATTACHMENT)
    with SessionReader(path) as r:
        assert all(not c.message_index_offsets for c in r._chunks)
    return _read(path)


def _count_walks(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    walks = [0]
    walk = SessionReader._walked

    def counting(self: SessionReader, index: Any, buf: bytes) -> Any:
        walks[0] += 1
        return walk(self, index, buf)

    monkeypatch.setattr(SessionReader, "_walked", counting)
    return walks


def test_the_indexes_find_what_a_walk_finds_and_no_chunk_is_walked(
    tmp_path: Path, walked: list[tuple[str, float, str]], monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "s.mcap"
    _write(path)
    walks = _count_walks(monkeypatch)
    got = _read(path)
    assert got == walked
    assert len(got) == len(_samples())
    assert walks == [0]
    # a few topics of each chunk: through their indexes only
    fbg = _read(path, topics=["devices/fbg", "devices/other"])
    assert fbg == [m for m in walked if m[0] in ("devices/fbg", "devices/other")]
    assert walks == [0]


@pytest.mark.parametrize("compression", [CompressionType.NONE, CompressionType.LZ4])
def test_an_uncompressed_or_lz4_session_reads_the_same(
    tmp_path: Path, walked: list[tuple[str, float, str]], compression: CompressionType
) -> None:
    path = tmp_path / "other.mcap"
    _write(path, compression=compression)
    assert _read(path) == walked


def _index_entries(path: Path, chunk: int) -> dict[int, tuple[int, int]]:
    """Per channel of one chunk: (file offset of its message index's entries, their count)."""
    with SessionReader(path) as r:
        offsets = r._chunks[chunk].message_index_offsets
    data = path.read_bytes()
    out = {}
    for cid, at in offsets.items():
        op, _length, owner, size = struct.unpack_from("<BQHI", data, at)
        assert (op, owner) == (0x07, cid)
        out[cid] = (at + 15, size // 16)
    return out


def _left_out(data: bytearray, at: int, count: int, other: tuple[int, int]) -> None:
    struct.pack_into("<I", data, at - 4, (count - 1) * 16)  # the index forgets its last


def _astray(data: bytearray, at: int, count: int, other: tuple[int, int]) -> None:
    (offset,) = struct.unpack_from("<Q", data, at + 8)
    struct.pack_into("<Q", data, at + 8, offset + 3)  # into the middle of a record


def _twice(data: bytearray, at: int, count: int, other: tuple[int, int]) -> None:
    if count > 1:
        data[at + 16 : at + 32] = data[at : at + 16]  # its second entry is its first again


def _swapped(data: bytearray, at: int, count: int, other: tuple[int, int]) -> None:
    there = other[0]  # the first entries of two channels' indexes exchanged
    mine, theirs = bytes(data[at + 8 : at + 16]), bytes(data[there + 8 : there + 16])
    data[at + 8 : at + 16], data[there + 8 : there + 16] = theirs, mine


def _past_the_end(data: bytearray, at: int, count: int, other: tuple[int, int]) -> None:
    struct.pack_into("<Q", data, at + 8, 10**9)


@pytest.mark.parametrize(
    ("spoil", "walk"),
    [
        (_left_out, True),
        (_astray, True),
        (_twice, True),
        (_past_the_end, True),
        (_swapped, False),  # every message still listed once: a message's channel is its own
    ],
)
def test_an_index_that_disagrees_with_the_records_costs_a_walk_not_a_message(
    tmp_path: Path,
    walked: list[tuple[str, float, str]],
    spoil: Callable[[bytearray, int, int, tuple[int, int]], None],
    walk: bool,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    path = tmp_path / "s.mcap"
    _write(path)
    data = bytearray(path.read_bytes())
    entries = _index_entries(path, 3)
    (cid, (at, count)), (_other, other) = sorted(entries.items())[:2]
    spoil(data, at, count, other)
    path.write_bytes(bytes(data))
    walks = _count_walks(monkeypatch)
    assert _read(path) == walked
    assert (walks[0] > 0) == walk
    with SessionReader(path) as r:
        topic = r._channels[cid].topic
    assert _read(path, topics=[topic]) == [m for m in walked if m[0] == topic]


def test_a_record_cut_in_a_chunk_is_an_error_naming_the_chunk(tmp_path: Path) -> None:
    path = tmp_path / "plain.mcap"
    _write(path, compression=CompressionType.NONE)
    with SessionReader(path) as r:
        index = r._chunks[2]
    data = bytearray(path.read_bytes())
    # the first record of the chunk's records (after the chunk's own header) claims too much
    name_len = struct.unpack_from("<I", data, index.chunk_start_offset + 37)[0]
    first = index.chunk_start_offset + 37 + 4 + name_len + 8
    struct.pack_into("<Q", data, first + 1, 10**6)
    path.write_bytes(bytes(data))
    with SessionReader(path) as r:
        with pytest.raises(SessionReadError, match=rf"chunk at byte {index.chunk_start_offset}"):
            list(r.messages())
        kept = list(r.messages(skip_malformed=True))
        assert r.corrupt_chunks == 1
    assert 0 < len(kept) < len(_samples())


# -- log times on the bench clock ---------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(
    times=st.lists(st.integers(0, 2**64 - 1), max_size=20),
    offset=st.integers(-(2**63), 2**63),
    small=st.booleans(),
)
def test_bench_times_are_exactly_pythons_arithmetic(
    times: list[int], offset: int, small: bool
) -> None:
    if small:  # the common case: both within int64, numpy's way
        times = [t % 2**61 for t in times]
        offset %= 2**61
    log_ns = np.array(times, np.uint64)
    got = reader_module._bench_s(log_ns, offset)
    want = [(t - offset) / 1e9 for t in times]
    assert [math.copysign(1.0, g) * abs(g) for g in got] == want
    assert all(type(g) is float for g in got)


@pytest.mark.parametrize(
    ("lo", "hi", "want"),
    [
        (-1, 2**64, None),
        (0, 2**64, None),
        (15, 2**64, [False, True, True, True]),
        (-1, 30, [True, True, False, False]),
        (10, 2**64 - 1, [True, True, True, False]),
        (2**64 + 5, 2**64 + 9, [False, False, False, False]),
        (-5, -1, [False, False, False, False]),
    ],
)
def test_a_window_selects_as_integers_whatever_its_bounds(
    lo: int, hi: int, want: list[bool] | None
) -> None:
    log_ns = np.array([10, 20, 2**63 + 1, 2**64 - 1], np.uint64)
    keep = reader_module._within(log_ns, lo, hi)
    assert (keep if keep is None else keep.tolist()) == want

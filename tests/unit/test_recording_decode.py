"""Decoding session bodies back into records: msgspec's fast path for a record with float64
arrays (an FBG scan) gives exactly what the generic builder gives, a real ``FbgSample`` with
read-only arrays, and what it refuses goes the careful way or is a clear error."""

from __future__ import annotations

import json
import math
import pickle
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.recording.decode import Channel, fast_decoder, generic_decoder
from hardware.samples import FbgSample, MotorSample, Quality


def _channel(cls: type) -> Channel:
    fast = fast_decoder(cls)
    assert fast is not None
    return Channel(1, "devices/x", f"needlebench.{cls.__name__}", "json",
                   (fast, generic_decoder(cls)))  # fmt: skip


def _assert_same(fast: Any, slow: Any) -> None:
    """The same record: same class, scalar fields equal, arrays equal by value (NaN equal to
    NaN), float64 and read-only."""
    assert type(fast) is type(slow)
    for name in fast.__dataclass_fields__:
        a, b = getattr(fast, name), getattr(slow, name)
        if isinstance(b, tuple) and b and isinstance(b[0], np.ndarray):
            assert type(a) is tuple
            assert len(a) == len(b)
            for x, y in zip(a, b, strict=True):
                assert x.dtype == y.dtype == np.float64
                assert x.shape == y.shape
                assert np.array_equal(x, y, equal_nan=True)
                assert not x.flags.writeable
        elif isinstance(b, np.ndarray):
            assert a.dtype == b.dtype
            assert np.array_equal(a, b, equal_nan=True)
            assert not a.flags.writeable
        else:
            assert a == b
            assert type(a) is type(b)


def _fbg_body(peaks: list[Any], **fields: Any) -> bytes:
    body = {"seq": 7, "host_time_s": 5000.0015, "device_time_s": 5000.0013, "quality": "ok"}
    return json.dumps({**body, **fields, "wavelengths_nm": peaks}).encode()


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
peak = st.one_of(finite, st.integers(-(2**60), 2**60))
channels = st.lists(st.lists(peak, max_size=6), max_size=5)


@settings(max_examples=200, deadline=None)
@given(peaks=channels, quality=st.sampled_from(list(Quality)), device=st.one_of(st.none(), finite))
def test_an_fbg_scan_decodes_as_the_generic_builder_decodes_it(
    peaks: list[list[Any]], quality: Quality, device: float | None
) -> None:
    body = _fbg_body(peaks, quality=quality.value, device_time_s=device)
    fast = fast_decoder(FbgSample)
    assert fast is not None
    got = fast(body)
    _assert_same(got, generic_decoder(FbgSample)(body, 7, 0, 0))
    assert type(got) is FbgSample  # not the private subclass msgspec decoded into
    assert [a.tolist() for a in got.wavelengths_nm] == [[float(p) for p in c] for c in peaks]
    again = pickle.loads(pickle.dumps(got))
    assert type(again) is FbgSample
    _assert_same(got, again)  # (unpickled, numpy arrays are writable again: numpy's way)


@pytest.mark.parametrize(
    ("peaks", "check"),
    [
        ([[1550.0, None, 1551.5]], lambda w: math.isnan(w[0][1]) and w[0][2] == 1551.5),
        ([[1, 2], [3]], lambda w: w[0].tolist() == [1.0, 2.0] and w[1].tolist() == [3.0]),
        ([[[1.0, 2.0], [3.0, 4.0]]], lambda w: w[0].shape == (2, 2)),  # nested: a 2-D array
        ([[10**30, 1.5]], lambda w: w[0][0] == 1e30),
        ([], lambda w: w == ()),
        ([[]], lambda w: w[0].shape == (0,)),
    ],
)
def test_what_msgspec_refuses_as_floats_still_decodes_the_careful_way(
    peaks: list[list[Any]], check: Any
) -> None:
    body = _fbg_body(peaks)
    got = _channel(FbgSample).decode(body, 7, 0, 0)
    _assert_same(got, generic_decoder(FbgSample)(body, 7, 0, 0))
    assert check(got.wavelengths_nm)


@pytest.mark.parametrize(
    ("body", "reason"),
    [
        (_fbg_body([[1550.0, True]]), r"wavelengths_nm\.0\.1: expected a number, got bool"),
        (_fbg_body([[1550.0], ["x"]]), r"wavelengths_nm\.1\.0: expected a number, got str"),
        (_fbg_body([[1550.0, {"a": 1}]]), r"wavelengths_nm\.0\.1: expected a number, got dict"),
        (_fbg_body([1550.0]), r"wavelengths_nm\.0: expected an array, got float"),
        (_fbg_body([[1550.0]], seq="7"), r"seq: expected an integer, got str"),
        (b'{"seq": 7, "host_time_s": 1.0}', r"wavelengths_nm: missing"),
        (b'{"seq": 7, "host_time_s": 1.0, "wavelengths_nm": [[1.0', "not JSON"),
    ],
)
def test_a_malformed_scan_is_a_value_error_naming_the_item(body: bytes, reason: str) -> None:
    with pytest.raises(ValueError, match=rf"'devices/x', sequence 7.*{reason}"):
        _channel(FbgSample).decode(body, 7, 0, 0)


def test_an_integer_beyond_a_float_is_an_error_not_a_crash() -> None:
    huge = "1" + "0" * 400
    motor = f'{{"seq": 1, "host_time_s": {huge}, "position": 1, "velocity": 0, "current_a": 0}}'
    with pytest.raises(ValueError, match=r"host_time_s: an integer too large for a float"):
        _channel(MotorSample).decode(motor.encode(), 1, 0, 0)
    with pytest.raises(ValueError, match=r"wavelengths_nm\.0.*too large"):
        _channel(FbgSample).decode(_fbg_body([[1.5]]).replace(b"1.5", huge.encode()), 1, 0, 0)


# -- records of other layers: what the fast path takes, and what it leaves -----------------


@dataclass(frozen=True, slots=True, kw_only=True)
class _Spectrum:
    seq: int
    gains: npt.NDArray[np.float64]
    baseline: npt.NDArray[np.float64] | None = None
    label: str = "s"


@dataclass(frozen=True, slots=True, kw_only=True)
class _Checked:
    seq: int
    values: npt.NDArray[np.float64] = field(repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.values, np.ndarray):
            raise TypeError("values must be an array")


@dataclass(frozen=True, kw_only=True)
class _Counts:  # not slotted, and an integer array: the hook's way
    seq: int
    counts: npt.NDArray[np.int64]


@pytest.mark.parametrize(
    "body",
    [
        b'{"seq": 1, "gains": [1.0, 2.5], "baseline": [0.5], "label": "x"}',
        b'{"seq": 2, "gains": [1.0, 2.5]}',
        b'{"seq": 3, "gains": [], "baseline": null}',
        b'{"seq": 4, "gains": [null, 2]}',
    ],
)
def test_a_record_with_one_array_or_an_optional_one_decodes_the_same(body: bytes) -> None:
    got = _channel(_Spectrum).decode(body, 1, 0, 0)
    _assert_same(got, generic_decoder(_Spectrum)(body, 1, 0, 0))
    assert type(got) is _Spectrum


def test_a_record_with_a_post_init_or_integer_arrays_takes_the_hook() -> None:
    checked = _channel(_Checked).decode(b'{"seq": 1, "values": [1.0, 2.0]}', 1, 0, 0)
    assert isinstance(checked.values, np.ndarray)
    assert checked.values.tolist() == [1.0, 2.0]
    counts = _channel(_Counts).decode(b'{"seq": 1, "counts": [1, 2]}', 1, 0, 0)
    assert counts.counts.dtype == np.int64
    assert not counts.counts.flags.writeable
    # a record without arrays is msgspec's own decoder, no wrapper around it
    assert isinstance(fast_decoder(MotorSample), type(msgspec.json.Decoder().decode))

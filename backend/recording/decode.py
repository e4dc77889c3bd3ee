"""Session messages decoded back into the bus's records.

The reader (``backend.recording.reader``) finds the messages; this rebuilds the real record
classes (``hardware.samples``, ``backend.records``) from their dataclass fields and type hints:
a generic builder (``typing.get_type_hints``) that knows JSON's losses (tuples and arrays came
back as lists, enums as values, non-finite floats as null), and msgspec's typed JSON decoder
driven by the same classes as the fast path (several times faster, so that replay keeps well
ahead of real time; a record with float64 arrays, an FBG scan, without a Python hook per array:
``_lists_decoder``); whatever the fast path refuses goes through the generic builder, which
either builds the record or says which field is wrong and why. Frames come back from their
JPEG (``foxglove.CompressedImage``); a schema this does not know decodes to a plain dict.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import enum
import functools
import math
import struct
import types
import typing
from collections.abc import Callable, Iterable
from typing import Any

import cv2
import msgspec
import numpy as np
import numpy.typing as npt

import backend.records
import hardware.samples
from hardware.samples import FrameSample

IMAGE_SCHEMA = "foxglove.CompressedImage"


def _records_of(module: types.ModuleType) -> tuple[type, ...]:
    """The record classes a module defines (its dataclasses)."""
    return tuple(
        obj
        for obj in vars(module).values()
        if isinstance(obj, type)
        and dataclasses.is_dataclass(obj)
        and obj.__module__ == module.__name__
    )


# every record the bus carries is defined in one of these two modules
KNOWN_RECORDS: tuple[type, ...] = _records_of(hardware.samples) + _records_of(backend.records)


def record_classes(extra: Iterable[type] = ()) -> dict[str, type]:
    """The record classes by schema name (``needlebench.<ClassName>``, as ``encode`` names
    them); ``extra``: classes of other layers (an estimator's own record) to rebuild too."""
    return {f"needlebench.{cls.__name__}": cls for cls in (*KNOWN_RECORDS, *extra)}


# -- decoding -------------------------------------------------------------------------------


class _FieldError(ValueError):
    """A value that does not fit its field; ``where`` is its dotted path."""

    def __init__(self, where: str, why: str) -> None:
        super().__init__(f"{where or 'body'}: {why}")


_Convert = Callable[[Any, str], Any]  # (plain value, dotted path) -> field value


def _join(where: str, name: object) -> str:
    return f"{where}.{name}" if where else str(name)


def kind_of(value: object) -> str:
    return "null" if value is None else type(value).__name__


def _as_float(value: Any, where: str) -> float:
    if type(value) is float:
        return value
    if value is None:
        return math.nan  # to_plain writes a non-finite float as null
    if isinstance(value, int) and not isinstance(value, bool):
        try:
            return float(value)
        except OverflowError:
            raise _FieldError(where, "an integer too large for a float") from None
    raise _FieldError(where, f"expected a number, got {kind_of(value)}")


def _as_int(value: Any, where: str) -> int:
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    raise _FieldError(where, f"expected an integer, got {kind_of(value)}")


def _exact(kind: type) -> _Convert:
    def convert(value: Any, where: str) -> Any:
        if type(value) is not kind:
            raise _FieldError(where, f"expected {kind.__name__}, got {kind_of(value)}")
        return value

    return convert


def _any(value: Any, where: str) -> Any:
    return value


def _optional(inner: _Convert) -> _Convert:
    def convert(value: Any, where: str) -> Any:
        return None if value is None else inner(value, where)

    return convert


def _first_of(options: list[_Convert]) -> _Convert:
    def convert(value: Any, where: str) -> Any:
        reasons = []
        for option in options:
            try:
                return option(value, where)
            except _FieldError as exc:
                reasons.append(str(exc))
        raise _FieldError(where, " / ".join(reasons))

    return convert


def _enum(kind: type[enum.Enum]) -> _Convert:
    def convert(value: Any, where: str) -> Any:
        try:
            return kind(value)
        except ValueError:
            raise _FieldError(where, f"{value!r} is not a {kind.__name__}") from None

    return convert


def _sequence(item: _Convert, make: type) -> _Convert:
    def convert(value: Any, where: str) -> Any:
        if not isinstance(value, list):
            raise _FieldError(where, f"expected an array, got {kind_of(value)}")
        return make(item(v, _join(where, k)) for k, v in enumerate(value))

    return convert


def _fixed_tuple(items: list[_Convert]) -> _Convert:
    def convert(value: Any, where: str) -> Any:
        if not isinstance(value, list) or len(value) != len(items):
            got = len(value) if isinstance(value, list) else kind_of(value)
            raise _FieldError(where, f"expected {len(items)} items, got {got}")
        return tuple(
            c(v, _join(where, k)) for k, (c, v) in enumerate(zip(items, value, strict=True))
        )

    return convert


def _array_dtype(hint: Any) -> np.dtype[Any] | None:
    """The dtype of an ``npt.NDArray[...]`` hint (None: not an array hint)."""
    if hint is np.ndarray:
        return np.dtype(np.float64)
    if typing.get_origin(hint) is not np.ndarray:
        return None
    args = typing.get_args(hint)
    scalar = typing.get_args(args[1]) if len(args) == 2 else ()
    return np.dtype(scalar[0] if scalar and isinstance(scalar[0], type) else np.float64)


def _check_numbers(value: Any, where: str) -> None:
    if isinstance(value, list):
        for k, v in enumerate(value):
            _check_numbers(v, _join(where, k))
    elif value is not None and (type(value) not in (float, int)):
        raise _FieldError(where, f"expected a number, got {kind_of(value)}")


def _readonly_array(value: Any, dtype: np.dtype[Any], where: str) -> npt.NDArray[Any]:
    """A read-only array from its JSON list; null (a non-finite value) comes back as NaN."""
    if not isinstance(value, list):
        raise _FieldError(where, f"expected an array, got {kind_of(value)}")
    _check_numbers(value, where)
    try:
        arr = np.array(value, dtype=dtype)
    except (TypeError, ValueError, OverflowError) as exc:  # ragged nesting, or beyond float
        raise _FieldError(where, str(exc)) from None
    arr.flags.writeable = False
    return arr


def _array(dtype: np.dtype[Any]) -> _Convert:
    return lambda value, where: _readonly_array(value, dtype, where)


def _converter(hint: Any) -> _Convert:
    """How a plain JSON value becomes a value of type ``hint``."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        inner = (
            _converter(options[0])
            if len(options) == 1
            else _first_of([_converter(a) for a in options])
        )
        return _optional(inner) if len(options) < len(args) else inner
    dtype = _array_dtype(hint)
    if dtype is not None:
        return _array(dtype)
    if hint is float:
        return _as_float
    if hint is int:
        return _as_int
    if hint in (bool, str):
        return _exact(hint)
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        return _enum(hint)
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return _record_builder(hint)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return _sequence(_converter(args[0]), tuple)
        if args:
            return _fixed_tuple([_converter(a) for a in args])
        return _sequence(_any, tuple)
    if origin is list:
        return _sequence(_converter(args[0]) if args else _any, list)
    return _any  # dict, Any, or a hint JSON cannot say more about: the plain value


@functools.cache
def _record_builder(cls: type) -> _Convert:
    """A record of class ``cls`` from its plain dict, field by field from the type hints."""
    hints = typing.get_type_hints(cls)
    fields = [
        (
            f.name,
            _converter(hints[f.name]),
            f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING,
        )
        for f in dataclasses.fields(cls)
        if f.init
    ]

    def build(plain: Any, where: str) -> Any:
        if not isinstance(plain, dict):
            raise _FieldError(where, f"expected an object, got {kind_of(plain)}")
        kwargs = {}
        for name, convert, required in fields:
            if name in plain:
                kwargs[name] = convert(plain[name], _join(where, name))
            elif required:
                raise _FieldError(_join(where, name), "missing")
        try:
            return cls(**kwargs)
        except (TypeError, ValueError) as exc:
            raise _FieldError(where, f"{cls.__name__}: {exc}") from None

    return build


_F64 = np.dtype(np.float64)
_HOOK_DTYPES: dict[Any, np.dtype[Any] | None] = {}  # array hint -> dtype, as met
_PACKERS: dict[int, Callable[..., bytes]] = {}  # n -> packs n native doubles


def _packer(n: int) -> Callable[..., bytes]:
    pack = _PACKERS.get(n)
    if pack is None:
        pack = _PACKERS[n] = struct.Struct(f"={n}d").pack
    return pack


def _float_array(value: list[float]) -> npt.NDArray[np.float64]:
    """A read-only float64 array of a list of floats: packed into bytes, which numpy wraps
    read-only as they are (cheaper than ``np.array`` and then clearing its write flag)."""
    if not value:
        return _EMPTY  # numpy wraps no bytes as a writable array of its own
    return np.frombuffer(_packer(len(value))(*value), _F64)


_EMPTY: npt.NDArray[np.float64] = np.zeros(0)
_EMPTY.flags.writeable = False


def _msgspec_array_hook(kind: type, value: Any) -> Any:
    """msgspec's hook for the types it does not know: the records' numpy arrays. The common
    case, a flat list of floats, costs a type check per item (what refuses a text or a boolean
    that numpy would quietly convert) and one copy; anything else (integers, null for NaN,
    nesting, other dtypes) takes the careful way."""
    dtype = _HOOK_DTYPES.get(kind)
    if dtype is None:
        dtype = _HOOK_DTYPES[kind] = _array_dtype(kind)
        if dtype is None:
            raise NotImplementedError(f"no decoder for {kind}")
    if dtype is _F64 and type(value) is list:
        for item in value:
            if type(item) is not float:
                break
        else:
            return _float_array(value)
    try:
        return _readonly_array(value, dtype, "")
    except _FieldError as exc:
        raise ValueError(str(exc)) from None


def _float_arrays(value: list[list[float]]) -> tuple[npt.NDArray[np.float64], ...]:
    """``_float_array`` of each list (an FBG scan's channels), without a call per channel."""
    packers, frombuffer = _PACKERS, np.frombuffer
    return tuple(
        [frombuffer((packers.get(len(v)) or _packer(len(v)))(*v), _F64) if v else _EMPTY
         for v in value]
    )  # fmt: skip


_Listed = tuple[Any, Callable[[Any], Any]]  # (the hint msgspec checks, what makes the field)


def _as_lists(hint: Any) -> _Listed | None:
    """For a float64 array field (``NDArray``, a tuple of them, either optional): the lists of
    floats msgspec checks it as, item by item in C, and what makes the field of those lists;
    None for any other field."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        inner = [a for a in args if a is not type(None)]
        listed = _as_lists(inner[0]) if len(inner) == 1 and len(args) == 2 else None
        if listed is None:
            return None
        as_lists, make = listed
        return as_lists | None, lambda value: None if value is None else make(value)
    if _array_dtype(hint) is _F64:
        return list[float], _float_array
    args = typing.get_args(hint)
    if (
        typing.get_origin(hint) is tuple
        and len(args) == 2
        and args[1] is Ellipsis
        and _array_dtype(args[0]) is _F64
    ):
        return list[list[float]], _float_arrays
    return None


def _lists_decoder(cls: type, careful: Callable[[Any], Any]) -> Callable[[Any], Any] | None:
    """msgspec's decoder for a record with float64 arrays (``FbgSample``) that calls no hook.

    A hook per array (a Python call from C, a Python check of each item, a copy) was two
    thirds of an FBG scan's decoding. Instead msgspec decodes the body into a private subclass
    of ``cls`` that only says its arrays are lists of floats: msgspec checks each item in C
    (a text, a boolean, a null is refused there) and builds the record in C as it builds any
    dataclass. The subclass adds no slot, so its instance becomes a ``cls`` by a change of
    ``__class__`` (a record like any other, as equal, as picklable), and each list is then
    copied once into its read-only array. What msgspec refuses (a null for a NaN, say) goes
    to ``careful``, the hook's way. None: ``cls`` has no such array, or a ``__post_init__``
    (it would see lists), or a subclass of it would not share its layout."""
    hints = typing.get_type_hints(cls)
    listed = {f.name: _as_lists(hints[f.name]) for f in dataclasses.fields(cls)}
    arrays = {name: item for name, item in listed.items() if item is not None}
    if not arrays or hasattr(cls, "__post_init__"):
        return None
    namespace = {
        "__annotations__": {name: item[0] for name, item in arrays.items()},
        "__module__": __name__,
        "__qualname__": f"{cls.__qualname__}AsLists",
    }
    params = getattr(cls, "__dataclass_params__", None)
    try:
        as_lists: type = dataclasses.dataclass(
            frozen=bool(params and params.frozen), slots=True, kw_only=True
        )(type(f"{cls.__name__}AsLists", (cls,), namespace))
        decode_lists: Callable[[Any], Any] = msgspec.json.Decoder(
            type=as_lists, dec_hook=_msgspec_array_hook
        ).decode
    except (TypeError, ValueError):
        return None
    if any(
        getattr(as_lists, attr) != getattr(cls, attr)
        for attr in ("__basicsize__", "__dictoffset__", "__weakrefoffset__")
    ):
        return None
    put = object.__setattr__  # past a frozen record's __setattr__, as its __init__ goes
    makes = tuple((name, item[1]) for name, item in arrays.items())

    def decode(data: Any) -> Any:
        try:
            record = decode_lists(data)
        except msgspec.ValidationError:  # a null, an integer too large...: the careful way
            return careful(data)
        put(record, "__class__", cls)
        for name, make in makes:
            put(record, name, make(getattr(record, name)))
        return record

    return decode


_plain_json = msgspec.json.Decoder()

# (body, sequence, log time ns, publish time ns) -> sample; raises _FieldError or ValueError
BodyDecoder = Callable[[Any, int, int, int], Any]


def fast_decoder(cls: type) -> Callable[[Any], Any] | None:
    """msgspec's typed JSON decoder for ``cls`` (None if a field type is beyond it); a record
    with float64 arrays through ``_lists_decoder``."""
    try:
        careful: Callable[[Any], Any] = msgspec.json.Decoder(
            type=cls, dec_hook=_msgspec_array_hook
        ).decode
    except TypeError:
        return None
    return _lists_decoder(cls, careful) or careful


def generic_decoder(cls: type) -> BodyDecoder:
    builder = _record_builder(cls)

    def decode(data: Any, seq: int, log_ns: int, pub_ns: int) -> Any:
        try:
            plain = _plain_json.decode(data)
        except msgspec.DecodeError as exc:
            raise _FieldError("", f"not JSON: {exc}") from None
        return builder(plain, "")

    return decode


def frame_decoder(clock_offset_ns: int) -> BodyDecoder:
    """A ``FrameSample`` from a CompressedImage: the image decoded as stored (grey stays
    grey), host time from the log time, seq from the message's sequence, device time from the
    image's time stamp (the writer stamps the host time when the device gave none; then the
    publish time equals the log time)."""

    def decode(data: Any, seq: int, log_ns: int, pub_ns: int) -> FrameSample:
        try:
            body = _plain_json.decode(data)
        except msgspec.DecodeError as exc:
            raise _FieldError("", f"not JSON: {exc}") from None
        if not isinstance(body, dict):
            raise _FieldError("", f"expected an object, got {kind_of(body)}")
        stamp = body.get("timestamp")
        if not isinstance(stamp, dict):
            raise _FieldError("timestamp", f"expected an object, got {kind_of(stamp)}")
        sec = _as_int(stamp.get("sec"), "timestamp.sec")
        nsec = _as_int(stamp.get("nsec"), "timestamp.nsec")
        text = body.get("data")
        if not isinstance(text, str):
            raise _FieldError("data", f"expected base64 text, got {kind_of(text)}")
        try:
            encoded = base64.b64decode(text, validate=True)
        except binascii.Error as exc:
            raise _FieldError("data", f"not base64: {exc}") from None
        try:
            image = cv2.imdecode(np.frombuffer(encoded, np.uint8), cv2.IMREAD_UNCHANGED)
        except cv2.error as exc:
            raise _FieldError("data", f"not a decodable image: {exc}") from None
        if image is None:
            raise _FieldError("data", f"not a decodable {body.get('format', '?')} image")
        if image.dtype != np.uint8:
            raise _FieldError("data", f"a {image.dtype} image: frames are 8-bit")
        image = typing.cast(npt.NDArray[np.uint8], image)
        host_s = (log_ns - clock_offset_ns) / 1e9
        stamp_s = sec + nsec / 1e9
        stamped_host = pub_ns == log_ns and abs(stamp_s - host_s) < 1e-6
        device_s = None if stamped_host else stamp_s
        return FrameSample(seq=seq, host_time_s=host_s, device_time_s=device_s, image=image)

    return decode


def plain_decoder(data: Any, seq: int, log_ns: int, pub_ns: int) -> dict[str, Any]:
    """A message of a schema this reader does not know: its JSON as a plain dict."""
    try:
        plain = _plain_json.decode(data)
    except msgspec.DecodeError as exc:
        raise _FieldError("", f"not JSON: {exc}") from None
    return plain if isinstance(plain, dict) else {"value": plain}


def opaque_decoder(encoding: str) -> BodyDecoder:
    """A message in an encoding other than JSON: kept as bytes."""
    return lambda data, seq, log_ns, pub_ns: {"message_encoding": encoding, "data": bytes(data)}


class Channel:
    """One channel of the file and how its bodies decode: ``fast`` (msgspec, for the record
    classes; None otherwise) and ``body`` (the generic builder, the frame decoder, or plain
    JSON), whose errors ``fallback`` turns into a ValueError naming the topic, the sequence and
    the reason."""

    __slots__ = ("body", "encoding", "fast", "id", "schema_name", "topic")

    def __init__(
        self,
        cid: int,
        topic: str,
        schema_name: str,
        encoding: str,
        decoders: tuple[Callable[[Any], Any] | None, BodyDecoder],
    ) -> None:
        self.id = cid
        self.topic = topic
        self.schema_name = schema_name
        self.encoding = encoding
        self.fast, self.body = decoders

    def decode(self, data: Any, seq: int, log_ns: int, pub_ns: int) -> Any:
        if self.fast is not None:
            try:
                return self.fast(data)
            except ValueError:  # msgspec's errors: null for a NaN, or a malformed body
                pass
        return self.fallback(data, seq, log_ns, pub_ns)

    def fallback(self, data: Any, seq: int, log_ns: int, pub_ns: int) -> Any:
        try:
            return self.body(data, seq, log_ns, pub_ns)
        except (ValueError, TypeError) as exc:
            raise ValueError(
                f"topic {self.topic!r}, sequence {seq}, log time {log_ns} ns: "
                f"malformed {self.schema_name or 'schemaless'} message: {exc}"
            ) from None

"""msgpack codec of the wire contract; the only code that touches bytes.

A message travels as one msgpack map: its header and scalar fields as msgpack
values, and all of its numpy arrays together in one msgpack extension of type
``ARRAY_BLOCK_EXT`` under the key ``"_arrays"``, whose data is

    u32 little-endian table size | table | zero padding to a multiple of 8 | data

where the table is a msgpack array of ``[name, dtype code, shape]`` entries
and the data is the raw little-endian bytes of every array, in table order.
The encoder orders the arrays by item size (largest first), then dtype, so
every array is aligned to its item size and the float arrays of one dtype
are one contiguous run whose finiteness is one check. Decoding makes
no copy of the data (decoded arrays are read-only views of the block): a
table seen before is parsed and checked once (:class:`Layout` is memoised
by its bytes) into a numpy structured dtype with one field per array at its
offset, so one record view of the block yields every array in one C call,
which is what makes steady traffic cheap.

Decoding checks, in order: payload size, msgpack well-formedness, the array
table against the bytes, the schema name and major version, then the message
model (field types, array dtypes and shapes, cross-field dimensions,
finiteness). Every failure raises :class:`DecodeError` with a stable
``reason`` (a counter key) and a message that says exactly what was wrong.
"""

from __future__ import annotations

import math
import threading
from operator import attrgetter, itemgetter
from typing import Any, TypeVar

import msgpack
import numpy as np
import pydantic

from schemas.arrays import run_finite
from schemas.errors import DecodeError, EncodeError

ARRAY_BLOCK_EXT = 2
ARRAYS_KEY = "_arrays"  # no pydantic field can have this name
MAX_PAYLOAD_BYTES = 8 * 1024 * 1024
MAX_NDIM = 8
M = TypeVar("M", bound=pydantic.BaseModel)

# Wire dtype codes; the order is part of the contract (append only).
DTYPES: tuple[np.dtype, ...] = tuple(
    np.dtype(code)
    for code in ("<f8", "<f4", "<i8", "<i4", "<i2", "<u1", "|b1", "<u8", "<u4", "<u2", "<i1")
)
_CODE_OF = {dt: i for i, dt in enumerate(DTYPES)}  # native-order dtypes hash alike
_ORDER = {dt: (-dt.itemsize, i) for i, dt in enumerate(DTYPES)}  # block order: large items first
_ARRAYS_KEY_PACKED = msgpack.packb(ARRAYS_KEY, use_bin_type=True)


class Layout:
    """The parsed, size-checked table of one array block.

    ``names[i]`` is an array of ``dtypes[i]`` and ``shapes[i]`` that starts
    ``offsets[i]`` bytes into the block (the ext data, table included);
    ``float_runs`` are ``(count, dtype, offset)`` spans of consecutive
    float arrays of one dtype (one finiteness check each); ``size`` is the
    size the block must have. ``record`` is a structured dtype of itemsize
    ``size`` whose field ``names[i]`` is the subarray ``(dtypes[i],
    shapes[i])`` at ``offsets[i]`` (None if numpy cannot lay it out, which
    only a table far larger than any payload can cause), and ``fields`` maps
    a 0-d record to the tuple of its fields in table order.
    """

    __slots__ = ("names", "dtypes", "shapes", "offsets", "float_runs", "size", "data_bytes", "record", "fields")

    def __init__(self, table_bytes: bytes) -> None:
        try:
            table = msgpack.unpackb(table_bytes, raw=False, use_list=True)
        except Exception as exc:
            raise DecodeError("malformed", f"array table is not msgpack ({type(exc).__name__})") from None
        if not isinstance(table, list):
            raise DecodeError("malformed", "array table is not a list")
        names: list[str] = []
        dtypes: list[np.dtype] = []
        shapes: list[tuple[int, ...]] = []
        offsets: list[int] = []
        runs: list[list] = []  # [dtype, start, count]
        offset = base = _aligned(4 + len(table_bytes))
        for entry in table:
            if not (isinstance(entry, list) and len(entry) == 3 and isinstance(entry[0], str)
                    and type(entry[1]) is int and isinstance(entry[2], list)):
                raise DecodeError("malformed", f"array table entry {entry!r} is not [name, dtype code, shape]")
            name, code, shape = entry
            if name in names:
                raise DecodeError("malformed", f"array {name!r} appears twice in the array table")
            if not 0 <= code < len(DTYPES):
                raise DecodeError("bad_dtype", f"array {name!r} has unknown dtype code {code}")
            if len(shape) > MAX_NDIM or not all(type(n) is int and 0 <= n < 2**32 for n in shape):
                raise DecodeError("bad_shape", f"array {name!r} has shape {shape} (at most {MAX_NDIM} sizes >= 0)")
            dtype = DTYPES[code]
            count = math.prod(shape)
            if dtype.kind == "f":
                if runs and runs[-1][0] == dtype and runs[-1][1] + runs[-1][2] * dtype.itemsize == offset:
                    runs[-1][2] += count
                else:
                    runs.append([dtype, offset, count])
            names.append(name)
            dtypes.append(dtype)
            shapes.append(tuple(shape))
            offsets.append(offset)
            offset += count * dtype.itemsize
        self.names = tuple(names)
        self.dtypes = tuple(dtypes)
        self.shapes = tuple(shapes)
        self.offsets = tuple(offsets)
        self.float_runs = tuple((count, dtype, start) for dtype, start, count in runs if count)
        self.size = offset
        self.data_bytes = offset - base
        try:
            self.record = np.dtype({"names": names, "formats": list(zip(dtypes, shapes)),
                                    "offsets": offsets, "itemsize": offset})
        except (ValueError, TypeError, OverflowError):
            self.record = None
        self.fields = _getter(self.names)


class ArrayBlock:
    """The decoded arrays of one message: ``arrays`` by name, all views of
    the payload, their ``layout``, and whether every float in them is finite."""

    __slots__ = ("arrays", "layout", "finite")

    def __init__(self, arrays: dict[str, np.ndarray], layout: Layout, finite: bool) -> None:
        self.arrays = arrays
        self.layout = layout
        self.finite = finite


_LAYOUTS: dict[bytes, Layout] = {}  # table bytes -> parsed layout (memo)
_MAX_LAYOUTS = 512  # per memo; a full memo is cleared (layouts change with the number of people)


def _layout_of(table: bytes) -> Layout:
    layout = _LAYOUTS.get(table)
    if layout is None:
        layout = Layout(table)
        if len(_LAYOUTS) >= _MAX_LAYOUTS:
            _LAYOUTS.clear()
        _LAYOUTS[table] = layout
    return layout


def _unpack_block(code: int, data: bytes) -> ArrayBlock:
    """msgpack ext hook: the array block as views of ``data``."""
    if code != ARRAY_BLOCK_EXT:
        raise DecodeError("malformed", f"unknown msgpack extension type {code}")
    size = len(data)
    table_size = int.from_bytes(data[:4], "little")
    if size < 4 or _aligned(4 + table_size) > size:
        raise DecodeError("malformed", "array block truncated inside its table")
    layout = _layout_of(data[4 : 4 + table_size])
    if size != layout.size:
        raise DecodeError(
            "bad_shape",
            f"array block holds {size - layout.size + layout.data_bytes} bytes of data "
            f"but its table describes {layout.data_bytes}",
        )
    if layout.record is None:
        raise DecodeError("bad_shape", "the array table cannot be laid out as numpy arrays")
    arrays = dict(zip(layout.names, layout.fields(np.ndarray((), layout.record, data))))
    finite = all([run_finite(data, dtype, start, count) for count, dtype, start in layout.float_runs])
    return ArrayBlock(arrays, layout, finite)


def _getter(names: tuple[str, ...]) -> Any:
    """A function of a mapping returning the tuple of its values at ``names``."""
    if len(names) == 1:
        one = itemgetter(names[0])
        return lambda record: (one(record),)
    return itemgetter(*names) if names else (lambda record: ())


class _BlockPlan:
    """How to write the array block of one (names, dtypes, shapes) layout:
    ``ordered`` puts a message's arrays (in field order) in block order,
    ``wire_dtypes`` is the little-endian dtype each travels as (in block
    order), ``converts`` whether any array must change byte order, and
    ``prefix`` is everything before the data: the msgpack ext header, the
    table size, the table and its padding."""

    __slots__ = ("ordered", "wire_dtypes", "converts", "prefix")

    def __init__(self, names: tuple[str, ...], dtypes: tuple[np.dtype, ...], shapes: tuple[tuple[int, ...], ...]):
        wire_dtypes = []
        for name, dtype, shape in zip(names, dtypes, shapes):
            wire = dtype.newbyteorder("<") if dtype.byteorder == ">" else dtype
            if wire not in _ORDER:
                raise EncodeError(f"{name}: arrays of dtype {dtype} cannot travel on the wire")
            if len(shape) > MAX_NDIM:
                raise EncodeError(f"{name}: arrays of more than {MAX_NDIM} dimensions cannot travel ({len(shape)})")
            wire_dtypes.append(wire)
        # stable: arrays of one dtype stay in field order
        order = tuple(sorted(range(len(names)), key=lambda i: _ORDER[wire_dtypes[i]]))
        self.ordered = _getter(order)
        self.wire_dtypes = tuple(wire_dtypes[i] for i in order)
        self.converts = any(dtypes[i] != wire_dtypes[i] for i in order)
        table = msgpack.packb([[names[i], _CODE_OF[wire_dtypes[i]], shapes[i]] for i in order])
        head = len(table).to_bytes(4, "little") + table
        head += bytes(_aligned(len(head)) - len(head))
        size = len(head) + sum(math.prod(shapes[i]) * wire_dtypes[i].itemsize for i in order)
        self.prefix = _ext_prefix(size) + head


_PLANS: dict[tuple, _BlockPlan] = {}  # (*names, *dtypes, *shapes) -> plan (memo)
_DTYPE_OF = attrgetter("dtype")
_SHAPE_OF = attrgetter("shape")


def _array_block(names: list[str], arrays: list[np.ndarray]) -> tuple[bytes, list[np.ndarray]]:
    """The array block as its prefix and the arrays to write after it, in
    block order and wire byte order (not necessarily C-contiguous)."""
    n = len(names)
    key = (*names, *map(_DTYPE_OF, arrays), *map(_SHAPE_OF, arrays))
    plan = _PLANS.get(key)
    if plan is None:
        plan = _BlockPlan(key[:n], key[n : 2 * n], key[2 * n :])
        if len(_PLANS) >= _MAX_LAYOUTS:
            _PLANS.clear()
        _PLANS[key] = plan
    ordered = plan.ordered(arrays)
    if plan.converts:
        ordered = [np.ascontiguousarray(a, dtype) for a, dtype in zip(ordered, plan.wire_dtypes)]
    return plan.prefix, ordered


def _aligned(size: int) -> int:
    """``size`` rounded up to a multiple of 8."""
    return (size + 7) & ~7


def _ext_prefix(size: int) -> bytes:
    """msgpack ext 8/16/32 header of an ARRAY_BLOCK_EXT of ``size`` data bytes."""
    if size < 0x100:
        return bytes((0xC7, size, ARRAY_BLOCK_EXT))
    if size < 0x10000:
        return b"\xc8" + size.to_bytes(2, "big") + bytes((ARRAY_BLOCK_EXT,))
    return b"\xc9" + size.to_bytes(4, "big") + bytes((ARRAY_BLOCK_EXT,))


def _default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        raise EncodeError("numpy arrays travel only as top-level message fields")
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, pydantic.BaseModel):
        return dict(value.__dict__)
    raise EncodeError(f"cannot encode a value of type {type(value).__name__}")


def _map_header(n: int) -> bytes:
    if n < 16:
        return bytes((0x80 | n,))
    return b"\xde" + n.to_bytes(2, "big")


_PACKERS = threading.local()  # a msgpack Packer per thread (packb would make one per call)


def _pack(value: Any) -> bytes:
    packer = getattr(_PACKERS, "packer", None)
    if packer is None:
        packer = _PACKERS.packer = msgpack.Packer(default=_default, use_bin_type=True)
    return packer.pack(value)


def encode_map(fields: dict[str, Any]) -> bytes:
    """Encode a map of fields as a wire payload: top-level numpy arrays go
    into the array block, everything else is a msgpack value. The building
    block of :func:`encode`; tools and tests use it to write raw payloads.
    Raises EncodeError when the result exceeds MAX_PAYLOAD_BYTES."""
    scalars: dict[str, Any] = {}
    names: list[str] = []
    arrays: list[np.ndarray] = []
    for name, value in fields.items():
        if type(value) is np.ndarray:
            names.append(name)
            arrays.append(value)
        else:
            scalars[name] = value
    packed = _pack(scalars)
    if arrays:
        prefix, ordered = _array_block(names, arrays)
        parts = [_map_header(len(scalars) + 1), packed[1 if len(scalars) < 16 else 3 :],  # drop packed's map header
                 _ARRAYS_KEY_PACKED, prefix]
        try:
            payload = b"".join([*parts, *ordered])  # the one copy of the data
        except TypeError:  # join takes only C-contiguous arrays
            payload = b"".join([*parts, *map(np.ascontiguousarray, ordered)])
    else:
        payload = packed
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise EncodeError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    return payload


def encode(message: pydantic.BaseModel, **header: Any) -> bytes:
    """Encode a message; keyword arguments override header fields (the
    publisher stamps ``source``, ``seq`` and ``send_ns`` this way without
    copying the message). The header always carries the class's schema name
    and version. Raises EncodeError when the result exceeds MAX_PAYLOAD_BYTES.
    """
    stamp = message.header.__dict__  # type: ignore[attr-defined]
    head = {
        "schema": message.SCHEMA,  # type: ignore[attr-defined]
        "version": message.VERSION,  # type: ignore[attr-defined]
        "source": stamp["source"],
        "seq": stamp["seq"],
        "capture_ns": stamp["capture_ns"],
        "send_ns": stamp["send_ns"],
        **header,
    }
    try:
        return encode_map({**message.__dict__, "header": head})
    except EncodeError as exc:
        raise EncodeError(f"{type(message).__name__}: {exc}") from None


def peek_header(payload: bytes) -> dict[str, Any]:
    """The raw decoded map of a payload, its arrays merged in (unvalidated),
    for tools that inspect unknown traffic."""
    data = _unpack(payload, MAX_PAYLOAD_BYTES)
    block = data.pop(ARRAYS_KEY, None)
    if isinstance(block, ArrayBlock):
        data.update(block.arrays)
    return data


def _unpack(payload: bytes, max_bytes: int) -> dict[str, Any]:
    if len(payload) > max_bytes:
        raise DecodeError("oversized", f"payload of {len(payload)} bytes exceeds the limit of {max_bytes}")
    try:
        data = msgpack.unpackb(payload, ext_hook=_unpack_block, raw=False, strict_map_key=True, use_list=True)
    except DecodeError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise DecodeError("malformed", f"not a msgpack message ({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict):
        raise DecodeError("malformed", f"top level is a {type(data).__name__}, not a map")
    return data


def decode(payload: bytes, message_type: type[M], *, max_bytes: int = MAX_PAYLOAD_BYTES) -> M:
    """Decode and validate one message of ``message_type``.

    Raises DecodeError(reason, detail) with reason one of: oversized,
    malformed, bad_dtype, bad_shape, wrong_schema, wrong_version, invalid
    (a field failed validation; the detail names the field).
    """
    data = _unpack(bytes(payload), max_bytes)
    head = data.get("header")
    if not isinstance(head, dict):
        raise DecodeError("malformed", "message has no header map")
    schema = head.get("schema")
    if schema != message_type.SCHEMA:  # type: ignore[attr-defined]
        raise DecodeError(
            "wrong_schema", f"expected schema {message_type.SCHEMA!r}, got {schema!r}"  # type: ignore[attr-defined]
        )
    version = head.get("version")
    expected = message_type.VERSION  # type: ignore[attr-defined]
    if not isinstance(version, str) or version.split(".", 1)[0] != expected.split(".", 1)[0]:
        raise DecodeError(
            "wrong_version",
            f"{schema} version {version!r} is not compatible with this build's {expected} "
            "(major versions differ)",
        )
    try:
        return message_type.model_validate(data, context={"wire": True})
    except pydantic.ValidationError as exc:
        error = exc.errors(include_url=False)[0]
        where = ".".join(str(p) for p in error["loc"]) or "message"
        raise DecodeError("invalid", f"{schema}.{where}: {error['msg']}") from None

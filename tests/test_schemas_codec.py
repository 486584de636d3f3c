"""Round trip and rejection of every message of the wire contract."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bench.samples import node_detections
from schemas.arrays import all_finite, run_finite
from schemas.codec import ARRAY_BLOCK_EXT, ARRAYS_KEY, MAX_PAYLOAD_BYTES, decode, encode, encode_map, peek_header
from schemas.errors import DecodeError, EncodeError
from schemas.messages import MESSAGE_TYPES, Header, NodeDetections, PlanCommand, RobotState
from tests.message_strategies import messages


def _same(a, b) -> None:
    assert type(a) is type(b)
    for name in type(a).model_fields:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, name
            assert np.array_equal(x, y), name
        elif name != "header":
            assert x == y, name


@pytest.mark.parametrize("message_type", MESSAGE_TYPES, ids=lambda t: t.__name__)
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_every_message_round_trips(message_type, data) -> None:
    message = data.draw(messages(message_type))
    decoded = decode(encode(message), message_type)
    _same(message, decoded)
    assert decoded.header.schema_name == message_type.SCHEMA
    assert decoded.header.version == message_type.VERSION
    assert decoded.header.seq == message.header.seq
    assert decoded.header.capture_ns == message.header.capture_ns


def test_publisher_overrides_stamp_the_header_without_copying() -> None:
    message = node_detections(2)
    decoded = decode(encode(message, source="isn7", seq=42, send_ns=99), NodeDetections)
    assert (decoded.header.source, decoded.header.seq, decoded.header.send_ns) == ("isn7", 42, 99)
    assert decoded.header.capture_ns == message.header.capture_ns
    assert message.header.seq == 0  # the message itself is untouched


def _reason(payload: bytes, message_type=NodeDetections, **kw) -> str:
    with pytest.raises(DecodeError) as info:
        decode(payload, message_type, **kw)
    assert str(info.value)  # always says something
    return info.value.reason


def _tamper(message, **fields) -> bytes:
    """The message's payload with fields replaced (arrays go into the array block)."""
    data = peek_header(encode(message))
    for key, value in fields.items():
        if key == "header":
            data["header"].update(value)
        else:
            data[key] = value
    return encode_map(data)


def test_truncated_payloads_are_malformed() -> None:
    payload = encode(node_detections(3))
    for cut in (1, 10, len(payload) // 2, len(payload) - 1):
        assert _reason(payload[:cut]) in {"malformed", "bad_shape"}


@settings(max_examples=200, deadline=None)
@given(st.binary(min_size=0, max_size=300))
def test_random_bytes_are_rejected_with_a_reason(payload) -> None:
    assert _reason(payload) in {"malformed", "bad_dtype", "bad_shape", "wrong_schema", "wrong_version", "invalid"}


def test_oversized_payload_is_rejected_before_parsing() -> None:
    assert _reason(b"\x00" * 1025, max_bytes=1024) == "oversized"
    assert _reason(encode(node_detections(5)), max_bytes=1000) == "oversized"
    assert MAX_PAYLOAD_BYTES >= len(encode(node_detections(30)))


def test_wrong_major_version_is_rejected_and_minor_is_tolerated() -> None:
    message = node_detections(2)
    major = int(NodeDetections.VERSION.split(".")[0])
    with pytest.raises(DecodeError) as info:
        decode(_tamper(message, header={"version": f"{major + 1}.0"}), NodeDetections)
    assert info.value.reason == "wrong_version" and f"{major + 1}.0" in str(info.value)
    newer = decode(_tamper(message, header={"version": f"{major}.7"}, future_field=[1, 2, 3],
                           future_array=np.ones((2, 2))), NodeDetections)
    _same(message, newer)


def test_wrong_schema_is_rejected() -> None:
    state = RobotState(robot_id="bed1", stamp_ns=1, pose=np.zeros(3), velocity=np.zeros(3), wheel_speed=np.zeros(2),
                       steering=np.zeros(2), commanded=np.zeros(4))
    assert _reason(encode(state), NodeDetections) == "wrong_schema"


def test_wrong_shape_wrong_dtype_nan_and_bad_index_name_the_field() -> None:
    m = node_detections(3)
    cases = {
        "view_cov": (np.zeros((6, 17, 3))),  # missing an axis
        "pose": (np.zeros((4, 3))),  # P disagrees with the other fields
        "lidar_valid": (np.zeros((3, 17), dtype=np.float64)),  # dtype
        "joints": (np.full((3, 17, 3), np.nan)),  # NaN
        "yaw_bogus": None,
    }
    for field, value in cases.items():
        if value is None:
            continue
        with pytest.raises(DecodeError) as info:
            decode(_tamper(m, **{field: value}), NodeDetections)
        assert info.value.reason == "invalid", field
        assert field in str(info.value), str(info.value)
    bad_index = m.view_index.copy()
    bad_index[0, 0] = 7
    with pytest.raises(DecodeError, match="view_index"):
        decode(_tamper(m, view_index=(bad_index)), NodeDetections)
    with pytest.raises(DecodeError, match="infinity"):
        decode(_tamper(m, pose=(np.full((3, 3), np.inf))), NodeDetections)


def _block(entries: list, data: bytes) -> msgpack.ExtType:
    """An array block written by hand from the documented layout."""
    table = msgpack.packb(entries)
    head = len(table).to_bytes(4, "little") + table
    return msgpack.ExtType(ARRAY_BLOCK_EXT, head + bytes(-len(head) % 8) + data)


def _with_block(message, block: msgpack.ExtType) -> bytes:
    data = msgpack.unpackb(encode(message), raw=False, ext_hook=msgpack.ExtType)
    data[ARRAYS_KEY] = block
    return msgpack.packb(data, use_bin_type=True)


def test_array_bytes_must_match_their_table() -> None:
    m = node_detections(1)
    assert _reason(_with_block(m, _block([["joints", 0, [1, 17, 3]]], bytes(8)))) == "bad_shape"
    assert _reason(_with_block(m, _block([["joints", 99, [1]]], bytes(8)))) == "bad_dtype"
    assert _reason(_with_block(m, _block([["joints", 0, [1]], ["joints", 0, [1]]], bytes(16)))) == "malformed"
    assert _reason(_with_block(m, _block([["joints", 0]], bytes(8)))) == "malformed"
    assert _reason(_with_block(m, msgpack.ExtType(ARRAY_BLOCK_EXT, b"\xff\xff\0\0"))) == "malformed"
    assert _reason(_with_block(m, msgpack.ExtType(7, b"\0" * 8))) == "malformed"


def test_a_layout_seen_before_is_still_checked_against_each_payload() -> None:
    m = node_detections(2)
    assert decode(encode(m), NodeDetections)  # the layout is now memoised
    nan_joints = m.joints.copy()
    nan_joints[1, 5, 2] = np.nan
    with pytest.raises(DecodeError, match="joints: contains NaN"):
        decode(_tamper(m, joints=nan_joints), NodeDetections)
    payload = encode(m)
    assert _reason(payload[:-8]) in {"malformed", "bad_shape"}


def test_arrays_travel_as_raw_little_endian_bytes() -> None:
    m = node_detections(2)
    raw = peek_header(encode(m))
    assert isinstance(raw["view_cov"], np.ndarray) and raw["view_cov"].dtype == np.dtype("<f8")
    plain = msgpack.unpackb(encode(m), raw=False, ext_hook=lambda code, data: (code, data))
    code, data = plain[ARRAYS_KEY]
    assert code == ARRAY_BLOCK_EXT and np.ascontiguousarray(m.view_cov, "<f8").tobytes() in data
    decoded = decode(encode(m), NodeDetections)
    for name in ("view_cov", "view_keypoints", "view_index", "camera_capture_ns"):  # 8, 4, 4 and 8-byte items
        array = getattr(decoded, name)
        assert array.flags.aligned and not array.flags.writeable, name


def test_producers_cannot_build_non_finite_or_inconsistent_messages() -> None:
    with pytest.raises(ValueError, match="NaN"):
        RobotState(robot_id="b", stamp_ns=1, pose=[0, np.nan, 0], velocity=np.zeros(3), wheel_speed=np.zeros(2),
                   steering=np.zeros(2), commanded=np.zeros(4))
    with pytest.raises(ValueError, match="valid_until_ns"):
        PlanCommand(robot_id="b", u0=np.zeros(4), u_seq=np.zeros((10, 4)), x_pred=np.zeros((21, 3)),
                    plan_ns=10, valid_until_ns=5)
    with pytest.raises(EncodeError):
        encode(node_detections(1).model_copy(update={"timings_ms": {"x": object()}}))
    with pytest.raises(ValueError):
        Header(seq=-1)


def test_non_contiguous_and_big_endian_arrays_travel_as_c_order_little_endian() -> None:
    strided = np.arange(12.0).reshape(3, 4)[:, ::2]
    big = np.array([[1, 2], [3, 4]], dtype=">i4")
    raw = peek_header(encode_map({"header": {}, "strided": strided, "big": big, "plain": np.ones(3, "<f4")}))
    assert raw["strided"].dtype == np.dtype("<f8") and np.array_equal(raw["strided"], strided)
    assert raw["big"].dtype == np.dtype("<i4") and np.array_equal(raw["big"], big)
    assert np.array_equal(raw["plain"], np.ones(3))


def test_finiteness_check_finds_any_nan_or_infinity_and_accepts_huge_finite_values() -> None:
    for dtype in ("<f8", "<f4"):
        for n in (1, 17, 1000):
            for i in (0, n // 2, n - 1):
                for bad in (np.nan, np.inf, -np.inf):
                    x = np.ones(n, dtype)
                    x[i] = bad
                    assert not all_finite(x), (dtype, n, i, bad)
        assert all_finite(np.ones((3, 4), dtype)[:, ::2]) and all_finite(np.zeros((0, 3), dtype))
    with np.errstate(over="ignore"):  # x . x overflows: the element-wise fallback decides
        assert all_finite(np.array([1e200, -1e300]))
        assert not all_finite(np.array([1e200, np.nan]))


def test_run_finiteness_on_raw_bytes_finds_any_nan_or_infinity_and_accepts_huge_finite_values() -> None:
    for code in ("<f8", "<f4"):
        dtype = np.dtype(code)
        huge = np.finfo(dtype).max  # its last byte is 0x7F: decided element-wise
        for n in (1, 17, 1000):
            for i in (0, n // 2, n - 1):
                for bad in (np.nan, np.inf, -np.inf, -np.nan):
                    x = np.ones(n, dtype)
                    x[i] = bad
                    block = bytes(8) + x.tobytes() + bytes(8)
                    assert not run_finite(block, dtype, 8, n), (code, n, i, bad)
                x = np.full(n, -2.5, dtype)
                x[i] = -huge if i % 2 else huge
                assert run_finite(bytes(16) + x.tobytes(), dtype, 16, n), (code, n, i)
        assert run_finite(b"", dtype, 0, 0)

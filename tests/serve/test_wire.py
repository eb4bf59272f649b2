"""The msgpack codec against openpi's own (`openpi_client.msgpack_numpy`, when installed) in both directions, and
its refusals of malformed input."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from amc_jax.serve import wire

SAMPLES = {
    "actions": np.arange(50 * 16, dtype=np.float32).reshape(50, 16) / 7,
    "img": np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3),
    "mask": np.array([True, False]),
    "i64": np.array([-(2**40), 3], np.int64),
    "scalar": np.float32(2.5),
    "nested": {"prompt": "pick up the apple", "n": 3, "xs": [1.0, 2.0], "b": b"raw"},
    "view": np.arange(24, dtype=np.float64).reshape(4, 6)[:, ::2],  # not contiguous
}


def _check(got, want):
    if isinstance(want, dict):
        assert set(got) == set(want)
        for k in want:
            _check(got[k], want[k])
    elif isinstance(want, (np.ndarray, np.generic)):
        assert got.dtype == want.dtype and np.shape(got) == np.shape(want)
        np.testing.assert_array_equal(got, want)
    else:
        assert got == want


def test_roundtrip():
    _check(wire.decode(wire.encode(SAMPLES)), SAMPLES)


def test_interoperates_with_openpi_client_codec():
    mn = pytest.importorskip("openpi_client.msgpack_numpy")
    plain = {k: v for k, v in SAMPLES.items() if k != "view"}  # openpi packs only contiguous arrays faithfully
    _check(wire.decode(mn.packb(plain)), plain)
    _check(mn.unpackb(wire.encode(SAMPLES)), SAMPLES)


def test_str_tag_keys_are_accepted():
    """msgpack libraries of other languages write the tag keys as str."""
    a = np.ones((2, 3), np.float32)
    raw = msgpack.packb({"x": {"__ndarray__": True, "data": a.tobytes(), "dtype": "<f4", "shape": [2, 3]}})
    np.testing.assert_array_equal(wire.decode(raw)["x"], a)


@pytest.mark.parametrize(
    "obj, match",
    [
        ({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}, "not allowed"),
        ({b"__ndarray__": True, b"data": b"\0" * 16, b"dtype": "<c8", b"shape": [2]}, "not allowed"),
        ({b"__ndarray__": True, b"data": b"\0" * 7, b"dtype": "<f4", b"shape": [2]}, "needs 8 bytes, got 7"),
        ({b"__ndarray__": True, b"data": b"", b"dtype": "nope", b"shape": [0]}, "not a numpy dtype"),
        ({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]}, "non-negative"),
        ({b"__ndarray__": True, b"data": "text", b"dtype": "<f4", b"shape": [1]}, "'data' \\(bytes\\)"),
    ],
)
def test_malformed_arrays(obj, match):
    with pytest.raises(wire.WireError, match=match):
        wire.decode(msgpack.packb({"x": obj}))


def test_malformed_messages():
    for raw in (b"\xc1", b"\x92\x01", msgpack.packb({"a": 1}) + b"\x00"):
        with pytest.raises(wire.WireError, match="malformed msgpack"):
            wire.decode(raw)
    with pytest.raises(wire.WireError, match="text frame"):
        wire.decode("hello")
    with pytest.raises(TypeError, match="cannot send"):
        wire.encode({"x": object()})


def test_malformed_message_reply_has_a_detail():
    """msgpack's FormatError carries no message: the reply still says what was wrong (issue 30)."""
    with pytest.raises(wire.WireError) as e:
        wire.decode(b"\xc1\x00")
    text = str(e.value)
    assert "FormatError: a byte that starts no msgpack value" in text and "2 bytes, starting c1 00" in text
    assert not text.rstrip().endswith(":")

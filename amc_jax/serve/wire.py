"""The wire format of openpi's policy server: msgpack, with numpy arrays as tagged maps (our own codec).

openpi (`openpi_client.msgpack_numpy`, read for the format only) encodes an `np.ndarray` as the map
    {b"__ndarray__": True, b"data": <raw bytes, C order>, b"dtype": <dtype.str, e.g. "<f4">, b"shape": [...]}
and a numpy scalar as {b"__npgeneric__": True, b"data": <python value>, b"dtype": <dtype.str>}; everything else is
plain msgpack (str keys, str values as msgpack str, bytes as bin). Its client sends one such map per request as a
binary websocket frame, and reads a text frame as an error message. We accept the tag keys as bytes or str (other
languages' msgpack libraries write str keys) and check every decoded array before it reaches the model: no object /
void / complex dtypes, the byte count matching the shape, at most 8 dimensions.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np

__all__ = ["WireError", "decode", "encode"]

_ARRAY_TAG = (b"__ndarray__", "__ndarray__")
_SCALAR_TAG = (b"__npgeneric__", "__npgeneric__")
_REFUSED_KINDS = "OVcMm"  # object / void / complex / datetime: not plain numbers


_FORMAT_ERRORS = {  # msgpack exceptions raised without a message
    "FormatError": "a byte that starts no msgpack value (e.g. 0xc1, reserved)",
    "StackError": "nested too deeply",
}


class WireError(ValueError):
    """A message that is not valid msgpack or holds a malformed array."""


def _get(obj: dict, name: str):
    return obj[name.encode()] if name.encode() in obj else obj.get(name)


def _dtype(spec) -> np.dtype:
    if isinstance(spec, bytes):
        spec = spec.decode("ascii", "replace")
    try:
        dt = np.dtype(str(spec))
    except TypeError as e:
        raise WireError(f"array dtype {spec!r} is not a numpy dtype") from e
    if dt.kind in _REFUSED_KINDS or dt.hasobject:
        raise WireError(f"array dtype {dt} is not allowed (numbers and bool only)")
    return dt


def _unpack_hook(obj: dict):
    if any(k in obj for k in _ARRAY_TAG):
        dt, data, shape = _dtype(_get(obj, "dtype")), _get(obj, "data"), _get(obj, "shape")
        if not isinstance(data, bytes) or not isinstance(shape, (list, tuple)):
            raise WireError("array map needs 'data' (bytes) and 'shape' (list)")
        if len(shape) > 8 or not all(isinstance(s, int) and s >= 0 for s in shape):
            raise WireError(f"array shape {list(shape)} is not a list of at most 8 non-negative ints")
        if math.prod(shape) * dt.itemsize != len(data):
            raise WireError(f"array of shape {list(shape)} and dtype {dt} needs {math.prod(shape) * dt.itemsize} "
                            f"bytes, got {len(data)}")  # fmt: skip
        return np.frombuffer(data, dtype=dt).reshape(shape)
    if any(k in obj for k in _SCALAR_TAG):
        return _dtype(_get(obj, "dtype")).type(_get(obj, "data"))
    return obj


def _pack_default(obj):
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in _REFUSED_KINDS:
            raise TypeError(f"cannot send an array of dtype {obj.dtype}")
        a = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": list(a.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send a {type(obj).__name__}")


def encode(obj) -> bytes:
    """msgpack bytes of a dict of numbers, strings, numpy arrays / scalars, lists and dicts."""
    return msgpack.packb(obj, default=_pack_default, use_bin_type=True)


def decode(data: bytes | str):
    """The object of one message; malformed input raises WireError naming the problem."""
    if isinstance(data, str):
        raise WireError("expected a binary msgpack frame, got a text frame")
    try:
        return msgpack.unpackb(data, object_hook=_unpack_hook, raw=False)
    except WireError:
        raise
    except Exception as e:  # noqa: BLE001 - msgpack raises several types (ExtraData, FormatError, ValueError, ...)
        detail = str(e) or _FORMAT_ERRORS.get(type(e).__name__, "not decodable")
        head = data[:16].hex(" ")
        raise WireError(
            f"malformed msgpack message ({len(data)} bytes, starting {head or '(empty)'}): {type(e).__name__}: "
            f"{detail} (send one msgpack map per binary frame, e.g. openpi_client.msgpack_numpy.packb)"
        ) from None

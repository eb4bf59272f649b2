"""A minimal safetensors writer (float32 / bfloat16 / integer numpy arrays), streaming one tensor at a time.

Format (safetensors spec): u64 little-endian header size N, N bytes of JSON {key: {dtype, shape, data_offsets}},
optional "__metadata__" {str: str}, then the raw little-endian tensor bytes. Written here so that a bfloat16 export
needs neither torch nor the safetensors package's numpy bf16 support; the tests read the file back with
`safetensors.torch.load_file`.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Callable
from collections.abc import Mapping
from pathlib import Path

import ml_dtypes
import numpy as np

_DTYPES = {
    np.dtype(np.float32): "F32",
    np.dtype(ml_dtypes.bfloat16): "BF16",
    np.dtype(np.float16): "F16",
    np.dtype(np.int32): "I32",
    np.dtype(np.int64): "I64",
    np.dtype(np.bool_): "BOOL",
}
NUMPY_DTYPES = {"float32": np.dtype(np.float32), "bfloat16": np.dtype(ml_dtypes.bfloat16)}


def save_file(tensors: Mapping[str, np.ndarray], path: str | Path, metadata: Mapping[str, str] | None = None) -> int:
    """Write `tensors` (sorted by key) to `path`; returns the file size in bytes."""
    specs = {k: (tuple(v.shape), np.dtype(v.dtype)) for k, v in tensors.items()}
    return save_streaming(specs, tensors.__getitem__, path, metadata)


def save_streaming(
    specs: Mapping[str, tuple[tuple[int, ...], np.dtype | type]],  # dtype: np.dtype or a scalar type (np.float32)
    get: Callable[[str], np.ndarray],
    path: str | Path,
    metadata: Mapping[str, str] | None = None,
) -> int:
    """Write tensors described by `specs` {key: (shape, dtype)}, fetching each one with `get(key)` only when it is
    written: peak memory is one tensor beyond the source (matters for the 3.4B paper variant)."""
    header, offset = {}, 0
    keys = sorted(specs)
    for k in keys:
        shape, dt = specs[k]
        dt = np.dtype(dt)
        if dt not in _DTYPES:
            raise TypeError(f"safetensors: tensor {k!r} has unsupported dtype {dt}")
        n = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
        header[k] = {"dtype": _DTYPES[dt], "shape": [int(s) for s in shape], "data_offsets": [offset, offset + n]}
        offset += n
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)  # the spec recommends 8-byte alignment of the data section
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(blob)))
        f.write(blob)
        for k in keys:
            a = np.ascontiguousarray(get(k))
            shape, dt = specs[k]
            if tuple(a.shape) != tuple(shape) or np.dtype(a.dtype) != np.dtype(dt):
                raise ValueError(f"safetensors: {k!r} is {a.shape} {a.dtype}, header says {tuple(shape)} {dt}")
            f.write(a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes())
    return 8 + len(blob) + offset

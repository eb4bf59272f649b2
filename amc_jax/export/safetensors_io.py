"""A minimal safetensors writer (float32 / bfloat16 / integer numpy arrays), streaming one tensor at a time.

Format (safetensors spec): u64 little-endian header size N, N bytes of JSON {key: {dtype, shape, data_offsets}},
optional "__metadata__" {str: str}, then the raw little-endian tensor bytes. Written here so that a bfloat16 export
needs neither torch nor the safetensors package's numpy bf16 support; the tests read the file back with
`safetensors.torch.load_file`.
"""

from __future__ import annotations

import json
import struct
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
    header, offset = {}, 0
    keys = sorted(tensors)
    for k in keys:
        a = tensors[k]
        dt = np.dtype(a.dtype)
        if dt not in _DTYPES:
            raise TypeError(f"safetensors: tensor {k!r} has unsupported dtype {dt}")
        n = int(a.size) * dt.itemsize
        header[k] = {"dtype": _DTYPES[dt], "shape": [int(s) for s in a.shape], "data_offsets": [offset, offset + n]}
        offset += n
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)  # the spec recommends 8-byte alignment of the data section
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(blob)))
        f.write(blob)
        for k in keys:
            f.write(np.ascontiguousarray(tensors[k]).astype(tensors[k].dtype.newbyteorder("<"), copy=False).tobytes())
    return 8 + len(blob) + offset

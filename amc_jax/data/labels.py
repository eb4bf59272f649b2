"""FK-derived horizon labels as the data pipeline sees them (SPEC section 2): a per-frame, per-arm table.

The label sidecar `DIR/amc_labels/` is written by `python -m amc_jax.labels`. The pipeline only needs random access
by global frame index, so it codes against the small `LabelSource` protocol; `load_labels` opens the sidecar.

Per frame and arm (arm axis [right, left]):
  label_kind     i32 (2,)      0 none, 1 single, 2 dual, 3 drop (Top-5 mixture), 4 hold
  label_weights  f32 (2, 13)   normalized target weights over the atoms (sum 1 where kind != 0, else 0)
  label_atoms    i32 (2, 2)    the chosen atom indices (single: [k, -1]; dual: [k1, k2]; else [-1, -1])
  displacement   f32 (2, 6)    TCP translation (m) and rotation log (rad) over the valid horizon, base frame
  label_horizon  i32 (2,)      how many of the H steps the label saw (shorter near the episode end)

Axis legend: N frames, M atoms (13), arm axis 2 = [right, left].
"""

from __future__ import annotations

import glob
import os
from typing import Protocol
from typing import runtime_checkable

import numpy as np

from amc_jax.atoms import NUM_ATOMS
from amc_jax.conventions import NUM_LABEL_KINDS
from amc_jax.labels.sidecar import load_sidecar

__all__ = ["LABEL_FIELDS", "ArrayLabels", "LabelSource", "NoLabels", "load_labels"]

# field -> (per-frame shape, dtype, fill value for "no label")
LABEL_FIELDS: dict[str, tuple[tuple[int, ...], np.dtype, float]] = {
    "label_kind": ((2,), np.dtype(np.int32), 0),
    "label_weights": ((2, NUM_ATOMS), np.dtype(np.float32), 0.0),
    "label_atoms": ((2, 2), np.dtype(np.int32), -1),
    "displacement": ((2, 6), np.dtype(np.float32), 0.0),
    "label_horizon": ((2,), np.dtype(np.int32), 0),
}
REQUIRED_FIELDS = ("label_kind", "label_weights")
# other spellings a sidecar may use (amc_jax.labels.HorizonLabels names its fields kind / atoms / weights / ...)
ALIASES = {
    "kind": "label_kind",
    "weights": "label_weights",
    "atoms": "label_atoms",
    "horizon": "label_horizon",
    "valid_horizon": "label_horizon",
}


@runtime_checkable
@runtime_checkable  # checkable as an annotation by the test suite's runtime checks
class LabelSource(Protocol):
    """Random access to per-frame labels by global frame index."""

    def __len__(self) -> int: ...

    def get(self, index: int) -> dict[str, np.ndarray]:
        """All `LABEL_FIELDS` for one frame, with the shapes and dtypes listed there."""
        ...


class ArrayLabels:
    """Labels held as whole-dataset arrays {field: (N, ...)}; missing optional fields get their fill value."""

    def __init__(self, arrays: dict[str, np.ndarray], num_frames: int | None = None):
        missing = [f for f in REQUIRED_FIELDS if f not in arrays]
        if missing:
            raise KeyError(f"label arrays lack required fields {missing}; have {sorted(arrays)}")
        n = len(arrays["label_kind"]) if num_frames is None else int(num_frames)
        self._arrays = {}
        for field, (shape, dtype, fill) in LABEL_FIELDS.items():
            if field in arrays:
                a = np.asarray(arrays[field])
                if a.shape != (n, *shape):
                    raise ValueError(f"label field {field!r}: expected shape {(n, *shape)}, found {a.shape}")
                self._arrays[field] = a.astype(dtype, copy=False)
            else:
                self._arrays[field] = np.full((n, *shape), fill, dtype=dtype)
        kind = self._arrays["label_kind"]
        if kind.size and (kind.min() < 0 or kind.max() >= NUM_LABEL_KINDS):
            raise ValueError(
                f"label_kind values must lie in [0, {NUM_LABEL_KINDS}), found [{kind.min()}, {kind.max()}]"
            )
        self._n = n

    def __len__(self) -> int:
        return self._n

    def get(self, index: int) -> dict[str, np.ndarray]:
        return {k: v[index] for k, v in self._arrays.items()}

    def column(self, field: str) -> np.ndarray:
        return self._arrays[field]


class NoLabels:
    """Every frame unlabeled (kind 0): for datasets without a sidecar, e.g. a user's dataset at z_M / B2."""

    def __init__(self, num_frames: int):
        self._n = int(num_frames)

    def __len__(self) -> int:
        return self._n

    def get(self, index: int) -> dict[str, np.ndarray]:
        return {k: np.full(shape, fill, dtype=dtype) for k, (shape, dtype, fill) in LABEL_FIELDS.items()}


def load_labels(root: str | os.PathLike, num_frames: int) -> LabelSource:
    """Open the label sidecar of the dataset at `root` (`root/amc_labels/`, or `root` itself if it is that folder).

    Uses the labels package's reader (`amc_jax.labels.sidecar.load_sidecar`: `labels.npz` + `meta.json`) for the
    sidecars it writes; otherwise reads a bare `labels.npz` or parquet files (one row per frame, an optional `index`
    column giving the global frame index, one column per field as fixed-size nested lists).
    """
    root = os.fspath(root)
    side = root if os.path.basename(os.path.normpath(root)) == "amc_labels" else os.path.join(root, "amc_labels")
    if not os.path.isdir(side):
        raise FileNotFoundError(
            f"no FK label sidecar at {side}; write one with `python -m amc_jax.labels --dataset {root}`"
        )
    arrays = _read_with_labels_package(side)
    if arrays is None:
        arrays = _read_files(side)
    labels = ArrayLabels(arrays)
    if len(labels) != num_frames:
        raise ValueError(f"label sidecar {side} has {len(labels)} frames, the dataset has {num_frames}")
    return labels


def _read_with_labels_package(side: str):
    """The labels package's own reader (`amc_jax.labels.sidecar.load_sidecar`), for sidecars it wrote (meta.json)."""
    if not os.path.exists(os.path.join(side, "meta.json")):
        return None
    out = dict(load_sidecar(side))
    if "index" in out and not np.array_equal(np.asarray(out["index"]), np.arange(len(out["index"]))):
        raise ValueError(f"label sidecar {side}: rows are not in global frame-index order")
    return _canonical({k: np.asarray(v) for k, v in out.items()})


def _canonical(arrays: dict) -> dict[str, np.ndarray]:
    """Rename aliased fields and keep only LABEL_FIELDS; an explicit canonical name wins over an alias."""
    out = {}
    for k, v in arrays.items():
        name = ALIASES.get(k, k)
        if name in LABEL_FIELDS and (name == k or name not in arrays):
            out[name] = v
    return out


def _read_files(side: str) -> dict[str, np.ndarray]:
    npz = os.path.join(side, "labels.npz")
    if os.path.exists(npz):
        with np.load(npz) as z:
            return _canonical({k: z[k] for k in z.files})
    files = sorted(glob.glob(os.path.join(side, "**", "*.parquet"), recursive=True))
    if not files:
        raise FileNotFoundError(f"label sidecar {side} holds neither labels.npz nor parquet files")
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.concat_tables([pq.read_table(f) for f in files])
    if "index" in table.column_names:
        order = np.argsort(np.asarray(table.column("index")))
        table = table.take(pa.array(order))
    out = {}
    for name in table.column_names:
        field = ALIASES.get(name, name)
        if field not in LABEL_FIELDS or (field != name and field in table.column_names):
            continue
        shape, dtype, _ = LABEL_FIELDS[field]
        col = table.column(name).to_pylist()
        out[field] = np.asarray(col, dtype=dtype).reshape(len(col), *shape)
    return out

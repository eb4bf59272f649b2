"""Label sidecar of a LeRobot dataset: per-frame labels of the horizon starting at each frame, `DIR/amc_labels/`.

Files: `labels.npz` (one row per global frame index, in index order) and `meta.json` (format version, label
config, robot spec and model sha256, dataset facts, per-arm counts). Fields, arm axis always 2 = [right, left]
(an arm the robot lacks is unlabeled: kind 0, weights 0, atoms -1, horizon 0):

  label_kind          i32 (N, 2)       0 none, 1 single, 2 dual, 3 drop (Top-5 mixture), 4 hold
  label_weights       f32 (N, 2, 13)   target weights over the atoms
  label_atoms         i32 (N, 2, 2)    single [k, -1], dual [k1, k2], hold [12, -1], else [-1, -1]
  displacement        f32 (N, 2, 6)    TCP [dp (m), rotvec (rad)] over the horizon, base frame
  label_horizon       i32 (N, 2)       valid steps of the horizon (< H near the episode end; padded by the last frame)
  label_probs         f32 (N, 2, 13)   the gate's evidence probabilities p
  label_active_blocks i32 (N, 2)       active blocks out of n_blocks
  index, episode_index, frame_index   i64 (N,)

This is the layout `amc_jax.data.labels.load_labels` reads (it calls `load_sidecar` when present).
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path

import numpy as np

from amc_jax.atoms import ARMS
from amc_jax.atoms import NUM_ATOMS

__all__ = ["SIDECAR_VERSION", "SIDECAR_FIELDS", "load_sidecar", "load_sidecar_meta", "write_sidecar", "empty_fields"]

SIDECAR_VERSION = 1
LABELS_FILE = "labels.npz"
META_FILE = "meta.json"

# field -> (per-frame shape, dtype, fill for an absent arm / unlabeled frame)
SIDECAR_FIELDS: dict[str, tuple[tuple[int, ...], type, float]] = {
    "label_kind": ((2,), np.int32, 0),
    "label_weights": ((2, NUM_ATOMS), np.float32, 0.0),
    "label_atoms": ((2, 2), np.int32, -1),
    "displacement": ((2, 6), np.float32, 0.0),
    "label_horizon": ((2,), np.int32, 0),
    "label_probs": ((2, NUM_ATOMS), np.float32, 0.0),
    "label_active_blocks": ((2,), np.int32, 0),
}
INDEX_FIELDS = ("index", "episode_index", "frame_index")
# labels.npz is a plain npz (np.load reads it) written with zlib's fastest level, not np.savez_compressed's default
# 6: on label data 1.8x faster for ~12% more bytes (a 300k-frame sidecar: 1.54 -> 0.84 s, 18.6 -> 20.8 MB); the
# displacement floats (full-entropy mantissas: 0.69 of their bytes at level 6, 40% of its time) are stored as they
# are, which brings the write to 0.5 s. The arrays read back are the same either way.
NPZ_LEVEL = 1
NPZ_STORED = frozenset({"displacement"})


def empty_fields(n: int) -> dict[str, np.ndarray]:
    return {k: np.full((n, *shape), fill, dtype=dtype) for k, (shape, dtype, fill) in SIDECAR_FIELDS.items()}


def _side_dir(path: str | os.PathLike) -> Path:
    p = Path(path)
    return p if p.name == "amc_labels" or (p / META_FILE).exists() else p / "amc_labels"


def write_sidecar(out_dir: str | os.PathLike, arrays: dict[str, np.ndarray], meta: dict) -> Path:
    """Write labels.npz + meta.json atomically (temp files renamed into place)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = len(arrays["label_kind"])
    for k, (shape, dtype, _) in SIDECAR_FIELDS.items():
        a = arrays[k]
        if a.shape != (n, *shape):
            raise ValueError(f"sidecar field {k!r}: expected shape {(n, *shape)}, got {a.shape}")
        arrays[k] = a.astype(dtype, copy=False)
    tmp = out / (LABELS_FILE + ".tmp.npz")
    _write_npz(tmp, arrays)
    os.replace(tmp, out / LABELS_FILE)
    meta = {"version": SIDECAR_VERSION, "arms": list(ARMS), "num_frames": n, **meta}
    tmp_meta = out / (META_FILE + ".tmp")
    tmp_meta.write_text(json.dumps(meta, indent=2, sort_keys=False))
    os.replace(tmp_meta, out / META_FILE)
    return out


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """`np.savez_compressed(path, **arrays)` at deflate level NPZ_LEVEL, the NPZ_STORED fields uncompressed."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=NPZ_LEVEL, allowZip64=True) as zf:
        for k, a in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asanyarray(a), allow_pickle=False)
            kind = zipfile.ZIP_STORED if k in NPZ_STORED else zipfile.ZIP_DEFLATED
            zf.writestr(k + ".npy", buf.getbuffer(), compress_type=kind, compresslevel=NPZ_LEVEL)


def load_sidecar_meta(path: str | os.PathLike) -> dict:
    side = _side_dir(path)
    f = side / META_FILE
    if not f.exists():
        raise FileNotFoundError(f"no label sidecar meta at {f}; write one with `python -m amc_jax.labels`")
    meta = json.loads(f.read_text())
    if meta.get("version") != SIDECAR_VERSION:
        raise ValueError(f"{f}: sidecar version {meta.get('version')!r}, this code reads version {SIDECAR_VERSION}")
    return meta


def load_sidecar(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """All sidecar arrays {field: (N, ...)} from `DIR/amc_labels` (or the folder itself)."""
    side = _side_dir(path)
    load_sidecar_meta(side)
    f = side / LABELS_FILE
    if not f.exists():
        raise FileNotFoundError(f"label sidecar {side} has meta.json but no {LABELS_FILE}")
    with np.load(f) as z:
        out = {k: z[k] for k in z.files}
    missing = [k for k in (*SIDECAR_FIELDS, *INDEX_FIELDS) if k not in out]
    if missing:
        raise ValueError(f"{f} lacks fields {missing}")
    return out

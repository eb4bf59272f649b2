"""The z_M teacher d_T: the frozen z_T direction on each row's atomic prompt, precomputed at the z_T -> z_M boundary.

Paper Sec. "Full-Observation Motion Latent": z_M is pulled toward the grounded, vision-free z_T direction d_T of the
same state. The authors precompute it from the frozen z_T checkpoint on the row's *atomic* prompt (built from the
row's FK label); computing it with the training parameters on the row's native text instead lets the teacher drift
with the student (nothing trains the vision-free path during z_M) and asks it about prompts it never saw in z_T.

`compute_teacher` runs the z_T parameters once over every training frame with an atomic arm label: the vision-free
pipeline of z_T (`teacher_data_config`: prompt from the label, no images, no augmentation), one jitted
`coordinates(encode(vision=False)).d` per batch of `BATCH_SIZE` rows (one compile: the last batch is padded), each
batch dispatched before the previous one's result is fetched. The result is a per-frame table (the sidecar
`zt_teacher.npz` in the z_M workdir, written atomically once and read back on resume), and `attach` adds each batch's
rows to it by `frame_index`:

    teacher_d      (B, 2, Z)  float32   d_T per arm (unit), zeros where invalid
    teacher_valid  (B, 2)     bool      the arm's FK label kind is atomic (single, dual, hold)

`training.losses.zm_loss` uses them when present (also at final stabilization), so the teacher of a batch is the
same at the first and the last z_M step by construction.

Axis legend: N dataset frames, B batch, Z latent width, arm axis 2 = [right, left].
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from amc_jax.data import make_dataset
from amc_jax.data.loader import DataConfig
from amc_jax.training.model_view import Policy
from amc_jax.typing import Params

__all__ = ["FILENAME", "TeacherTable", "attach", "compute_teacher", "stale_reasons", "teacher_data_config"]

FILENAME = "zt_teacher.npz"
BATCH_SIZE = 256  # rows per jitted call (issue 28: 32 made 400 calls of 12,803 rows on the GPU, 45 s)


class TeacherTable:
    """d_T (N, 2, Z) and its validity (N, 2) for every dataset frame, plus where it came from (`meta`)."""

    # shapes are checked by hand: a wrong table gets a message about tables, not a type-checker trace
    def __init__(self, d: np.ndarray, valid: np.ndarray, meta: dict | None = None):
        d, valid = np.asarray(d, np.float32), np.asarray(valid, bool)
        if d.ndim != 3 or valid.shape != d.shape[:2]:
            raise ValueError(f"teacher table: d {d.shape} must be (N, arms, Z) and valid {valid.shape} (N, arms)")
        self.d, self.valid, self.meta = d, valid, dict(meta or {})

    @property
    def num_frames(self) -> int:
        return self.d.shape[0]

    def save(self, path: str | Path) -> None:
        """Atomic write (a temporary file in the same directory, then rename): a killed run leaves no half table."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, d=self.d, valid=self.valid, meta=np.asarray(json.dumps(self.meta)))
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise

    @classmethod
    def load(cls, path: str | Path) -> TeacherTable:
        with np.load(path, allow_pickle=False) as z:
            missing = {"d", "valid", "meta"} - set(z.files)
            if missing:
                raise ValueError(f"{path}: not a z_M teacher table (missing {sorted(missing)})")
            return cls(z["d"], z["valid"], json.loads(str(z["meta"])))


def teacher_data_config(data: DataConfig, atomic_kinds: tuple[int, ...]) -> DataConfig:
    """z_T's view of the rows: the atomic prompt from the FK label, vision withheld, no augmentation or dropout,
    only rows where some arm carries an atomic label."""
    return data.replace(
        prompt_source="label", row_label_kinds=tuple(atomic_kinds), vision=False, augment=False, prompt_dropout=0.0,
        fake=False, num_workers=0,
    )  # fmt: skip


def _direction_fn(policy: Policy) -> Callable:
    @jax.jit
    def fn(params, batch):
        return policy.coordinates(params, policy.encode(params, batch, vision=False)).d

    return fn


def _pad(batch: dict, n: int) -> dict:
    """Pad a short last batch to n rows (repeating row 0) so that one compiled shape serves every batch."""
    b = len(batch["frame_index"])
    if b == n:
        return batch
    return jax.tree.map(lambda x: np.concatenate([x, np.repeat(x[:1], n - b, axis=0)]), batch)


def _one_ahead(batches, call: Callable):
    """(call(batch), batch) per batch, the next call dispatched before the previous result is handed on (jax runs it
    asynchronously), so the host builds and pads batch i + 1 while the device computes batch i."""
    prev = None
    for batch in batches:
        cur = (call(batch), batch)
        if prev is not None:
            yield prev
        prev = cur
    if prev is not None:
        yield prev


def compute_teacher(
    policy: Policy,
    params: Params,
    data: DataConfig,
    *,
    num_frames: int,
    atomic_kinds: tuple[int, ...],
    batch_size: int = BATCH_SIZE,
    meta: dict | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> TeacherTable:
    """The frozen z_T directions of every training frame with an atomic arm label (vision-free, atomic prompt).

    `params` must be the z_T parameters (the z_M state before its first update). Every host computes the whole
    table (one pass over the labelled training rows, deterministic), so no cross-host gather is needed.
    """
    tcfg = teacher_data_config(data, atomic_kinds)
    ds = make_dataset(tcfg, split="train", train=False, num_epochs=1, drop_remainder=False, global_batch=batch_size,
                      shard_index=0, shard_count=1)  # fmt: skip
    fn = _direction_fn(policy)
    d_table, valid_table = None, np.zeros((num_frames, 2), bool)
    kinds = np.asarray(atomic_kinds)
    done = 0
    for out, batch in _one_ahead(ds, lambda x: fn(params, _pad(x, batch_size))):
        b = len(batch["frame_index"])
        d = np.asarray(jax.device_get(out), np.float32)[:b]
        if d_table is None:
            d_table = np.zeros((num_frames,) + d.shape[1:], np.float32)
        frames = np.asarray(batch["frame_index"], np.int64)
        if frames.max(initial=-1) >= num_frames:
            raise ValueError(f"frame index {frames.max()} outside the dataset's {num_frames} frames")
        d_table[frames] = d
        valid_table[frames] = np.isin(np.asarray(batch["label_kind"]), kinds)
        done += b
        if progress is not None:
            progress(done, b)
    if d_table is None:
        raise ValueError(
            "the z_M teacher needs training rows with an atomic FK label (single, dual or hold); the dataset has "
            "none (write labels with `python -m amc_jax.labels`, or set loss.teacher=online)"
        )
    return TeacherTable(d_table, valid_table, {**(meta or {}), "rows": done, "prompt_source": "label"})


def stale_reasons(table: TeacherTable, fingerprint: dict | None, source: dict | None = None) -> list[str] | None:
    """Why `table` must not be used by this run: [] to use it, None when it records no dataset fingerprint (made
    before fingerprints: the caller accepts it with a warning).

    `fingerprint`: the dataset's now (`amc_jax.lerobot.fingerprint`); `source`: {"init_from", "init_from_step"} of
    the z_T checkpoint it would be computed from now (None on resume: a resumed run keeps the table of its start)."""
    from amc_jax.lerobot import fingerprint as fp_lib

    recorded = table.meta.get(fp_lib.FINGERPRINT_KEY)
    if recorded is None:
        return None
    out = fp_lib.differences(recorded, fingerprint)
    for key in source or {}:
        if key in table.meta and table.meta[key] != source[key]:
            out.append(f"{key} {table.meta[key]} -> {source[key]}")
    return out


def attach(table: TeacherTable) -> Callable[[dict], dict]:
    """A batch map adding `teacher_d` / `teacher_valid` by `frame_index` (grain `IterDataset.map`, host side)."""

    def fn(batch: dict) -> dict:
        frames = np.asarray(batch["frame_index"], np.int64)
        if frames.max(initial=-1) >= table.num_frames:
            raise ValueError(
                f"frame index {frames.max()} outside the teacher table's {table.num_frames} frames: the table was "
                "computed on another dataset (delete it from the workdir only if the z_T checkpoint is unchanged)"
            )
        return {**batch, "teacher_d": table.d[frames], "teacher_valid": table.valid[frames]}

    return fn

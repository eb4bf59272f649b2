"""The training-batch layout (WORKSPACE.md "Training batch", binding) as data: per-example shapes and dtypes.

Keys beyond WORKSPACE's list are additive: `action_is_pad` (steps padded past the episode end), `slow_valid` (slow
window slots before the episode start), `label_atoms` (chosen atom indices per arm, -1 = none) and `frame_index`
(the anchor's global frame index, for debugging and evaluation), and with future_samples = F > 0 `wrench_future` /
`future_valid` (the F samples after the anchor, B1's targets; chunks.future_window). With vision off (z_T),
`image` and `image_mask` are empty dicts: the model drops image tokens and needs no pixels.

`check_example` / `check_batch` raise a `BatchSpecError` naming the key, the expected and the found shape / dtype.

Axis legend: B batch, S token sequence, H action horizon, A action width (32), M atoms (13), W window samples,
C force-state channels; arm axis 2 = [right, left].
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from amc_jax.atoms import NUM_ATOMS
from amc_jax.conventions import ACTION_DIM
from amc_jax.conventions import CAMERA_SLOTS
from amc_jax.conventions import FAST_SAMPLES
from amc_jax.conventions import SLOW_SAMPLES

__all__ = ["BatchSpecError", "batch_spec", "check_batch", "check_example"]


class BatchSpecError(ValueError):
    """A sample or batch does not match the training-batch layout."""


def batch_spec(
    *,
    image_size: tuple[int, int] = (224, 224),
    vision: bool = True,
    max_token_len: int = 200,
    action_horizon: int = 50,
    action_dim: int = ACTION_DIM,
    wrench_channels: int = 22,
    slow_samples: int = SLOW_SAMPLES,
    fast_samples: int = FAST_SAMPLES,
    cameras: tuple[str, ...] = CAMERA_SLOTS,
    future_samples: int = 0,
) -> dict:
    """{key: (shape, dtype)} for one example; `image` / `image_mask` map to {slot: (shape, dtype)} dicts."""
    h, w = image_size
    H, A = action_horizon, action_dim
    u8, b, i32, f32 = np.dtype(np.uint8), np.dtype(bool), np.dtype(np.int32), np.dtype(np.float32)
    out = {
        "image": {s: ((h, w, 3), u8) for s in cameras} if vision else {},
        "image_mask": {s: ((), b) for s in cameras} if vision else {},
        "state": ((A,), f32),
        "tokenized_prompt": ((max_token_len,), i32),
        "tokenized_prompt_mask": ((max_token_len,), b),
        "actions": ((H, A), f32),
        "action_is_pad": ((H,), b),
        "label_kind": ((2,), i32),
        "label_weights": ((2, NUM_ATOMS), f32),
        "label_atoms": ((2, 2), i32),
        "dct_target": ((H, A), f32),
        "flow_mask": ((H, A), f32),
        "wrench_slow": ((2, slow_samples, wrench_channels), f32),
        "slow_valid": ((2, slow_samples), b),
        "wrench_fast": ((2, fast_samples, wrench_channels), f32),
        "fast_valid": ((2, fast_samples), b),
        "rtc_offset": ((), i32),
        "frame_index": ((), i32),
    }
    if future_samples:
        out["wrench_future"] = ((2, future_samples, wrench_channels), f32)
        out["future_valid"] = ((2, future_samples), b)
    return out


def _check(tree: Mapping, spec: Mapping, lead: tuple, where: str) -> None:
    missing = [k for k in spec if k not in tree]
    if missing:
        raise BatchSpecError(f"{where} lacks keys {missing}; it has {sorted(tree)}")
    extra = [k for k in tree if k not in spec]
    if extra:
        raise BatchSpecError(f"{where} has keys outside the batch layout: {extra}")
    for k, s in spec.items():
        name = f"{where}[{k!r}]"
        if isinstance(s, Mapping):
            if not isinstance(tree[k], Mapping):
                raise BatchSpecError(f"{name}: expected a dict over cameras, found {type(tree[k]).__name__}")
            _check(tree[k], s, lead, name)
            continue
        shape, dtype = s
        x = np.asarray(tree[k]) if not hasattr(tree[k], "shape") else tree[k]
        want = (*lead, *shape)
        if tuple(x.shape) != want:
            raise BatchSpecError(f"{name}: expected shape {want}, found {tuple(x.shape)}")
        if np.dtype(x.dtype) != dtype:
            raise BatchSpecError(f"{name}: expected dtype {dtype}, found {np.dtype(x.dtype)}")


def check_example(example: Mapping, spec: Mapping) -> None:
    """Raise BatchSpecError unless `example` has exactly the keys, shapes and dtypes of `spec` (no batch axis)."""
    _check(example, spec, (), "example")


def check_batch(batch: Mapping, spec: Mapping, batch_size: int) -> None:
    """As `check_example` with a leading batch axis of `batch_size`."""
    _check(batch, spec, (int(batch_size),), "batch")

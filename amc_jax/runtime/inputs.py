"""Host-side input assembly of inference, in numpy: raw observations -> the training-batch layout, raw force
windows -> the normalized force inputs.

One implementation for every caller: the in-process policy (`amc_jax.eval.policy.InferencePolicy.observation`) wraps
the batch in an `Observation`, the runtime session feeds it to any backend (JAX or the torch port), so a served
request and an in-process call see the same arrays.

Axis legend: B batch, A model action width (32), S state dims, W 120 Hz samples (Ws slow, Wf fast), C force channels
(6 or 6 + S), arm axis 2 = [right, left].
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from amc_jax.conventions import CAMERA_ALIASES
from amc_jax.conventions import CAMERA_SLOTS
from amc_jax.conventions import WRENCH_DIM
from amc_jax.conventions import fast_window_valid
from amc_jax.conventions import has_state_channels
from amc_jax.data.image import resize_with_pad
from amc_jax.data.norm import NormStats
from amc_jax.data.norm import normalize

__all__ = ["force_arrays", "observation_batch", "zero_force"]


def observation_batch(
    obs_dicts: Sequence[dict], prompts: Sequence[str], *, stats: NormStats, tokenizer, state_dim: int,
    action_dim: int, image_size: int, discrete_state: bool = True,
) -> tuple[dict, np.ndarray]:  # fmt: skip
    """The training-batch layout (numpy) of B raw observations and prompts, and the raw padded states (B, A).

    Pure numpy (no model). Images are keyed by the model's camera slots or their `CAMERA_ALIASES`; a slot without an
    image is a zero image with mask False, as the training pipeline masks a missing camera.
    """
    if len(obs_dicts) != len(prompts):
        raise ValueError(f"{len(obs_dicts)} observations for {len(prompts)} prompts")
    sd, a = state_dim, action_dim
    raw, images, masks, toks, tmasks = [], {s: [] for s in CAMERA_SLOTS}, {s: [] for s in CAMERA_SLOTS}, [], []
    for o, prompt in zip(obs_dicts, prompts):
        st = np.asarray(o["state"], np.float32).reshape(-1)
        if st.shape[0] < sd or not np.all(np.isfinite(st[:sd])):
            raise ValueError(f"observation state must be finite with >= {sd} entries, got {st.shape}")
        pad = np.zeros(a, np.float32)
        pad[:sd] = st[:sd]
        raw.append(pad)
        norm_state = np.asarray(normalize(pad, stats["state"]))
        got = {}
        for name, img in (o.get("images") or {}).items():
            if name not in CAMERA_ALIASES:
                raise KeyError(f"unknown camera {name!r}; known: {sorted(CAMERA_ALIASES)}")
            got[CAMERA_ALIASES[name]] = img
        for slot in CAMERA_SLOTS:
            if slot in got:
                img = np.asarray(got[slot])
                if img.ndim != 3 or img.shape[-1] != 3 or img.dtype != np.uint8:
                    raise ValueError(f"image {slot!r} must be uint8 (h, w, 3), got {img.dtype} {img.shape}")
                images[slot].append(resize_with_pad(img, (image_size, image_size)))
                masks[slot].append(True)
            else:
                images[slot].append(np.zeros((image_size, image_size, 3), np.uint8))
                masks[slot].append(False)
        t, m = tokenizer.tokenize(str(prompt), norm_state[:sd] if discrete_state else None)
        toks.append(np.asarray(t, np.int32))
        tmasks.append(np.asarray(m, bool))
    batch = {
        "image": {s: np.stack(v) for s, v in images.items()},
        "image_mask": {s: np.asarray(v, bool) for s, v in masks.items()},
        "state": np.asarray(normalize(np.stack(raw), stats["state"])),
        "tokenized_prompt": np.stack(toks),
        "tokenized_prompt_mask": np.stack(tmasks),
    }
    return batch, np.stack(raw)


def force_arrays(
    windows: Sequence[tuple[np.ndarray, ...]], stats: NormStats, *, normalize_wrench: bool, slow_samples: int,
    fast_samples: int, channels: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Normalized numpy (slow (B, 2, Ws, C), fast (B, 2, Wf, C), fast_valid (B, 2, Wf)) from raw
    `WrenchHistory.windows` tuples: wrench channels with the wrench stats, state channels with the state stats,
    invalid slots 0 (the training transform's layout)."""
    if any(len(w) != 4 for w in windows):
        raise ValueError("force windows must be (slow, slow_valid, fast, fast_valid) tuples (WrenchHistory.windows)")
    slow, slow_valid, fast, valid = (np.stack([w[k] for w in windows]) for k in range(4))
    for name, x, n in (("slow", slow, slow_samples), ("fast", fast, fast_samples)):
        if x.shape[1:] != (2, n, channels):
            raise ValueError(f"{name} window must be (B, 2, {n}, {channels}), got {x.shape}")

    def norm(x, v):
        if normalize_wrench:
            parts = [np.asarray(normalize(x[..., :WRENCH_DIM], stats["wrench"]))]
            if has_state_channels(x.shape[-1]):
                parts.append(np.asarray(normalize(x[..., WRENCH_DIM:], stats["state"])))
            x = np.concatenate(parts, axis=-1)
        return np.where(v[..., None], x, 0.0).astype(np.float32)

    return norm(slow, slow_valid), norm(fast, valid), np.asarray(valid)


def zero_force(
    batch: int, offset: int, *, slow_samples: int, fast_samples: int, channels: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The force input of an episode without wrench history: zero windows, the fast validity of RTC offset
    `offset` (`fast_window_valid`), as `amc_jax.nn.policy.ForceInputs.zeros` and the training data's missing
    wrench."""
    valid = fast_window_valid(offset, fast_samples)
    return (np.zeros((batch, 2, slow_samples, channels), np.float32),
            np.zeros((batch, 2, fast_samples, channels), np.float32),
            np.broadcast_to(valid, (batch, 2, fast_samples)).copy())  # fmt: skip

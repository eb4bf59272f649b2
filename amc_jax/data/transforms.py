"""Per-example transforms from a raw `LeRobotSource` sample to one example of the training batch (spec.py).

Order (`SampleTransform`, a grain RandomMap: `(sample, rng) -> example`):
  1. SelectRtcOffset  one RTC offset per example from rng (or a fixed one) -> wrench_fast, fast_valid, rtc_offset
  2. Normalize        quantile norm, no clip (norm.py): state, actions, and the force-state windows (wrench
                      channels with the wrench stats, state channels with the state stats; invalid slots stay 0)
  3. FlowTargets      dct_target = K-mode DCT-II low-pass over the horizon of the normalized actions, on the joints
                      of each labeled arm (label_kind in label_kinds), 0 elsewhere (paper eq. (zt), SPEC section 3
                      "L_FM^DCT"); flow_mask per mode: "labeled_arms" (z_T: labeled arms' joints only; grippers,
                      the unlabeled arm and padding masked out), "action_dims" (all real dims), "all" (all 32);
                      optionally also 0 on the executed RTC prefix h < rtc_offset (B2) and on padded steps
  4. Images           resize-with-pad to the model size; augment when training (image.py); missing cameras ->
                      zeros with mask False; vision off -> no images at all (image = image_mask = {})
  5. Tokenize         prompt + discretized normalized state (real dims) through the tokenizer; with prompt dropout
                      (RSS, training only) the task text is first replaced by NULL_PROMPT ("") with probability p
                      per example, drawn from the example's rng AFTER every other draw and only when p > 0, so the
                      examples without dropout (and every p = 0 pipeline) are bit-identical; the null prompt keeps
                      the discretized state, exactly what the guided sampler's null pass tokenizes at inference
  6. Finalize         exactly the batch-layout keys, dtypes cast, shapes checked (spec.BatchSpecError names the key)

The low-pass is linear and reproduces constants exactly, so it commutes with the per-dim affine normalization and
with the delta encoding: computing it after normalization equals normalizing the low-pass of the raw chunk.

Axis legend: H horizon, A action width (32), O RTC offsets, W window samples, C channels, arm axis 2 = [right, left].
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from collections.abc import Sequence
from typing import Protocol
from typing import runtime_checkable

import numpy as np

from amc_jax.conventions import ACTION_DIM
from amc_jax.conventions import ATOMIC_LABEL_KINDS
from amc_jax.conventions import CAMERA_SLOTS
from amc_jax.conventions import FAST_SAMPLES
from amc_jax.conventions import RTC_OFFSETS
from amc_jax.conventions import SLOW_SAMPLES
from amc_jax.conventions import STATE_DIM
from amc_jax.conventions import WRENCH_DIM
from amc_jax.conventions import StateLayout
from amc_jax.conventions import has_state_channels
from amc_jax.data import chunks
from amc_jax.data import image as image_lib
from amc_jax.data import spec as spec_lib
from amc_jax.data.norm import NormStats
from amc_jax.data.norm import normalize
from amc_jax.data.norm import unnormalize
from amc_jax.data.source import WRIST_SLOTS
from amc_jax.ops import dct_lowpass

__all__ = [
    "FLOW_MASK_MODES",
    "NULL_PROMPT",
    "output_actions",
    "FlowTargets",
    "Images",
    "Normalize",
    "SampleTransform",
    "SelectRtcOffset",
    "Tokenize",
    "Tokenizer",
    "require",
]

FLOW_MASK_MODES = ("labeled_arms", "action_dims", "all")
NULL_PROMPT = ""  # RSS's null prompt: no task text (the pi0.5 prompt still carries the discretized state)


@runtime_checkable  # checkable as an annotation by the test suite's runtime checks
class Tokenizer(Protocol):
    """What `Tokenize` needs: pi0.5 prompt tokens with the discretized state (amc_jax.tokenizer)."""

    def tokenize(self, prompt: str, state: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]: ...


def require(sample: dict, key: str, shape: tuple | None = None, where: str = "sample"):
    """sample[key], with a clear error if it is missing or (when shape is given) has another shape."""
    if key not in sample:
        raise KeyError(f"{where} lacks key {key!r}; it has {sorted(sample)}")
    x = sample[key]
    if shape is not None:
        got = tuple(np.shape(x))
        if got != tuple(shape):
            raise ValueError(f"{where}[{key!r}]: expected shape {tuple(shape)}, found {got}")
    return x


@dataclasses.dataclass(frozen=True)
class SelectRtcOffset:
    """Pick the fast window of one RTC offset. offset=None: uniform over `offsets` from rng."""

    offsets: tuple[int, ...] = RTC_OFFSETS
    offset: int | None = None
    fast_samples: int = FAST_SAMPLES
    channels: int = 22

    def __call__(self, sample: dict, rng: np.random.Generator | None) -> dict:  # rng unused for a fixed offset
        out = dict(sample)
        if self.offset is not None and self.offset not in self.offsets:
            raise ValueError(f"fixed RTC offset {self.offset} not among the source's offsets {self.offsets}")
        j = self.offsets.index(self.offset) if self.offset is not None else int(rng.integers(len(self.offsets)))
        if "wrench_fast_all" in out:
            fast = require(out, "wrench_fast_all")
            valid = require(out, "fast_valid_all")
            if fast.shape[0] != len(self.offsets):
                raise ValueError(
                    f"sample['wrench_fast_all']: expected {len(self.offsets)} offsets on axis 0, found {fast.shape}"
                )
            out["wrench_fast"], out["fast_valid"] = fast[j], valid[j]
            del out["wrench_fast_all"], out["fast_valid_all"]
        else:  # dataset without wrench: zero windows, nothing valid
            out["wrench_fast"] = np.zeros((2, self.fast_samples, self.channels), np.float32)
            out["fast_valid"] = np.zeros((2, self.fast_samples), bool)
        out["rtc_offset"] = np.int32(self.offsets[j])
        return out


@dataclasses.dataclass(frozen=True)
class Normalize:
    """Quantile normalization (no clip) of state, actions and force-state windows; padding dims untouched."""

    stats: NormStats
    state_dim: int = STATE_DIM
    normalize_wrench: bool = True
    slow_samples: int = SLOW_SAMPLES

    def __call__(self, sample: dict) -> dict:
        out = dict(sample)
        s = self.stats
        if s["state"].dim != self.state_dim or s["actions"].dim != self.state_dim:
            raise ValueError(
                f"norm stats widths state={s['state'].dim} actions={s['actions'].dim} do not match the "
                f"dataset's state dim {self.state_dim}"
            )
        out["state"] = normalize(require(out, "state"), s["state"])
        out["actions"] = normalize(require(out, "actions"), s["actions"])
        if "wrench_slow" not in out:
            return out
        for win, val in (
            ("wrench_slow", "slow_valid"),
            ("wrench_fast", "fast_valid"),
            ("wrench_future", "future_valid"),
        ):
            if win not in out:
                continue
            x, v = require(out, win), require(out, val)
            if self.normalize_wrench:
                w = normalize(x[..., :WRENCH_DIM], s["wrench"])
                parts = [w]
                if has_state_channels(x.shape[-1]):
                    parts.append(normalize(x[..., 6:], s["state"]))
                x = np.concatenate(parts, axis=-1)
            out[win] = np.where(v[..., None], x, 0.0).astype(np.float32)
        return out


@dataclasses.dataclass(frozen=True)
class FlowTargets:
    """dct_target and flow_mask from the normalized chunk and the labels (see module docstring)."""

    state_dim: int = STATE_DIM
    k: int = 3
    mode: str = "labeled_arms"
    label_kinds: tuple[int, ...] = ATOMIC_LABEL_KINDS
    layout: StateLayout | None = None  # the robot spec's layout; None: the width guess of StateLayout(state_dim)

    def __post_init__(self):
        if self.mode not in FLOW_MASK_MODES:
            raise ValueError(f"flow_mask mode must be one of {FLOW_MASK_MODES}, got {self.mode!r}")

    def __call__(self, sample: dict) -> dict:
        out = dict(sample)
        actions = require(out, "actions")
        kind = require(out, "label_kind", (2,))
        layout = self.layout if self.layout is not None else StateLayout.from_dims(self.state_dim)
        target = np.zeros_like(actions, dtype=np.float32)
        mask = np.zeros_like(actions, dtype=np.float32)
        for arm in (0, 1):
            if int(kind[arm]) not in self.label_kinds or not layout.has_arm(arm):  # an absent arm has no channels
                continue
            dims = layout.joint_dims(arm)
            target[:, dims] = dct_lowpass(actions[:, dims].astype(np.float32), self.k, axis=0)
            mask[:, dims] = 1.0
        if self.mode == "action_dims":
            mask[:] = 0.0
            mask[:, : self.state_dim] = 1.0
        elif self.mode == "all":
            mask[:] = 1.0
        out["dct_target"], out["flow_mask"] = target, mask
        return out


@dataclasses.dataclass(frozen=True)
class Images:
    """Resize (with pad) to image_size, augment when `augment`, zeros for missing cameras; vision=False: no images."""

    image_size: tuple[int, int] = (224, 224)
    vision: bool = True
    augment: bool = False
    wrist_slots: tuple[str, ...] = WRIST_SLOTS

    def __call__(self, sample: dict, rng: np.random.Generator) -> dict:
        out = dict(sample)
        images = out.pop("image", {}) or {}
        masks = out.pop("image_mask", {}) or {}
        if not self.vision:
            out["image"], out["image_mask"] = {}, {}
            return out
        h, w = self.image_size
        new_images, new_masks = {}, {}
        for slot in CAMERA_SLOTS:
            present = bool(masks.get(slot, False)) and slot in images
            if present:
                img = np.asarray(images[slot])
                if img.ndim != 3 or img.shape[-1] != 3:
                    raise ValueError(f"image[{slot!r}]: expected shape (h, w, 3), found {img.shape}")
                img = image_lib.resize_with_pad(img.astype(np.uint8), (h, w))
                if self.augment:
                    img = image_lib.augment_image(img, rng, geometric=slot not in self.wrist_slots)
            else:
                img = np.zeros((h, w, 3), np.uint8)
            new_images[slot], new_masks[slot] = img, np.bool_(present)
        out["image"], out["image_mask"] = new_images, new_masks
        return out


class Tokenize:
    """tokenized_prompt / _mask from the prompt and the normalized state's real dims (pi0.5 discrete state).

    Takes a tokenizer or a zero-argument factory; a factory is called lazily in each worker process (SentencePiece
    processors need not survive pickling into grain workers).
    """

    def __init__(self, tokenizer: Tokenizer | Callable[[], Tokenizer], *, max_len: int, state_dim: int = 16,
                 discrete_state: bool = True):  # fmt: skip
        self._tok = tokenizer if hasattr(tokenizer, "tokenize") else None
        self._factory = None if self._tok is not None else tokenizer
        if self._tok is None and not callable(tokenizer):
            raise TypeError(f"Tokenize needs a tokenizer with .tokenize or a factory, got {type(tokenizer).__name__}")
        self.max_len, self.state_dim, self.discrete_state = int(max_len), int(state_dim), bool(discrete_state)

    def __getstate__(self):
        d = dict(self.__dict__)
        if d["_factory"] is not None:
            d["_tok"] = None
        return d

    @property
    def tokenizer(self) -> Tokenizer:
        if self._tok is None:
            self._tok = self._factory()
        return self._tok

    def __call__(self, sample: dict) -> dict:
        out = dict(sample)
        prompt = require(out, "prompt")
        state = np.asarray(require(out, "state"))[: self.state_dim] if self.discrete_state else None
        tokens, mask = self.tokenizer.tokenize(str(prompt), state)
        tokens, mask = np.asarray(tokens), np.asarray(mask)
        if tokens.shape != (self.max_len,) or mask.shape != (self.max_len,):
            raise ValueError(
                f"tokenizer output: expected shape ({self.max_len},) for tokens and mask, found {tokens.shape} and "
                f"{mask.shape} (set the tokenizer's max_len to DataConfig.max_token_len)"
            )
        out["tokenized_prompt"], out["tokenized_prompt_mask"] = tokens.astype(np.int32), mask.astype(bool)
        return out


class SampleTransform:
    """The whole per-example chain as one grain RandomMap: raw source sample + rng -> batch-layout example."""

    def __init__(
        self,
        *,
        stats: NormStats,
        tokenizer,
        state_dim: int = STATE_DIM,
        image_size: tuple[int, int] = (224, 224),
        vision: bool = True,
        augment: bool = False,
        max_token_len: int = 200,
        action_horizon: int = 50,
        action_dim: int = ACTION_DIM,
        wrench_channels: int = 22,
        rtc_offsets: Sequence[int] = RTC_OFFSETS,
        rtc_offset: int | None = None,
        normalize_wrench: bool = True,
        flow_mask: str = "labeled_arms",
        dct_k: int = 3,
        dct_label_kinds: tuple[int, ...] = ATOMIC_LABEL_KINDS,
        slow_samples: int = SLOW_SAMPLES,
        fast_samples: int = FAST_SAMPLES,
        mask_rtc_prefix: bool = False,
        mask_padded_steps: bool = False,
        future_samples: int = 0,
        prompt_dropout: float = 0.0,
        layout: StateLayout | None = None,
    ):
        if not 0.0 <= prompt_dropout <= 1.0:
            raise ValueError(f"prompt_dropout must be in [0, 1], got {prompt_dropout}")
        self.prompt_dropout = float(prompt_dropout)
        self.mask_rtc_prefix, self.mask_padded_steps = bool(mask_rtc_prefix), bool(mask_padded_steps)
        self.select = SelectRtcOffset(tuple(rtc_offsets), rtc_offset, fast_samples, wrench_channels)
        self.normalize = Normalize(stats, state_dim, normalize_wrench, slow_samples)
        self.targets = FlowTargets(state_dim, dct_k, flow_mask, tuple(dct_label_kinds), layout)
        self.images = Images(tuple(image_size), vision, augment)
        self.tokenize = Tokenize(tokenizer, max_len=max_token_len, state_dim=state_dim)
        self.slow_samples, self.wrench_channels = slow_samples, wrench_channels
        self.future_samples = int(future_samples)
        self.spec = spec_lib.batch_spec(
            image_size=tuple(image_size), vision=vision, max_token_len=max_token_len, action_horizon=action_horizon,
            action_dim=action_dim, wrench_channels=wrench_channels, slow_samples=slow_samples,
            fast_samples=fast_samples, future_samples=future_samples,
        )  # fmt: skip

    def __call__(self, sample: dict, rng: np.random.Generator) -> dict:
        x = self.select(sample, rng)
        for win, val, n in (("wrench_slow", "slow_valid", self.slow_samples),
                            ("wrench_future", "future_valid", self.future_samples)):  # fmt: skip
            if n and win not in x:  # dataset without wrench: zero windows, nothing valid
                x[win] = np.zeros((2, n, self.wrench_channels), np.float32)
                x[val] = np.zeros((2, n), bool)
        x = self.normalize(x)
        x = self.targets(x)
        if self.mask_rtc_prefix:  # B2: the executed prefix h < i carries no loss (paper Sec. force, RTC)
            x["flow_mask"][: int(x["rtc_offset"])] = 0.0
        if self.mask_padded_steps:
            x["flow_mask"][np.asarray(x["action_is_pad"], bool)] = 0.0
        x = self.images(x, rng)
        if self.prompt_dropout > 0 and rng.random() < self.prompt_dropout:  # last draw: see the module docstring
            x["prompt"] = NULL_PROMPT
        x = self.tokenize(x)
        return finalize(x, self.spec)


def finalize(sample: dict, spec: dict) -> dict:
    """Keep exactly the batch-layout keys, cast to the layout's dtypes, and check every shape."""
    out = {}
    for k, s in spec.items():
        if isinstance(s, dict):
            sub = require(sample, k)
            out[k] = {c: np.asarray(require(sub, c, where=f"sample[{k!r}]"), dtype=dt) for c, (_, dt) in s.items()}
        else:
            out[k] = np.asarray(require(sample, k), dtype=s[1])
    spec_lib.check_example(out, spec)
    return out


def output_actions(
    actions: np.ndarray,
    state: np.ndarray,
    stats: NormStats,
    action_mode: str,
    state_dim: int = STATE_DIM,
    layout: StateLayout | None = None,
) -> np.ndarray:
    """Model-space actions (..., H, A) -> absolute joint targets in the state layout (the inverse of the pipeline).

    Unnormalizes with the action stats, then (delta mode) adds the raw anchor state (..., >= state_dim) back on the
    arm joints (the columns `layout` names; None: the width guess). Padding dims pass through unchanged.
    """
    chunks.check_action_mode(action_mode)
    out = np.asarray(unnormalize(np.asarray(actions, np.float32), stats["actions"]))
    if action_mode == "delta":
        layout = layout if layout is not None else StateLayout.from_dims(state_dim)
        out = chunks.to_absolute(out, np.asarray(state, np.float32)[..., :state_dim], layout.delta_mask())
    return out

"""Per-frame windows cut from episode columns: the action chunk and the 120 Hz force-state windows.

All functions are pure numpy over whole-dataset columns, indexed by global frame index, with the episode's
[start, stop) bounds given explicitly so nothing ever reads across an episode boundary.

State / action layout (SPEC section 1): [q_L(J), g_L, q_R(J), g_R] (J = 7 for the built-in robot), padded to 32.
`amc_jax.conventions.StateLayout` knows where each arm's joints and gripper sit (callers pass its `delta_mask`);
labels and wrench use the arm order [right, left] (index 0 = right).

Action chunk (SPEC section 1, "actions"): for anchor frame f, steps h = 0..H-1 take action[f + h]; steps past the
episode end repeat the episode's last action and are flagged in `action_is_pad`. In delta mode the arm-joint dims
become action - state[f] (the anchor's state, constant over the chunk); grippers stay absolute.

Force-state windows (paper Sec. "Force-Responsive Latent Modulation"; SPEC section 1, "wrench"). Frame j carries four
120 Hz wrench samples wrench[j, k], k = 0..3 (k = 3 newest); sample s of an episode is (j, k) with s = 4 (j - start)
+ k. Each force-state sample is [wrench of that arm (6), robot state of frame j (16)]: the state is held constant
over a frame's four samples. Windows are end-aligned (slot W-1 holds the newest sample), as the force encoder's lag
positions are:
  slow (W = 120): the newest 120 samples up to and including anchor frame f, i.e. frames f-29 .. f.
                  A slot is valid iff its frame >= episode start (earlier slots: zeros, invalid).
  fast (W = 40) at RTC offset i (action steps executed since the anchor, i in {0, 10, 20, 30, 40}): the newest
                  40 samples up to and including frame f + i, i.e. frames f+i-9 .. f+i. A slot is valid iff its
                  frame is post-anchor (> f) and inside the episode (< stop). Hence the valid slots are the last
                  min(4 i, 40) of the window (i = 0: none; i >= 10: all), minus any past the episode end. Samples
                  at or before the anchor are never valid in the fast window: the slow window already summarizes
                  them, so they must not be counted twice.
  future (W = F, optional, B1 targets): the F samples right after the anchor, frames f+1 .. f+F/4, start-aligned
                  (slot j = future step j + 1); valid iff the frame is inside the episode (< stop).

Axis legend: N frames in the dataset, H action horizon, A action width, W window samples, C channels (6 + state dim),
arm axis 2 = [right, left].
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool
from jaxtyping import Float

from amc_jax.conventions import FAST_SAMPLES
from amc_jax.conventions import FUTURE_SAMPLES
from amc_jax.conventions import SAMPLES_PER_FRAME
from amc_jax.conventions import SLOW_SAMPLES
from amc_jax.conventions import WRENCH_DIM

__all__ = [
    "ACTION_MODES",
    "action_chunks",
    "check_action_mode",
    "fast_window",
    "future_window",
    "slow_window",
    "to_absolute",
]

ACTION_MODES = ("absolute", "delta")


def check_action_mode(mode: str) -> None:
    if mode not in ACTION_MODES:
        raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {mode!r}")


def action_chunks(
    actions: Float[np.ndarray, "N A"],
    states: Float[np.ndarray, "N S"],
    frames: np.ndarray,
    start: int,
    stop: int,
    horizon: int,
    delta_mask: np.ndarray | None = None,
) -> tuple[Float[np.ndarray, "F H A"], Bool[np.ndarray, "F H"]]:
    """Action chunks for anchor frames `frames` (all inside episode [start, stop)), with the padding flag.

    delta_mask (over the first len(delta_mask) action dims): those dims become action - state[anchor].
    """
    frames = np.asarray(frames, dtype=np.int64)
    if frames.size and (frames.min() < start or frames.max() >= stop):
        raise IndexError(f"anchor frames must lie in the episode [{start}, {stop})")
    idx = frames[:, None] + np.arange(horizon)[None, :]
    is_pad = idx >= stop
    idx = np.minimum(idx, stop - 1)
    chunk = np.array(actions[idx], dtype=np.float32)
    if delta_mask is not None:
        d = len(delta_mask)
        if states.shape[1] < d:
            raise ValueError(f"delta mask of width {d} wider than the state ({states.shape[1]})")
        ref = np.where(delta_mask, states[frames, :d], 0.0).astype(np.float32)
        chunk[..., :d] -= ref[:, None, :]
    return chunk, is_pad


def to_absolute(
    chunk: Float[np.ndarray, "... H A"], state: Float[np.ndarray, "... S"], delta_mask: np.ndarray
) -> Float[np.ndarray, "... H A"]:
    """Inverse of the delta encoding: add the anchor state back on the delta-masked dims."""
    d = len(delta_mask)
    out = np.array(chunk, dtype=np.float32)
    out[..., :d] += np.where(delta_mask, np.asarray(state)[..., :d], 0.0)[..., None, :].astype(np.float32)
    return out


def _force_state(
    wrench: Float[np.ndarray, "N 4 2 6"], states: Float[np.ndarray, "N S"], frame_ids: np.ndarray, with_state: bool
) -> Float[np.ndarray, "2 W C"]:
    """Force-state samples for the frames `frame_ids` (each repeated over its 4 samples), arm-major (2, 4 F, C)."""
    w = np.asarray(wrench[frame_ids], dtype=np.float32)  # (F, 4, 2, 6)
    f, k = w.shape[:2]
    w = w.transpose(2, 0, 1, 3).reshape(2, f * k, WRENCH_DIM)  # (2, W, 6)
    if not with_state:
        return w
    s = np.asarray(states[frame_ids], dtype=np.float32)  # (F, S)
    s = np.repeat(s, k, axis=0)  # held constant within a frame
    return np.concatenate([w, np.broadcast_to(s, (2, *s.shape))], axis=-1)


def _window(wrench, states, first_frame: int, num_frames: int, valid_frame, with_state: bool):
    frame_ids = np.arange(first_frame, first_frame + num_frames)
    ok = valid_frame(frame_ids)
    safe = np.where(ok, frame_ids, 0)
    x = _force_state(wrench, states, safe, with_state)
    valid = np.repeat(ok, SAMPLES_PER_FRAME)  # (W,)
    x = np.where(valid[None, :, None], x, 0.0).astype(np.float32)
    return x, np.broadcast_to(valid, (2, valid.size)).copy()


def slow_window(
    wrench: Float[np.ndarray, "N 4 2 6"],
    states: Float[np.ndarray, "N S"],
    anchor: int,
    start: int,
    samples: int = SLOW_SAMPLES,
    with_state: bool = True,
) -> tuple[Float[np.ndarray, "2 W C"], Bool[np.ndarray, "2 W"]]:
    """The newest `samples` force-state samples up to the anchor frame; pre-episode slots zero and invalid."""
    if samples % SAMPLES_PER_FRAME:
        raise ValueError(f"window length must be a multiple of {SAMPLES_PER_FRAME}, got {samples}")
    n = samples // SAMPLES_PER_FRAME
    return _window(wrench, states, anchor - n + 1, n, lambda j: j >= start, with_state)


def fast_window(
    wrench: Float[np.ndarray, "N 4 2 6"],
    states: Float[np.ndarray, "N S"],
    anchor: int,
    stop: int,
    offset: int,
    samples: int = FAST_SAMPLES,
    with_state: bool = True,
) -> tuple[Float[np.ndarray, "2 W C"], Bool[np.ndarray, "2 W"]]:
    """The newest `samples` force-state samples up to frame anchor + offset; valid only post-anchor and in-episode."""
    if samples % SAMPLES_PER_FRAME:
        raise ValueError(f"window length must be a multiple of {SAMPLES_PER_FRAME}, got {samples}")
    if offset < 0:
        raise ValueError(f"RTC offset must be >= 0, got {offset}")
    n = samples // SAMPLES_PER_FRAME
    return _window(wrench, states, anchor + offset - n + 1, n, lambda j: (j > anchor) & (j < stop), with_state)


def future_window(
    wrench: Float[np.ndarray, "N 4 2 6"],
    states: Float[np.ndarray, "N S"],
    anchor: int,
    stop: int,
    samples: int = FUTURE_SAMPLES,
    with_state: bool = True,
) -> tuple[Float[np.ndarray, "2 W C"], Bool[np.ndarray, "2 W"]]:
    """The `samples` force-state samples after the anchor frame (slot j = future step j + 1); past the end invalid."""
    if samples % SAMPLES_PER_FRAME:
        raise ValueError(f"window length must be a multiple of {SAMPLES_PER_FRAME}, got {samples}")
    n = samples // SAMPLES_PER_FRAME
    return _window(wrench, states, anchor + 1, n, lambda j: j < stop, with_state)

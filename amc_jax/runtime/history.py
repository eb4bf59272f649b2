"""The wrench history of one episode: per-frame 120 Hz wrench samples and robot state, cut into the force windows.

Frame 0 is the observation after reset; frame j the observation after the j-th executed action. A frame holds the
`SAMPLES_PER_FRAME` (4) wrench samples (4, 2, 6) recorded during its 33 ms step, arm axis [right, left],
[fx fy fz tx ty tz] in the sensor frame, and the robot state (S,) at its end. The windows follow the training layout
exactly (`amc_jax.data.chunks`): slow = the 120 samples up to the anchor frame, fast at RTC offset i = the 40
samples up to frame anchor + i, valid only after the anchor.

Numpy only, and JAX-free on import: the serving client (`amc_jax.serve.client`) records and streams frames with it.

Axis legend: W 120 Hz samples (Ws slow, Wf fast), C channels (6 wrench, + S state), arm axis 2 = [right, left].
"""

from __future__ import annotations

import numpy as np

from amc_jax.conventions import FAST_SAMPLES
from amc_jax.conventions import SAMPLES_PER_FRAME
from amc_jax.conventions import SLOW_SAMPLES
from amc_jax.conventions import WRENCH_DIM
from amc_jax.data import chunks

__all__ = ["WrenchHistory"]


class WrenchHistory:
    """Per-frame wrench (4, 2, 6) and state (S,) since the episode start; cuts the model's force windows."""

    def __init__(self):
        self.wrench: list[np.ndarray] = []
        self.states: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self.wrench)

    def append(self, obs: dict) -> None:
        """One frame from an observation dict with 'wrench' (4, 2, 6) and 'state' (S,)."""
        w = np.asarray(obs.get("wrench"), np.float32) if "wrench" in obs else None
        if w is None or w.shape != (SAMPLES_PER_FRAME, 2, WRENCH_DIM):
            raise ValueError(
                f"observation 'wrench' must be ({SAMPLES_PER_FRAME}, 2, {WRENCH_DIM}), "
                f"got {None if w is None else w.shape}"
            )
        self.wrench.append(w)
        self.states.append(np.asarray(obs["state"], np.float32))

    def keep_newest(self, frames: int) -> None:
        """Drop all but the newest `frames` frames (a long episode's history, bounded by what a window can reach)."""
        if len(self) > frames:
            self.wrench, self.states = self.wrench[-frames:], self.states[-frames:]

    def windows(
        self, anchor: int, offset: int, slow: int = SLOW_SAMPLES, fast: int = FAST_SAMPLES, with_state: bool = True
    ):
        """Raw (slow (2, Ws, C), slow_valid (2, Ws), fast (2, Wf, C), fast_valid (2, Wf)) at `anchor` (an index into
        this history) and RTC offset `offset`."""
        n = len(self)
        if not 0 <= anchor < n or anchor + offset >= n:
            raise ValueError(
                f"windows(anchor={anchor}, offset={offset}) needs frames up to {anchor + offset}; have {n}"
            )
        w, s = np.stack(self.wrench), np.stack(self.states)
        ws, vs = chunks.slow_window(w, s, anchor, 0, slow, with_state)
        wf, vf = chunks.fast_window(w, s, anchor, n, offset, fast, with_state)
        return ws, vs, wf, vf

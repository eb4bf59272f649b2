"""The RTC cycle, written once: one 50-step horizon at a time over a model `Backend`.

RTC (paper Sec. "Force-Responsive Latent Modulation", Fig. overview (d)):

  chunk      a new horizon anchored at the newest frame of the wrench history: the VLM prefix is computed ONCE
             (`Backend.encode`), z_M read from it, z_exec(0) from z_M and the slow window (`Backend.condition`), and
             the whole chunk sampled at RTC offset 0 (`Backend.denoise`).
  update(i)  at i = 10, 20, 30, 40: z_exec(i) recomputed from the horizon's FIXED nominal z_M with the newest wrench
             (never from the previous z_exec: the correction does not accumulate); the suffix h >= i regenerated
             over the SAME prefix with the horizon's initial noise, the executed prefix h < i hard-clamped to the
             committed chunk (bit-identical).

What the wrench does at each step is the route's (`amc_jax.nn.routes.Route.condition`, inside the backend): AMC's
z_exec, ForceVLA's refreshed fusion, nothing for the plain backbone. Without force input (the route has none or it
is off) the windows are never cut; with force input and no history at all the zero history is used
(`inputs.zero_force`), as the in-process policy does without force windows.

Subclasses drive it: `amc_jax.eval.policy.RTCRunner` (the in-process closed loop: the caller's `WrenchHistory`,
anchors are its indices) and `amc_jax.serve.host.Session` (wire requests; its own history of 120 Hz frames, anchors
numbered from the episode start, `_history_index` maps them). The per-horizon values live in `_cycle` (a dict)
between calls.

Axis legend: H horizon (50), A model action width (32), S state dims, Z latent width, arm axis 2 = [right, left].
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any
from typing import Protocol
from typing import runtime_checkable

import numpy as np

from amc_jax.conventions import SAMPLES_PER_FRAME
from amc_jax.conventions import has_state_channels
from amc_jax.data import robot_layout
from amc_jax.data.norm import NormStats
from amc_jax.data.transforms import NULL_PROMPT
from amc_jax.data.transforms import output_actions
from amc_jax.runtime.history import WrenchHistory
from amc_jax.runtime.inputs import force_arrays
from amc_jax.runtime.inputs import observation_batch
from amc_jax.runtime.inputs import zero_force

__all__ = ["Backend", "Session", "SessionSpec", "check_update_offset"]


@runtime_checkable
class Backend(Protocol):
    """Model compute on numpy inputs (the training-batch layout); returns materialized results (timings are real)."""

    name: str
    route: str

    def encode(self, batch: dict, null_batch: dict | None, force: tuple | None) -> tuple[Any, Any]:
        """(prefix, z_M or None): ONE VLM pass (RSS: two, prompt and null prompt; ForceVLA: with the current
        wrench of `force`, the normalized (slow, fast, fast_valid) of offset 0)."""

    def condition(self, prefix, z_m, force: tuple | None, offset: int) -> tuple[Any, Any]:
        """(prefix, z) at RTC offset `offset`: the route's `condition` (AMC z_exec = S(z_M, z_F) from the fixed z_M,
        z_M when force is None; ForceVLA a refreshed fusion at offset > 0; the plain backbone (prefix, None))."""

    def denoise(self, prefix, z, noise: np.ndarray, rtc_prefix: np.ndarray, offset: int) -> np.ndarray:
        """Model-space chunk (1, H, A): Euler t = 1 -> 0, steps h < offset clamped to rtc_prefix."""


@dataclasses.dataclass(frozen=True)
class SessionSpec:
    """What the cycle needs to know about the model and its data conventions (`JaxBackend.session_spec`)."""

    state_dim: int
    model_action_dim: int
    horizon: int
    image_size: int
    rtc_offsets: tuple[int, ...]
    action_mode: str
    use_force: bool  # the wrench reaches the actions: the route has a force input and it is on
    normalize_wrench: bool
    slow_samples: int
    fast_samples: int
    channels: int
    guided: bool = False  # RSS: the null prompt's batch goes to the encode too
    discrete_state: bool = True

    @property
    def slow_frames(self) -> int:
        return self.slow_samples // SAMPLES_PER_FRAME


def check_update_offset(offsets: tuple[int, ...], current: int | None, offset: int) -> None:
    """The RTC update rule: `offset` is one of the offsets after 0 and larger than the horizon's `current` one
    (None: no horizon yet). Also the fast path's (`amc_jax.eval.fast.FastRTCRunner`)."""
    if current is None:
        raise RuntimeError("RTC update before start: request a chunk first (there is no horizon to update)")
    if offset not in offsets[1:]:
        raise ValueError(f"rtc_offset must be one of {list(offsets[1:])}, got {offset}")
    if offset <= current:
        raise ValueError(f"rtc_offset must increase within a horizon: {current} -> {offset}")


class Session:
    """One horizon at a time over `backend`: `chunk` (offset 0), then `rtc_update(i)` for i in the RTC offsets."""

    def __init__(self, spec: SessionSpec, backend: Backend, stats: NormStats, tokenizer, *, layout=None,
                 where: str = "the checkpoint"):  # fmt: skip
        """layout: the robot's `StateLayout` (None: from the norm stats' meta, which checkpoints carry)."""
        self.spec, self.backend, self.stats, self.tokenizer = spec, backend, stats, tokenizer
        if layout is None:
            layout = robot_layout.resolve_layout(spec.state_dim, stats=stats, where=where)
        self.layout = layout  # which state columns are delta-encoded joints (the output un-normalization)
        self._cycle: dict | None = None  # the current horizon's values, replaced by every chunk

    @property
    def offsets(self) -> tuple[int, ...]:
        return self.spec.rtc_offsets

    @property
    def committed(self) -> np.ndarray:
        """The current chunk in model space (1, H, A)."""
        return np.asarray(self._cycle["chunk"])

    def _history_index(self, anchor: int) -> int:
        """The index in the history of a cycle's anchor (here the same number; serving counts frames otherwise)."""
        return anchor

    # ------------------------------------------------------------------ inputs
    def inputs(self, obs: dict, prompt: str) -> tuple[dict, dict | None, np.ndarray]:
        """(batch, null-prompt batch or None, raw padded state (1, A)) of one raw observation {state, images}."""
        sp = self.spec
        kw = dict(stats=self.stats, tokenizer=self.tokenizer, state_dim=sp.state_dim, action_dim=sp.model_action_dim,
                  image_size=sp.image_size, discrete_state=sp.discrete_state)  # fmt: skip
        batch, raw = observation_batch([obs], [prompt], **kw)
        null_batch = observation_batch([obs], [NULL_PROMPT], **kw)[0] if sp.guided else None
        return batch, null_batch, raw

    def force(self, history: WrenchHistory | None, anchor: int | None, offset: int) -> tuple | None:
        """Normalized (slow, fast, fast_valid) of the horizon anchored at `anchor`, at RTC offset `offset`; None
        without force input; the zero history when there is no wrench (anchor None)."""
        sp = self.spec
        if not sp.use_force:
            return None
        if anchor is None:
            return zero_force(1, offset, slow_samples=sp.slow_samples, fast_samples=sp.fast_samples,
                              channels=sp.channels)  # fmt: skip
        win = history.windows(self._history_index(anchor), offset, sp.slow_samples, sp.fast_samples,
                              has_state_channels(sp.channels))  # fmt: skip
        return force_arrays([win], self.stats, normalize_wrench=sp.normalize_wrench, slow_samples=sp.slow_samples,
                            fast_samples=sp.fast_samples, channels=sp.channels)  # fmt: skip

    # ------------------------------------------------------------------ the cycle
    def chunk(self, obs: dict, prompt: str, noise, history: WrenchHistory | None = None,
              anchor: int | None = None) -> tuple[np.ndarray, dict]:  # fmt: skip
        """A new horizon anchored at frame `anchor` of `history` (None: no wrench): (absolute targets (H, S),
        timing ms per part). noise (1, H, A): the flow's initial noise, kept for the horizon's updates."""
        be = self.backend
        timing = {}
        t = time.perf_counter()
        batch, null_batch, raw = self.inputs(obs, prompt)
        force = self.force(history, anchor, 0)
        noise = np.asarray(noise, np.float32)
        timing["assemble_ms"] = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        prefix, z_m = be.encode(batch, null_batch, force)
        timing["encode_ms"] = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        prefix, z = be.condition(prefix, z_m, force, 0)
        timing["force_ms"] = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        chunk = be.denoise(prefix, z, noise, np.zeros_like(noise), 0)
        timing["denoise_ms"] = 1e3 * (time.perf_counter() - t)
        self._cycle = {"prefix": prefix, "z_m": z_m, "z_exec": z, "noise": noise, "raw": raw, "anchor": anchor,
                       "offset": 0, "chunk": chunk}  # fmt: skip
        return self.actions(), timing

    def check_update(self, offset: int) -> None:
        """Raise unless an RTC update at `offset` is allowed now (`check_update_offset`)."""
        check_update_offset(self.offsets, None if self._cycle is None else self._cycle["offset"], offset)

    def rtc_update(self, offset: int, history: WrenchHistory | None = None) -> tuple[np.ndarray, dict]:
        """Regenerate the suffix h >= offset with the newest wrench; h < offset stays the committed chunk exactly.
        (absolute targets (H, S), timing ms per part)."""
        self.check_update(offset)
        be, c = self.backend, self._cycle
        timing = {}
        t = time.perf_counter()
        force = self.force(history, c["anchor"], offset)
        # from the horizon's fixed z_M, never from the previous z_exec: the correction does not accumulate
        prefix, z = be.condition(c["prefix"], c["z_m"], force, offset)
        timing["force_ms"] = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        chunk = be.denoise(prefix, z, c["noise"], c["chunk"], offset)
        timing["denoise_ms"] = 1e3 * (time.perf_counter() - t)
        # the prefix is kept: ForceVLA's update refreshed its fusion, the next update refreshes it again
        c.update(prefix=prefix, z_exec=z, chunk=chunk, offset=offset)
        return self.actions(), timing

    def actions(self) -> np.ndarray:
        """The committed chunk as absolute joint targets (H, S) in the state layout (robot units)."""
        sp, c = self.spec, self._cycle
        out = output_actions(np.asarray(c["chunk"]), c["raw"], self.stats, sp.action_mode, sp.state_dim, self.layout)
        return np.ascontiguousarray(out[0, :, : sp.state_dim], np.float32)

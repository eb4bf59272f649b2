"""The opt-in fast path of `InferencePolicy` (issue 29): one compiled call per action chunk and one per RTC update.

    fast = policy.fast()                          # FastPolicy; policy.fast(layers="scan", kv_dtype=None, ...)
    targets = fast.infer_batch(obs_dicts, prompts, noise=..., force_windows=...)   # == policy.infer_batch
    runner = policy.fast_runner()                 # FastRTCRunner: start / update as RTCRunner

`FastPolicy.chunk_fn` is `amc_jax.nn.fast_infer.chunk` jitted: vision, the prefix with a bf16 KV cache, z_M, the
force correction at offset 0, the Euler steps and the un-normalization (quantile inverse + delta) in ONE call, the
noise buffer donated (it becomes the chunk). `FastPolicy.update_fn` is `nn.fast_infer.rtc_update`: the B2 adapter
(force_correct from the fixed z_M and the new wrench windows) and the suffix regeneration on the cached prefix, ending
in robot space, the committed chunk donated (the runner replaces it). The reference path
(`InferencePolicy.infer_batch`, `RTCRunner`) is unchanged; `tests/eval/test_fast_policy.py` holds this path to it
within bf16 tolerance. `FastRTCRunner` keeps its own cycle (the force correction and the suffix are one compiled call,
which the runtime session's encode / condition / denoise steps would split) and shares the session's offset rule
(`amc_jax.runtime.session.check_update_offset`).

Covered: the `amc` and `plain` routes without guidance; ForceVLA (fusion token) and RSS guidance raise (use the
reference path). Host-side input assembly (images, tokens, wrench windows) is the reference's own.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from amc_jax.conventions import has_state_channels
from amc_jax.data.norm import EPS
from amc_jax.eval.policy import InferencePolicy
from amc_jax.nn import fast_infer
from amc_jax.nn.fast_infer import FastOptions
from amc_jax.nn.fast_infer import Unnorm
from amc_jax.nn.policy import ForceInputs
from amc_jax.runtime.history import WrenchHistory
from amc_jax.runtime.session import check_update_offset

__all__ = ["FastPolicy", "FastRTCRunner", "unnorm_from_policy"]


def unnorm_from_policy(policy: InferencePolicy) -> Unnorm:
    """The policy's action stats and action mode as device arrays (`nn.fast_infer.Unnorm`)."""
    st = policy.stats["actions"]
    q01 = np.asarray(st.q01).astype(np.float32)
    scale = np.asarray(st.q99 - st.q01 + EPS).astype(np.float32)
    d = policy.cfg.state_dim
    if policy.cfg.action_mode == "delta":
        delta = np.asarray(policy.layout.delta_mask(d), np.float32)
    else:
        delta = np.zeros(d, np.float32)
    return Unnorm(jnp.asarray(q01[:d]), jnp.asarray(scale[:d]), jnp.asarray(delta))


class FastPolicy:
    """One compiled call per chunk / per RTC update on an `InferencePolicy`'s model, parameters and stats."""

    def __init__(self, policy: InferencePolicy, opts: FastOptions | None = None):
        if policy.route_def.force_token or policy.cfg.guidance is not None:
            raise ValueError(
                f"the fast path covers the amc and plain routes without guidance; route {policy.route!r}, guidance "
                f"{policy.cfg.guidance}: use the reference path"
            )
        fast_infer.check_supported(policy.model)
        self.policy, self.opts = policy, opts or FastOptions()
        self.unnorm = unnorm_from_policy(policy)
        self.uses_force = bool(policy.route_def.latent and policy.cfg.use_force)
        model, n, images, o = policy.model, policy.cfg.num_steps, policy.cfg.images, self.opts

        def chunk(params, obs, noise, raw, force, un):
            return fast_infer.chunk(model, params, obs, noise, raw, un, force, num_steps=n, images=images, opts=o)

        def update(params, prefix, z_m, force, offset, noise, committed, raw, un):
            return fast_infer.rtc_update(model, params, prefix, z_m, force, offset, noise, committed, raw, un,
                                         num_steps=n, opts=o)  # fmt: skip

        # donated: the noise (a per-call copy; its buffer becomes the model-space chunk), and in an update the
        # committed chunk (replaced by the result). XLA reuses a donated buffer only for an output of its shape.
        # the action expert's fused weights laid out once per policy (nn.fast_infer.prepare_params), not per call
        self.params = fast_infer.prepare_params(model, policy.params, o)  # eager: new leaves only, the rest shared
        self.chunk_fn = policy.jit(chunk, donate_argnums=(2,))
        self.update_fn = policy.jit(update, donate_argnums=(6,))  # the committed chunk: replaced by the result

    def _force(self, force_windows, b: int) -> ForceInputs | None:
        if not self.uses_force:
            return None
        if force_windows is None:
            return ForceInputs.zeros(self.policy.model.force_config, b, rtc_offset=jnp.zeros((b,), jnp.int32))
        return ForceInputs(*self.policy.force_inputs(force_windows))

    def chunk(self, obs_dicts, prompts, noise, force_windows=None):
        """(targets (B, H, d) device array, model-space chunk, prefix, z_M, raw states (B, A)) of one call."""
        p = self.policy
        obs, raw = p.observation(obs_dicts, prompts)
        noise = jnp.array(p._check_noise(noise, len(prompts)), copy=True)  # donated: the caller keeps its own
        force = self._force(force_windows, len(prompts))
        out, x, prefix, z_m = self.chunk_fn(self.params, obs, noise, jnp.asarray(raw), force, self.unnorm)
        return out, x, prefix, z_m, raw

    def infer_batch(self, obs_dicts, prompts, *, noise=None, rng=None, force_windows=None, return_model_space=False):
        """`InferencePolicy.infer_batch` (no z_override) through the one-call chunk."""
        if noise is None:
            if rng is None:
                raise ValueError("infer needs noise or rng")
            noise = self.policy.noise(rng, len(prompts))
        out, x, *_ = self.chunk(obs_dicts, prompts, noise, force_windows)
        out = np.asarray(out)
        return (out, np.asarray(x)) if return_model_space else out

    def infer(self, obs_dict: dict, prompt: str, *, noise=None, rng=None, force_windows=None) -> np.ndarray:
        fw = None if force_windows is None else [force_windows]
        return self.infer_batch([obs_dict], [prompt], noise=noise, rng=rng, force_windows=fw)[0]


class FastRTCRunner:
    """`RTCRunner`'s start / update on the fast path: `start` one chunk call (the VLM once per horizon), `update(i)`
    one call of the force fast loop (B2 adapter + suffix regeneration) on the cached prefix."""

    def __init__(self, fast: FastPolicy):
        self.fast, self.policy = fast, fast.policy
        self.offsets = self.policy.cfg.rtc_offsets
        self._cycle = None

    def new_history(self) -> WrenchHistory:
        return WrenchHistory()

    @property
    def committed(self) -> np.ndarray:
        return np.asarray(self._cycle["chunk"])

    def _windows(self, anchor: int, offset: int, history):
        p = self.policy
        if not self.fast.uses_force:
            return None
        if history is None:
            raise ValueError("the force route is on: pass the WrenchHistory (or set InferenceConfig.use_force=False)")
        return [history.windows(anchor, offset, p.slow_samples, p.fast_samples, has_state_channels(p.channels))]

    def start(self, obs_dict: dict, prompt: str, history: WrenchHistory | None = None, *, noise=None, rng=None):
        p = self.policy
        if noise is None:
            if rng is None:
                raise ValueError("start needs noise or rng")
            noise = p.noise(rng, 1)
        noise = jnp.array(p._check_noise(noise, 1))  # a copy the cycle owns
        anchor = len(history) - 1 if history is not None else 0
        out, x, prefix, z_m, raw = self.fast.chunk([obs_dict], [prompt], noise, self._windows(anchor, 0, history))
        self._cycle = {"prefix": prefix, "z_m": z_m, "noise": noise, "raw": jnp.asarray(raw), "anchor": anchor,
                       "offset": 0, "chunk": x}  # fmt: skip
        return np.asarray(out)[0]

    def update(self, offset: int, history: WrenchHistory | None = None) -> np.ndarray:
        check_update_offset(self.offsets, None if self._cycle is None else self._cycle["offset"], offset)
        c = self._cycle
        force = self.fast._force(self._windows(c["anchor"], offset, history), 1)
        out, x, _ = self.fast.update_fn(self.fast.params, c["prefix"], c["z_m"], force,
                                        jnp.full((1,), offset, jnp.int32), c["noise"], c["chunk"], c["raw"],
                                        self.fast.unnorm)  # fmt: skip
        c["chunk"], c["offset"] = x, offset
        return np.asarray(out)[0]

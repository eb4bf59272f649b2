"""The JAX backend of the policy server: `InferencePolicy`'s jitted functions on numpy inputs.

The same jitted encode / force-correction / Euler functions that the in-process closed loop (`RTCRunner`) calls, on
the same inputs, so a served checkpoint samples exactly what the in-process policy samples. Every route of the
checkpoint is served, as the route registry (`amc_jax.nn.routes`) describes it: AMC (z_M, z_exec from the fixed
z_M), the plain pi0.5 backbone (RSS guided when the config or `--set guidance=G` says so) and ForceVLA (the force
token refreshed at each RTC update).

Axis legend: B batch (1), H horizon, A model action width, Z latent width, arm axis 2 = [right, left].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from amc_jax.eval.policy import InferencePolicy
from amc_jax.nn.forcevla import current_wrench
from amc_jax.nn.pi05 import Observation

__all__ = ["JaxBackend"]


class JaxBackend:
    """`Backend` (amc_jax.serve.host) over an `InferencePolicy`; results are materialized (timings are real)."""

    name = "jax"

    def __init__(self, policy: InferencePolicy):
        self.policy = policy
        self.route = policy.route
        self.route_def = policy.route_def  # what the route supports (amc_jax.nn.routes)
        self.guided = policy.cfg.guidance is not None
        self.params = jax.device_put(policy.params)  # once: not re-transferred at every call

    def encode(self, batch: dict, null_batch: dict | None, force: tuple | None):
        p = self.policy
        wrench = self._current_wrench(force, 0) if self.route_def.force_token else None
        null_obs = Observation.from_batch(null_batch) if self.guided else None
        return jax.block_until_ready(p.encode_fn(self.params, Observation.from_batch(batch), wrench, null_obs))

    def _current_wrench(self, force: tuple | None, offset: int) -> jax.Array:
        """`InferencePolicy.current_wrench` on windows the host already normalized."""
        if force is None:
            return jnp.zeros((1, self.policy.model.force_dim), jnp.float32)
        return current_wrench(jnp.asarray(force[0] if offset == 0 else force[1]))

    def condition(self, prefix, z_m, force: tuple | None, offset: int):
        p, rd = self.policy, self.route_def
        if rd.force_token:  # the newest wrench refreshes the prefix fusion (no VLM pass)
            if force is not None and offset > 0:
                prefix = jax.block_until_ready(p.refuse_fn(self.params, prefix, self._current_wrench(force, offset)))
            return prefix, None
        if not rd.latent or force is None:
            return prefix, z_m
        slow, fast, valid = (jnp.asarray(x) for x in force)
        z = p.force_fn(self.params, z_m, slow, fast, valid, jnp.full((1,), offset, jnp.int32))
        return prefix, jax.block_until_ready(z)

    def denoise(self, prefix, z, noise: np.ndarray, rtc_prefix: np.ndarray, offset: int) -> np.ndarray:
        p = self.policy
        x = p.sample_fn(self.params, prefix, z, jnp.asarray(noise), jnp.asarray(rtc_prefix),
                        jnp.full((1,), offset, jnp.int32))  # fmt: skip
        return np.asarray(x)

"""Flow matching in the openpi convention (SPEC section 1): t = 1 is noise, t = 0 is data.

    t ~ Beta(1.5, 1) * 0.999 + 0.001,   x_t = t * noise + (1 - t) * a,   u = noise - a,
    Euler sampling x_{t - dt} = x_t - dt * v from t = 1 to 0.

The flow terms of eq. (zt) (with the DCT target) and of the z_M / B2 stages use `masked_flow_loss`.

Axis legend: B batch, H action horizon (50), A action dim (32); `...` any further trailing axes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array
from jaxtyping import Float
from jaxtyping import PRNGKeyArray

__all__ = ["euler_step", "interpolate", "masked_flow_loss", "sample_time", "velocity_target"]


def sample_time(rng: PRNGKeyArray, shape: tuple[int, ...], dtype=jnp.float32) -> Float[Array, "..."]:
    """Flow times t ~ Beta(1.5, 1) * 0.999 + 0.001, in [0.001, 1] (biased toward the noise end t = 1).

    Beta(a, 1) has CDF x^a, so it is sampled exactly by inverse transform, U^(1/a) with U ~ Uniform(0, 1): the same
    distribution as `jax.random.beta(rng, 1.5, 1)`, without its gamma rejection loop (slow to compile, variable
    cost). Drawn in float32 and cast to `dtype`.
    """
    u = jax.random.uniform(rng, shape, dtype=jnp.float32)
    return (u ** (1.0 / 1.5) * 0.999 + 0.001).astype(dtype)


def _expand_time(t, x):
    t = jnp.asarray(t)
    if t.ndim > x.ndim or x.shape[: t.ndim] != t.shape:
        raise ValueError(
            f"flow time of shape {t.shape} must match the leading axes of the actions {x.shape} (e.g. (B,) or (B, H))"
        )
    return t.reshape(t.shape + (1,) * (x.ndim - t.ndim))


def interpolate(
    noise: Float[Array, "B H A"], actions: Float[Array, "B H A"], t: Float[Array, " B"] | Float[Array, "B H"]
) -> Float[Array, "B H A"]:
    """x_t = t * noise + (1 - t) * actions; t per sample (B,) or per token (B, H) (RTC prefixes carry t = 0)."""
    if noise.shape != actions.shape:
        raise ValueError(f"noise {noise.shape} and actions {actions.shape} must have the same shape")
    te = _expand_time(t, actions).astype(jnp.result_type(noise, actions))
    return te * noise + (1 - te) * actions


def velocity_target(noise: Float[Array, "B H A"], actions: Float[Array, "B H A"]) -> Float[Array, "B H A"]:
    """u = d x_t / d t = noise - actions."""
    if noise.shape != actions.shape:
        raise ValueError(f"noise {noise.shape} and actions {actions.shape} must have the same shape")
    return noise - actions


def masked_flow_loss(
    v: Float[Array, "B ..."], u: Float[Array, "B ..."], mask: Float[Array, "#B ..."] | None = None
) -> Float[Array, " B"]:
    """Per-sample masked mean squared error, shape (B,).

        L_b = sum_{h,a} mask * (v - u)^2 / max(sum_{h,a} mask, 1),

    summing over every axis but the first. `mask` (0/1, bool or float) broadcasts against v, e.g. (B, H, A) or
    (B, 1, A); the count is taken after broadcasting. A sample with an all-zero mask gives 0 (no NaN). No mask:
    plain per-sample mean. Computes in float32 (float64 for float64 inputs).
    """
    if v.shape != u.shape:
        raise ValueError(f"prediction {v.shape} and target {u.shape} must have the same shape")
    dt = jnp.float64 if jnp.result_type(v, u) == jnp.float64 else jnp.float32
    err = (jnp.asarray(v, dt) - jnp.asarray(u, dt)) ** 2
    if mask is None:
        mask = jnp.ones_like(err)
    try:
        m = jnp.broadcast_to(jnp.asarray(mask, dt), err.shape)
    except ValueError as e:
        raise ValueError(f"mask of shape {jnp.shape(mask)} does not broadcast to the loss shape {err.shape}") from e
    axes = tuple(range(1, err.ndim))
    return jnp.sum(m * err, axis=axes) / jnp.maximum(jnp.sum(m, axis=axes), 1.0)


def euler_step(x: Float[Array, "B H A"], v: Float[Array, "B H A"], dt: float) -> Float[Array, "B H A"]:
    """One Euler step toward the data end: x_{t - dt} = x_t - dt * v (dt > 0)."""
    return x - dt * v

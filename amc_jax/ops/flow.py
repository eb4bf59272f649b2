"""Flow matching in the openpi convention (SPEC section 1): t = 1 is noise, t = 0 is data.

    t ~ Beta(1.5, 1) * 0.999 + 0.001,   x_t = t * noise + (1 - t) * a,   u = noise - a,
    Euler sampling x_{t - dt} = x_t - dt * v from t = 1 to 0.

The flow terms of eq. (zt) (with the DCT target) and of the z_M / B2 stages use `masked_flow_loss`.

`euler_integrate` is THE sampler: every JAX sampling path (the pi0.5 backbone, AMCPolicy, the plain and ForceVLA
baselines, RSS guidance, the inference policy's RTC runner) integrates its own `velocity_fn(x_t, t) -> v` with it,
and `amc_torch.ops.euler_integrate` is its torch twin. RTC (paper Fig. overview (d)): at an offset i > 0 the first
i action steps are the committed prefix of the previous chunk; they are held at that prefix before every step and
at the end, and carry flow time 0 (already data), so only the suffix h >= i is regenerated. RSS guidance mixes two
velocities per step with `guided_velocity`, the one statement of the mix (both guided samplers call it).

Axis legend: B batch, H action horizon (50), A action dim (32); `...` any further trailing axes.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array
from jaxtyping import ArrayLike
from jaxtyping import Bool
from jaxtyping import Float
from jaxtyping import Int
from jaxtyping import PRNGKeyArray

__all__ = [
    "euler_integrate",
    "euler_step",
    "guided_velocity",
    "interpolate",
    "masked_flow_loss",
    "rtc_clamp_mask",
    "sample_time",
    "velocity_target",
]

VelocityFn = Callable[[Float[Array, "B H A"], Float[Array, "B H"]], Float[Array, "B H A"]]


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
    noise: Float[ArrayLike, "B H A"],
    actions: Float[ArrayLike, "B H A"],
    t: Float[ArrayLike, " B"] | Float[ArrayLike, "B H"],
) -> Float[Array, "B H A"]:
    """x_t = t * noise + (1 - t) * actions; t per sample (B,) or per token (B, H) (RTC prefixes carry t = 0)."""
    if noise.shape != actions.shape:
        raise ValueError(f"noise {noise.shape} and actions {actions.shape} must have the same shape")
    te = _expand_time(t, actions).astype(jnp.result_type(noise, actions))
    return te * noise + (1 - te) * actions


def velocity_target(noise: Float[ArrayLike, "B H A"], actions: Float[ArrayLike, "B H A"]) -> Float[Array, "B H A"]:
    """u = d x_t / d t = noise - actions."""
    if noise.shape != actions.shape:
        raise ValueError(f"noise {noise.shape} and actions {actions.shape} must have the same shape")
    return noise - actions


def masked_flow_loss(
    v: Float[ArrayLike, "B ..."],
    u: Float[ArrayLike, "B ..."],
    mask: Bool[ArrayLike, "#B ..."] | Float[ArrayLike, "#B ..."] | None = None,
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


def euler_step(
    x: Float[ArrayLike, "B H A"], v: Float[ArrayLike, "B H A"], dt: float | Float[Array, ""]
) -> Float[Array, "B H A"]:
    """One Euler step toward the data end: x_{t - dt} = x_t - dt * v (dt > 0)."""
    return x - dt * v


def guided_velocity(
    v_cond: Float[ArrayLike, "B H A"], v_null: Float[ArrayLike, "B H A"], gamma: float | Float[ArrayLike, ""]
) -> Float[Array, "B H A"]:
    """RSS classifier-free guidance: v = v_null + gamma (v_cond - v_null), written gamma v_cond + (1 - gamma) v_null
    so that gamma = 1 is the conditional velocity and gamma = 0 the null-prompt one exactly (in floating point
    v_u + (v_c - v_u) need not equal v_c)."""
    gamma = jnp.asarray(gamma, jnp.float32)
    return gamma * v_cond + (1.0 - gamma) * v_null


def rtc_clamp_mask(
    rtc_offset: Int[ArrayLike, ""] | Int[ArrayLike, " B"], batch: int, horizon: int
) -> Bool[Array, "B H"]:
    """True at the action steps h < offset: the committed prefix RTC holds fixed (offset 0: nothing is held).

    The offset may be traced (one compile serves every RTC offset), a scalar or one per row (B,).
    """
    offset = jnp.broadcast_to(jnp.asarray(rtc_offset, jnp.int32), (batch,))
    return jnp.arange(horizon)[None, :] < offset[:, None]


def euler_integrate(
    velocity_fn: VelocityFn,
    noise: Float[ArrayLike, "B H A"],
    num_steps: int | Int[ArrayLike, ""],
    *,
    rtc_prefix: Float[ArrayLike, "B H A"] | None = None,
    rtc_offset: Int[ArrayLike, ""] | Int[ArrayLike, " B"] | None = None,
    unroll: bool | int = 1,
) -> Float[Array, "B H A"]:
    """x_0 from x_1 = noise by `num_steps` Euler steps x <- x - dt v, dt = 1 / num_steps, t_i = 1 - i dt.

    `velocity_fn(x_t, t)` gets the per-token flow time t (B, H) in float32 and returns v (B, H, A). With
    `rtc_prefix` and `rtc_offset` i (traced or static, scalar or (B,)), the steps h < i are set to the prefix
    before every velocity call and in the result (bit-identical to it) and carry t = 0: the model sees the
    committed actions as data and regenerates only the suffix. A velocity that needs the clamp itself (AMC's
    update mask) builds it with `rtc_clamp_mask` from the same offset.

    `num_steps` is a Python int (the loop is a scan) or a traced int32 scalar (a while loop): neither the offset
    nor a traced step count retraces a jitted caller. Computes in float32. `unroll` (a Python-int step count
    only) is the scan's unroll: True puts every step in the program without a loop (the same values).
    """
    if noise.ndim != 3:
        raise ValueError(f"noise must be (B, H, A), got shape {noise.shape}")
    b, h, _ = noise.shape
    if isinstance(num_steps, int):
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        dt = 1.0 / num_steps
    else:
        num_steps = jnp.asarray(num_steps, jnp.int32)
        if num_steps.shape != ():
            raise ValueError(f"num_steps must be a scalar, got shape {num_steps.shape}")
        dt = 1.0 / num_steps.astype(jnp.float32)
        if unroll not in (1, False):
            raise ValueError("euler_integrate: unroll needs a Python-int num_steps (a traced count is a while loop)")
    if (rtc_prefix is None) != (rtc_offset is None):
        raise ValueError("euler_integrate: rtc_prefix and rtc_offset go together (the offset says how much to hold)")
    if rtc_prefix is None:
        clamp = jnp.zeros((b, h), bool)
        rtc_prefix = jnp.zeros((b, h, noise.shape[-1]), jnp.float32)
    else:
        if rtc_prefix.shape != noise.shape:
            raise ValueError(f"rtc_prefix {rtc_prefix.shape} must have the noise's shape {noise.shape}")
        clamp = rtc_clamp_mask(rtc_offset, b, h)
        rtc_prefix = jnp.asarray(rtc_prefix, jnp.float32)

    def body(i, x):
        x = jnp.where(clamp[..., None], rtc_prefix, x)
        t = jnp.where(clamp, 0.0, 1.0 - jnp.asarray(i, jnp.float32) * dt)  # i is a Python int under disable_jit
        return euler_step(x, velocity_fn(x, t), dt)

    x = jax.lax.fori_loop(0, num_steps, body, jnp.asarray(noise, jnp.float32), unroll=unroll)
    return jnp.where(clamp[..., None], rtc_prefix, x)

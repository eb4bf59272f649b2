"""Spherical geometry of the motion coordinate: bounded update, tangent basis, geodesic angle, free-cone hinge.

Paper, Sec. "Full-Observation Motion Latent": eq. (spherical-update) S(b, r; theta_max), the tangent basis
B_perp built from four learned seeds, and the 20 deg free-cone hinge with a 45 deg cap (also used by the force
update, eq. (force)). The paper's values are `amc_jax.conventions.THETA_MAX_DEG` / `FREE_ANGLE_DEG`; a run's
theta_max (`TrainConfig.model`) reaches these ops as their argument, through the model's AMC / force configs.

Numerics: every op computes in float32 (or float64 when given float64) and returns the promoted input dtype, so
bfloat16 activations never see a bf16 norm or a bf16 tanh. Norms that can be zero are taken with the double-`where`
trick (the unsafe branch only ever sees a safe argument), which keeps gradients finite at the singular points.

Axis legend: `...` leading batch axes; Z latent width (512); K number of tangent seeds (4).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array
from jaxtyping import ArrayLike
from jaxtyping import Float

from amc_jax.conventions import FREE_ANGLE_DEG
from amc_jax.conventions import THETA_MAX_DEG

__all__ = ["free_cone_hinge", "geodesic_angle", "safe_norm", "safe_normalize", "spherical_update", "tangent_basis"]

FREE_ANGLE = math.radians(FREE_ANGLE_DEG)  # paper: 20 deg penalty-free cone
CAP_ANGLE = math.radians(THETA_MAX_DEG)  # paper: 45 deg hard cap (theta_max of z_M = S(d_M, r_M; pi/4))


def _compute_dtype(*xs) -> type:  # the scalar type jnp.float32 or jnp.float64
    dt = jnp.result_type(*xs)
    if not jnp.issubdtype(dt, jnp.floating):
        raise TypeError(f"expected floating inputs, got dtype {dt}")
    return jnp.float64 if dt == jnp.float64 else jnp.float32


def safe_norm(x: Float[ArrayLike, "... Z"], axis: int = -1, keepdims: bool = False) -> Float[Array, "..."]:
    """Euclidean norm with gradient 0 (instead of NaN) at x = 0."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def safe_normalize(x: Float[ArrayLike, "... Z"], axis: int = -1, eps: float = 1e-12) -> Float[Array, "... Z"]:
    """x / |x| along `axis`; the zero vector maps to zero with a finite gradient."""
    n = safe_norm(x, axis=axis, keepdims=True)
    return x / jnp.maximum(n, eps)


def geodesic_angle(a: Float[ArrayLike, "... Z"], b: Float[ArrayLike, "... Z"]) -> Float[Array, "..."]:
    """Geodesic angle in [0, pi] between the directions of `a` and `b` (inputs are normalized first).

    Uses angle = 2 atan2(|a - b|, |a + b|) on unit vectors (Kahan), which is accurate near 0 and near pi where
    arccos(a.b) loses half its digits, and is valid in any dimension. The angle is not differentiable at exactly
    0 or pi (like |x| at 0); there the gradient is 0 instead of NaN.
    """
    dt = _compute_dtype(a, b)
    a = safe_normalize(jnp.asarray(a, dt))
    b = safe_normalize(jnp.asarray(b, dt))
    return 2.0 * jnp.arctan2(safe_norm(a - b), safe_norm(a + b))


def spherical_update(
    b: Float[ArrayLike, "... Z"], r: Float[ArrayLike, "... Z"], theta_max: float | Float[ArrayLike, "..."]
) -> Float[Array, "... Z"]:
    """Bounded spherical update S(b, r; theta_max), eq. (spherical-update).

        r_perp = (I - b b^T) r,   theta = theta_max tanh(|r_perp| / theta_max),
        S = Norm(cos(theta) b + sin(theta) r_perp / |r_perp|).

    `b` is normalized first (a no-op for b on the sphere). The geodesic angle from b to S is exactly theta, hence
    strictly below theta_max, monotone in |r_perp|, and the radial part of r has no effect. At r_perp = 0 the
    update is defined by continuity (S = b): sin(theta) r_perp / |r_perp| is written as f(|r_perp|) r_perp with
    f(n) = sin(theta(n)) / n -> 1, evaluated from its Taylor series near 0, so values and gradients are finite
    there (at r = 0, dS/dr = I - b b^T, since S ~ b + r_perp to first order).

    `theta_max` is a float in (0, pi] or an array broadcasting against the batch axes. Computes in float32
    (float64 for float64 inputs) and returns the inputs' promoted dtype; in float32, |r| beyond ~1e18 overflows.
    """
    out_dtype = jnp.result_type(b, r)
    dt = _compute_dtype(b, r)
    b = safe_normalize(jnp.asarray(b, dt))
    r = jnp.asarray(r, dt)
    tmax = jnp.asarray(theta_max, dt)
    if isinstance(theta_max, int | float) and not 0.0 < theta_max <= math.pi:
        raise ValueError(f"theta_max must be in (0, pi], got {theta_max}")

    r_perp = r - jnp.sum(r * b, axis=-1, keepdims=True) * b
    n2 = jnp.sum(r_perp * r_perp, axis=-1)
    tmax2 = tmax * tmax
    # Taylor region: both x = n/theta_max and theta ~ n small, so the 2nd-order series below is float32-exact.
    small = n2 < 1e-6 * jnp.minimum(1.0, tmax2)
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    theta_big = tmax * jnp.tanh(n / tmax)
    # sin(theta)/n = (sin(theta)/theta) (theta/n) ~ (1 - n^2/6)(1 - n^2/(3 theta_max^2)).
    f = jnp.where(small, 1.0 - n2 * (1.0 / 6.0 + 1.0 / (3.0 * tmax2)), jnp.sin(theta_big) / n)
    cos_t = jnp.where(small, 1.0 - 0.5 * n2, jnp.cos(theta_big))  # theta ~ n in the Taylor region
    s = cos_t[..., None] * b + f[..., None] * r_perp
    return safe_normalize(s).astype(out_dtype)


def tangent_basis(
    d: Float[ArrayLike, "... Z"], seeds: Float[ArrayLike, "*#batch K Z"], degenerate_tol: float = 1e-3
) -> Float[Array, "... K Z"]:
    """Orthonormal basis of K directions in the tangent plane of d built from K seeds (paper Sec. z_M, B_perp).

    Equals the thin QR of [d, s_1, ..., s_K] with a positive diagonal of R, minus its first column: each seed is
    projected onto the tangent plane of d, stripped of the earlier basis vectors, and normalized (Gram-Schmidt,
    applied twice for float32 orthogonality). The positive-diagonal convention makes the basis a continuous,
    differentiable function of the seeds wherever they are in general position.

    A seed whose residual is below `degenerate_tol` times its norm (nearly parallel to d or to the span of the
    earlier seeds, or zero) is replaced by a deterministic fallback: the standard basis vector e_j, j <= K, whose
    residual is largest (at least 1/sqrt(K+1) of it survives, so the result is always well conditioned). The
    fallback is discontinuous by nature; it exists so that a bad seed cannot produce NaN or a non-orthogonal basis.

    `seeds` may be (K, Z) (shared learned seeds) or batched like d; the output is (..., K, Z), rows orthonormal and
    orthogonal to d. Requires Z >= K + 1.
    """
    out_dtype = jnp.result_type(d, seeds)
    dt = _compute_dtype(d, seeds)
    d = jnp.asarray(d, dt)
    seeds = jnp.asarray(seeds, dt)
    if seeds.ndim < 2 or seeds.shape[-1] != d.shape[-1]:
        raise ValueError(f"seeds must be (..., K, Z) with Z = {d.shape[-1]} like d, got {seeds.shape}")
    k, z = seeds.shape[-2], seeds.shape[-1]
    if z < k + 1:
        raise ValueError(f"a tangent plane of S^{z - 1} holds at most {z - 1} directions; got K = {k} seeds")
    batch = jnp.broadcast_shapes(d.shape[:-1], seeds.shape[:-2])
    d = jnp.broadcast_to(safe_normalize(d), batch + (z,))
    seeds = jnp.moveaxis(jnp.broadcast_to(seeds, batch + (k, z)), -2, 0)  # (K, ..., Z) for the scan
    cand0 = jnp.broadcast_to(jnp.eye(k + 1, z, dtype=dt), batch + (k + 1, z))  # fallback candidates e_0..e_K
    # Basis rows so far: d, then q_1..q_{i-1}; the not-yet-filled rows are zero, so projecting on them is a no-op
    # and one scan body serves every step.
    basis0 = jnp.concatenate([d[..., None, :], jnp.zeros(batch + (k, z), dt)], axis=-2)  # (..., K+1, Z)

    def residual(v, q):
        # v: (..., C, Z) against the rows of q: (..., K+1, Z); twice for float32 orthogonality ("twice is enough").
        for _ in range(2):
            v = v - jnp.einsum("...cj,...jz->...cz", jnp.einsum("...cz,...jz->...cj", v, q), q)
        return v

    def step(basis, inp):
        i, s = inp
        v = residual(s[..., None, :], basis)[..., 0, :]
        v2 = jnp.sum(v * v, axis=-1)
        degenerate = v2 <= (degenerate_tol**2) * jnp.sum(s * s, axis=-1) + 1e-30
        cands = residual(cand0, basis)
        best = jnp.argmax(jnp.sum(cands * cands, axis=-1), axis=-1)
        fb = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
        v = jnp.where(degenerate[..., None], fb, v)
        v = residual(v[..., None, :], basis)[..., 0, :]
        v2 = jnp.sum(v * v, axis=-1, keepdims=True)
        q = v / jnp.sqrt(jnp.where(v2 > 0, v2, 1.0))
        basis = basis.at[..., i + 1, :].set(q)
        return basis, None

    basis, _ = jax.lax.scan(step, basis0, (jnp.arange(k), seeds))
    return basis[..., 1:, :].astype(out_dtype)


def free_cone_hinge(
    z: Float[ArrayLike, "... Z"],
    b: Float[ArrayLike, "... Z"],
    free_angle: float = FREE_ANGLE,
    cap: float = CAP_ANGLE,
) -> Float[Array, "..."]:
    """Free-cone hinge on the geodesic rotation from b to z (paper Sec. z_M and eq. (force): 20 deg free, 45 deg cap).

    The paper only says the hinge "penalizes only geodesic rotation beyond the free cone"; we follow the authors'
    code (SPEC, reference/related-work.md): the squared excess normalized by the cap,
        ((max(angle(z, b) - free_angle, 0)) / cap)^2,
    per sample (angles in radians). Zero, with zero gradient, inside the cone.
    """
    if not 0.0 <= free_angle < math.pi or cap <= 0.0:
        raise ValueError(f"need 0 <= free_angle < pi and cap > 0, got free_angle={free_angle}, cap={cap}")
    excess = jnp.maximum(geodesic_angle(z, b) - free_angle, 0.0)
    return (excess / cap) ** 2

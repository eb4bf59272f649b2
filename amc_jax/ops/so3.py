"""SO(3) exponential and logarithm maps (rotation vector <-> rotation matrix), batched over leading axes.

Used by the FK-derived horizon labels (SPEC section 2: "the spatial rotation log of R_h R_0^T"). Both maps are
robust where the textbook formulas divide by zero:
  * near the identity (angle -> 0) via Taylor series behind a double `where`, so values AND gradients stay finite;
  * near angle pi via Shepperd's quaternion extraction (the largest of the four quaternion components is always
    computed from a well-conditioned square root), as scipy's `Rotation.from_matrix(...).as_rotvec()` does.

Axis legend: `...` any leading batch axes; the trailing 3 / (3, 3) are the rotation vector / matrix.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array
from jaxtyping import ArrayLike
from jaxtyping import Float

__all__ = ["hat", "vee", "so3_exp", "so3_log", "matrix_to_quat", "quat_to_rotvec"]

# Below this squared angle the closed forms lose precision in float32; the Taylor series used instead are exact to
# rounding there (the first dropped term is ~theta^6 / 5040 < 1e-12).
_SMALL_SQ = 1e-4


def hat(w: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3 3"]:
    """Skew-symmetric matrix [w]_x with [w]_x v = w x v."""
    w = jnp.asarray(w)
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    zero = jnp.zeros_like(x)
    rows = [
        jnp.stack([zero, -z, y], axis=-1),
        jnp.stack([z, zero, -x], axis=-1),
        jnp.stack([-y, x, zero], axis=-1),
    ]
    return jnp.stack(rows, axis=-2)


def vee(m: Float[ArrayLike, "... 3 3"]) -> Float[Array, "... 3"]:
    """Inverse of `hat` on the skew-symmetric part of `m`."""
    m = jnp.asarray(m)
    return 0.5 * jnp.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], axis=-1
    )


def so3_exp(w: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3 3"]:
    """Rodrigues' formula R = I + A [w]_x + B [w]_x^2, A = sin(t)/t, B = (1 - cos t)/t^2, t = |w|.

    Stable at w = 0 (R = I, finite gradient): the coefficients switch to their Taylor series for t^2 < 1e-4 and the
    closed forms only ever see a safe (nonzero) angle.
    """
    w = jnp.asarray(w)
    if w.shape[-1:] != (3,):
        raise ValueError(f"so3_exp expects rotation vectors of shape (..., 3), got {w.shape}")
    t2 = jnp.sum(w * w, axis=-1)
    small = t2 < _SMALL_SQ
    t2_safe = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2_safe)
    a = jnp.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, jnp.sin(t) / t)
    # 2 sin^2(t/2) / t^2 avoids the cancellation in 1 - cos(t) for moderate t.
    b = jnp.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, 2.0 * jnp.sin(0.5 * t) ** 2 / t2_safe)
    k = hat(w)
    eye = jnp.eye(3, dtype=k.dtype)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def matrix_to_quat(r: Float[ArrayLike, "... 3 3"]) -> Float[Array, "... 4"]:
    """Unit quaternion (x, y, z, w) with w >= 0 from a rotation matrix (Shepperd's method, branch-free).

    All four candidate quaternions are formed, each from its own pivot (trace, R00, R11, R22); the one with the
    largest pivot is selected. Square-root arguments are clamped so the unselected candidates stay finite, which
    keeps gradients through the `where` finite as well.
    """
    r = jnp.asarray(r)
    if r.shape[-2:] != (3, 3):
        raise ValueError(f"matrix_to_quat expects matrices of shape (..., 3, 3), got {r.shape}")
    r00, r01, r02 = r[..., 0, 0], r[..., 0, 1], r[..., 0, 2]
    r10, r11, r12 = r[..., 1, 0], r[..., 1, 1], r[..., 1, 2]
    r20, r21, r22 = r[..., 2, 0], r[..., 2, 1], r[..., 2, 2]
    tr = r00 + r11 + r22
    pivots = jnp.stack([r00, r11, r22, tr], axis=-1)
    choice = jnp.argmax(pivots, axis=-1)

    def cand(main, others):
        # main = 4 q_i^2 (for the pivot component), others = 4 q_i q_j for the rest.
        s = jnp.sqrt(jnp.maximum(main, 1e-12))
        return s, [o / s for o in others]

    # Candidate 0: x is the pivot.
    s0, (y0, z0, w0) = cand(1.0 + 2.0 * r00 - tr, [r01 + r10, r02 + r20, r21 - r12])
    q0 = jnp.stack([s0, y0, z0, w0], axis=-1)
    s1, (x1, z1, w1) = cand(1.0 + 2.0 * r11 - tr, [r01 + r10, r12 + r21, r02 - r20])
    q1 = jnp.stack([x1, s1, z1, w1], axis=-1)
    s2, (x2, y2, w2) = cand(1.0 + 2.0 * r22 - tr, [r02 + r20, r12 + r21, r10 - r01])
    q2 = jnp.stack([x2, y2, s2, w2], axis=-1)
    s3, (x3, y3, z3) = cand(1.0 + tr, [r21 - r12, r02 - r20, r10 - r01])
    q3 = jnp.stack([x3, y3, z3, s3], axis=-1)
    qs = jnp.stack([q0, q1, q2, q3], axis=-2)
    q = jnp.take_along_axis(qs, choice[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    # Canonical hemisphere (w >= 0), as scipy does; at exactly w = 0 either sign is a valid answer.
    return jnp.where(q[..., 3:4] < 0, -q, q)


def quat_to_rotvec(q: Float[ArrayLike, "... 4"]) -> Float[Array, "... 3"]:
    """Rotation vector from a unit quaternion (x, y, z, w); angle = 2 atan2(|v|, |w|) in [0, pi].

    The factor 2 atan2(n, w) / n tends to 2 / w as n -> 0; its Taylor series is used there so the identity
    quaternion has a finite gradient.
    """
    q = jnp.asarray(q)
    q = jnp.where(q[..., 3:4] < 0, -q, q)
    v, w = q[..., :3], q[..., 3]
    n2 = jnp.sum(v * v, axis=-1)
    small = n2 < _SMALL_SQ
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    w_safe = jnp.where(small, w, 1.0)  # w ~ 1 when n is small, never 0 there
    # atan(x)/x = 1 - x^2/3 + x^4/5 with x = n / w.
    x2 = n2 / (w_safe * w_safe)
    factor = jnp.where(small, 2.0 / w_safe * (1.0 - x2 / 3.0 + x2 * x2 / 5.0), 2.0 * jnp.arctan2(n, w) / n)
    return v * factor[..., None]


def so3_log(r: Float[ArrayLike, "... 3 3"]) -> Float[Array, "... 3"]:
    """Rotation vector (axis * angle, angle in [0, pi]) of a rotation matrix; inverse of `so3_exp`.

    Matches `scipy.spatial.transform.Rotation.from_matrix(r).as_rotvec()`, including angles within 1e-6 of pi
    (there the axis sign is fixed by w >= 0 and is genuinely ambiguous at exactly pi). Finite values and gradients
    at the identity and at exact pi.
    """
    return quat_to_rotvec(matrix_to_quat(r))

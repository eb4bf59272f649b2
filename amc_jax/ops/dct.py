"""Orthonormal DCT-II basis and the low-pass reconstruction used for the z_T flow target.

Paper, Sec. "Vision-Free Atomic Grounding" (the DCT target inside eq. (zt)): C = D_{0:K-1} Y extracts the K lowest
DCT-II coefficients along the horizon and Y~ = D_{0:K-1}^T C replaces the raw flow target (K = 3 over 50 steps).

D[k, n] = s_k cos(pi (2n + 1) k / (2N)),  s_0 = sqrt(1/N),  s_k = sqrt(2/N)  (scipy's type=2, norm="ortho").

Both `dct_coeffs` and `dct_lowpass` accept numpy arrays (computed in numpy, e.g. inside the grain data pipeline)
and jax arrays (computed with jnp, traceable under jit/grad).

Axis legend: N signal length along `axis` (the horizon H), K retained modes; other axes are batch.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike
from jaxtyping import Float
from jaxtyping import Real

__all__ = ["dct_basis", "dct_coeffs", "dct_lowpass"]


@functools.lru_cache(maxsize=64)
def _basis64(length: int, k: int) -> np.ndarray:
    n = np.arange(length, dtype=np.float64)
    freq = np.arange(k, dtype=np.float64)[:, None]
    d = np.cos(np.pi * (2.0 * n[None, :] + 1.0) * freq / (2.0 * length))
    scale = np.full((k, 1), np.sqrt(2.0 / length))
    scale[0, 0] = np.sqrt(1.0 / length)
    out = d * scale
    out.setflags(write=False)
    return out


def _check(length: int, k: int) -> None:
    if int(length) != length or length < 1:
        raise ValueError(f"DCT length must be a positive integer, got {length!r}")
    if int(k) != k or not 1 <= k <= length:
        raise ValueError(f"number of DCT modes k must be an integer in [1, length={length}], got {k!r}")


def dct_basis(length: int, k: int, dtype=np.float64) -> Float[np.ndarray, "K N"]:
    """First `k` rows of the orthonormal DCT-II matrix of size `length`, shape (k, length), as a numpy array.

    Rows are orthonormal: D D^T = I_k. Computed in float64 and cast to `dtype`.
    """
    _check(length, k)
    return _basis64(int(length), int(k)).astype(dtype)


def _is_numpy(y) -> bool:
    return isinstance(y, np.ndarray | np.generic | list | tuple | float | int)


def dct_coeffs(y: Real[ArrayLike, "..."], k: int, axis: int = -1) -> Float[ArrayLike, "..."]:
    """The K lowest orthonormal DCT-II coefficients of `y` along `axis` (that axis becomes length k)."""
    xp = np if _is_numpy(y) else jnp
    y = xp.asarray(y)
    axis = _norm_axis(axis, y.ndim)
    d = dct_basis(y.shape[axis], k, dtype=_float_dtype(y.dtype))
    out = xp.tensordot(xp.moveaxis(y, axis, -1).astype(d.dtype), d.T, axes=1)  # (..., K)
    return xp.moveaxis(out, -1, axis).astype(_out_dtype(y.dtype))


def dct_lowpass(y: Real[ArrayLike, "..."], k: int, axis: int = -1) -> Float[ArrayLike, "..."]:
    """Low-pass reconstruction D_{0:K-1}^T D_{0:K-1} y along `axis` (same shape as `y`).

    An orthogonal projection: idempotent, and exact on signals spanned by the first k DCT modes.
    """
    xp = np if _is_numpy(y) else jnp
    y = xp.asarray(y)
    axis = _norm_axis(axis, y.ndim)
    d = dct_basis(y.shape[axis], k, dtype=np.float64)
    proj = (d.T @ d).astype(_float_dtype(y.dtype))  # (N, N), symmetric
    out = xp.tensordot(xp.moveaxis(y, axis, -1).astype(proj.dtype), proj, axes=1)
    return xp.moveaxis(out, -1, axis).astype(_out_dtype(y.dtype))


def _norm_axis(axis: int, ndim: int) -> int:
    if not -ndim <= axis < ndim:
        raise ValueError(f"axis {axis} out of range for an array with {ndim} dims")
    return axis % ndim


def _float_dtype(dtype) -> np.dtype:
    """Compute dtype: float32 or float64 (bf16/f16 and integer inputs are computed in float32)."""
    dtype = np.dtype(dtype)
    return dtype if dtype in (np.float32, np.float64) else np.dtype(np.float32)


def _out_dtype(dtype) -> np.dtype:
    """Floating inputs keep their dtype; integer inputs give float32."""
    dtype = np.dtype(dtype)
    return dtype if jnp.issubdtype(dtype, jnp.floating) else np.dtype(np.float32)

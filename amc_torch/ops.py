"""Spherical geometry, positional encodings and the flow sampler in torch (ports of amc_jax.ops.sphere,
amc_jax.nn.posemb and amc_jax.ops.flow.euler_integrate).

Paper, Sec. "Full-Observation Motion Latent": eq. (spherical-update) S(b, r; theta_max) and the tangent basis
B_perp built from learned seeds. Same formulas and the same float32 operation order as the JAX versions, so the
parity tests can hold them to 1e-5; computed in float32 (float64 for float64 inputs).

Axis legend: `...` batch axes; Z latent width; K tangent seeds; B batch, S sequence, N heads, Hd head dim;
H action horizon, A action dim.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch


def _cdt(*xs: torch.Tensor) -> torch.dtype:
    return torch.float64 if any(x.dtype == torch.float64 for x in xs) else torch.float32


def safe_norm(x: torch.Tensor, dim: int = -1, keepdim: bool = False) -> torch.Tensor:
    sq = torch.sum(x * x, dim=dim, keepdim=keepdim)
    pos = sq > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, sq, torch.ones_like(sq))), torch.zeros_like(sq))


def safe_normalize(x: torch.Tensor, dim: int = -1, eps: float = 1e-12) -> torch.Tensor:
    return x / torch.clamp(safe_norm(x, dim=dim, keepdim=True), min=eps)


def spherical_update(b: torch.Tensor, r: torch.Tensor, theta_max: float) -> torch.Tensor:
    """S(b, r; theta_max) = Norm(cos(theta) b + sin(theta) r_perp/|r_perp|), theta = theta_max tanh(|r_perp|/theta_max).

    Eq. (spherical-update); near r_perp = 0 the second-order Taylor form of amc_jax.ops.spherical_update is used.
    """
    if not 0.0 < theta_max <= math.pi:
        raise ValueError(f"theta_max must be in (0, pi], got {theta_max}")
    out_dtype = torch.promote_types(b.dtype, r.dtype)
    dt = _cdt(b, r)
    b = safe_normalize(b.to(dt))
    r = r.to(dt)
    r_perp = r - torch.sum(r * b, dim=-1, keepdim=True) * b
    n2 = torch.sum(r_perp * r_perp, dim=-1)
    tmax2 = theta_max * theta_max
    small = n2 < 1e-6 * min(1.0, tmax2)
    n = torch.sqrt(torch.where(small, torch.ones_like(n2), n2))
    theta_big = theta_max * torch.tanh(n / theta_max)
    f = torch.where(small, 1.0 - n2 * (1.0 / 6.0 + 1.0 / (3.0 * tmax2)), torch.sin(theta_big) / n)
    cos_t = torch.where(small, 1.0 - 0.5 * n2, torch.cos(theta_big))
    s = cos_t[..., None] * b + f[..., None] * r_perp
    return safe_normalize(s).to(out_dtype)


def tangent_basis(d: torch.Tensor, seeds: torch.Tensor, degenerate_tol: float = 1e-3) -> torch.Tensor:
    """(..., K, Z) orthonormal tangent directions of d from K seeds: Gram-Schmidt applied twice, with the
    deterministic e_j fallback for degenerate seeds (port of amc_jax.ops.tangent_basis)."""
    out_dtype = torch.promote_types(d.dtype, seeds.dtype)
    dt = _cdt(d, seeds)
    d, seeds = d.to(dt), seeds.to(dt)
    if seeds.ndim < 2 or seeds.shape[-1] != d.shape[-1]:
        raise ValueError(f"seeds must be (..., K, Z) with Z = {d.shape[-1]} like d, got {tuple(seeds.shape)}")
    k, z = seeds.shape[-2], seeds.shape[-1]
    if z < k + 1:
        raise ValueError(f"a tangent plane of S^{z - 1} holds at most {z - 1} directions; got K = {k} seeds")
    batch = torch.broadcast_shapes(d.shape[:-1], seeds.shape[:-2])
    d = safe_normalize(d).expand(*batch, z)
    seeds = seeds.expand(*batch, k, z)
    cand0 = torch.eye(k + 1, z, dtype=dt).expand(*batch, k + 1, z)
    basis = torch.cat([d[..., None, :], torch.zeros(*batch, k, z, dtype=dt)], dim=-2)

    def residual(v, q):
        for _ in range(2):
            v = v - torch.einsum("...cj,...jz->...cz", torch.einsum("...cz,...jz->...cj", v, q), q)
        return v

    for i in range(k):
        s = seeds[..., i, :]
        v = residual(s[..., None, :], basis)[..., 0, :]
        v2 = torch.sum(v * v, dim=-1)
        degenerate = v2 <= (degenerate_tol**2) * torch.sum(s * s, dim=-1) + 1e-30
        cands = residual(cand0, basis)
        best = torch.argmax(torch.sum(cands * cands, dim=-1), dim=-1)
        fb = torch.take_along_dim(cands, best[..., None, None], dim=-2)[..., 0, :]
        v = torch.where(degenerate[..., None], fb, v)
        v = residual(v[..., None, :], basis)[..., 0, :]
        v2 = torch.sum(v * v, dim=-1, keepdim=True)
        q = v / torch.sqrt(torch.where(v2 > 0, v2, torch.ones_like(v2)))
        basis = basis.clone()
        basis[..., i + 1, :] = q
    return basis[..., 1:, :].to(out_dtype)


def posemb_sincos(pos: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """[sin(2 pi pos / period_k), cos(...)], period_k = min_period (max/min)^(k/(D/2-1)) (amc_jax.nn.posemb)."""
    if dim % 2:
        raise ValueError(f"posemb_sincos: dim must be even, got {dim}")
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float32)
    period = min_period * (max_period / min_period) ** fraction
    angle = pos.to(torch.float32)[..., None] * (2 * math.pi / period)
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)


def apply_rope(x: torch.Tensor, positions: torch.Tensor, max_wavelength: float = 10_000.0) -> torch.Tensor:
    """RoPE, split-halves convention, float32: (x1, x2) -> (x1 cos - x2 sin, x2 cos + x1 sin)."""
    hd = x.shape[-1]
    fe = 2.0 * torch.arange(hd // 2, dtype=torch.float32) / hd
    timescale = max_wavelength**fe
    radians = (positions[..., None].to(torch.float32) / timescale)[..., None, :]
    sin, cos = torch.sin(radians), torch.cos(radians)
    x1, x2 = torch.chunk(x.to(torch.float32), 2, dim=-1)
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1).to(x.dtype)


def phase_embedding(offset: torch.Tensor, dim: int, max_offset: int = 50) -> torch.Tensor:
    """phi_i of eq. (force): sinusoidal embedding of the RTC offset, periods 1 .. 4 max_offset, sin first."""
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float32)
    period = 1.0 * (4.0 * max_offset) ** fraction
    angle = offset.to(torch.float32)[..., None] * (2 * math.pi / period)
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)


def rtc_clamp_mask(rtc_offset, batch: int, horizon: int) -> torch.Tensor:
    """(B, H) bool, True at the steps h < offset that RTC holds fixed (port of amc_jax.ops.rtc_clamp_mask)."""
    offset = torch.as_tensor(rtc_offset, dtype=torch.int32).expand(batch)
    return torch.arange(horizon)[None, :] < offset[:, None]


def euler_integrate(
    velocity_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    noise: torch.Tensor,
    num_steps: int,
    *,
    rtc_prefix: torch.Tensor | None = None,
    rtc_offset=None,
) -> torch.Tensor:
    """x_0 from x_1 = noise by num_steps Euler steps x <- x - dt velocity_fn(x, t), t (B, H) per token, with the RTC
    clamp: steps h < rtc_offset held at rtc_prefix before every step and in the result, at flow time 0. The twin of
    amc_jax.ops.euler_integrate (same signature, same float32 operation order)."""
    if noise.ndim != 3:
        raise ValueError(f"noise must be (B, H, A), got shape {tuple(noise.shape)}")
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    b, h, a = noise.shape
    if (rtc_prefix is None) != (rtc_offset is None):
        raise ValueError("euler_integrate: rtc_prefix and rtc_offset go together (the offset says how much to hold)")
    if rtc_prefix is None:
        clamp = torch.zeros(b, h, dtype=torch.bool)
        rtc_prefix = torch.zeros(b, h, a)
    else:
        if tuple(rtc_prefix.shape) != tuple(noise.shape):
            raise ValueError(f"rtc_prefix {tuple(rtc_prefix.shape)} must have the noise's shape {tuple(noise.shape)}")
        clamp = rtc_clamp_mask(rtc_offset, b, h)
        rtc_prefix = rtc_prefix.to(torch.float32)
    dt = torch.tensor(1.0 / num_steps, dtype=torch.float32)
    x = noise.to(torch.float32)
    for i in range(num_steps):
        x = torch.where(clamp[..., None], rtc_prefix, x)
        t = torch.where(clamp, torch.tensor(0.0), 1.0 - torch.tensor(float(i), dtype=torch.float32) * dt)
        x = x - dt * velocity_fn(x, t)
    return torch.where(clamp[..., None], rtc_prefix, x)

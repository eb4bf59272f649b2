"""Spherical update, tangent basis, geodesic angle and free-cone hinge against float64 numpy references."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from absl.testing import parameterized
from hypothesis import given
from hypothesis import settings
from hypothesis import strategies as st

from amc_jax.ops import free_cone_hinge
from amc_jax.ops import geodesic_angle
from amc_jax.ops import spherical_update
from amc_jax.ops import tangent_basis
from amc_jax.typing import unchecked

Z = 16
HYP = settings(max_examples=15, deadline=None)

# Jitted once per shape: eager dispatch of these multi-op functions dominates the test time otherwise.
_update = jax.jit(spherical_update, static_argnums=2)
_angle = jax.jit(geodesic_angle)
_basis = jax.jit(tangent_basis)
_basis_grad = jax.jit(jax.grad(lambda s, d: jnp.sum(tangent_basis(d, s) * jnp.arange(Z)), argnums=(0, 1)))


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _ref_update(b, r, tmax):
    """Float64 eq. (spherical-update), straight from the paper (r_perp != 0)."""
    b = _unit(np.asarray(b, np.float64))
    r = np.asarray(r, np.float64)
    rp = r - np.sum(r * b, -1, keepdims=True) * b
    n = np.linalg.norm(rp, axis=-1, keepdims=True)
    th = tmax * np.tanh(n / tmax)
    return _unit(np.cos(th) * b + np.sin(th) * rp / n)


def _ref_angle(a, b):
    return np.arccos(np.clip(np.sum(_unit(a) * _unit(b), -1), -1.0, 1.0))


def _rand(seed, *shape):
    return np.random.default_rng(seed).normal(size=shape)


class SphericalUpdateTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    @parameterized.parameters(math.pi / 4, math.radians(15), math.pi)
    def test_matches_float64_reference(self, tmax):
        b, r = _unit(_rand(0, 64, Z)), _rand(1, 64, Z) * np.logspace(-3, 1, 64)[:, None]
        got = self.variant(lambda b, r: spherical_update(b, r, tmax))(jnp.float32(b), jnp.float32(r))
        np.testing.assert_allclose(np.asarray(got), _ref_update(b, r, tmax), atol=2e-6)

    def test_per_sample_theta_max_and_float64(self):
        b, r = _unit(_rand(2, 8, Z)), _rand(3, 8, Z)
        tmax = np.linspace(0.1, 1.5, 8)
        with jax.enable_x64(True):
            got = spherical_update(jnp.asarray(b), jnp.asarray(r), jnp.asarray(tmax))
            assert got.dtype == jnp.float64
            np.testing.assert_allclose(np.asarray(got), _ref_update(b, r, tmax[:, None]), atol=1e-13)

    @HYP
    @given(seed=st.integers(0, 2**16), log_scale=st.floats(-12, 4), tmax=st.floats(0.05, math.pi))
    def test_unit_norm_and_angle_bound(self, seed, log_scale, tmax):
        b, r = _unit(_rand(seed, 4, Z)), _rand(seed + 1, 4, Z) * 10.0**log_scale
        s = np.asarray(spherical_update(jnp.float32(b), jnp.float32(r), tmax), np.float64)
        np.testing.assert_allclose(np.linalg.norm(s, axis=-1), 1.0, atol=1e-6)
        ang = np.asarray(geodesic_angle(jnp.float32(s), jnp.float32(b)))
        assert np.all(ang <= tmax * (1 + 1e-6) + 1e-6)
        rp = r - np.sum(r * b, -1, keepdims=True) * b
        expected = tmax * np.tanh(np.linalg.norm(rp, axis=-1) / tmax)
        np.testing.assert_allclose(ang, expected, atol=3e-6, rtol=1e-4)

    @HYP
    @given(seed=st.integers(0, 2**16), radial=st.floats(-100, 100))
    def test_radial_part_has_no_effect(self, seed, radial):
        b, r = _unit(_rand(seed, 3, Z)), _rand(seed + 7, 3, Z)
        s1 = _update(jnp.float32(b), jnp.float32(r), math.pi / 4)
        s2 = _update(jnp.float32(b), jnp.float32(r + radial * b), math.pi / 4)
        np.testing.assert_allclose(np.asarray(s1), np.asarray(s2), atol=3e-5)

    def test_angle_monotone_in_tangent_norm(self):
        b = _unit(_rand(4, Z))
        t = _rand(5, Z)
        t = _unit(t - (t @ b) * b)
        scales = np.concatenate([[0.0], np.logspace(-6, 2, 60)])
        s = spherical_update(jnp.float32(b)[None], jnp.float32(scales[:, None] * t), math.pi / 4)
        ang = np.asarray(geodesic_angle(s, jnp.float32(b)[None]), np.float64)
        assert ang[0] == 0.0
        assert np.all(np.diff(ang) >= -1e-7) and ang[-1] > ang[1]
        assert ang[-1] <= math.pi / 4 + 1e-6

    @chex.variants(with_jit=True)  # gradient-heavy: eager dispatch is slow, same math
    def test_zero_residual_is_identity_with_finite_gradients(self):
        b = jnp.float32(_unit(_rand(6, Z)))
        f = self.variant(lambda r: spherical_update(b, r, math.pi / 4))
        np.testing.assert_allclose(np.asarray(f(jnp.zeros(Z))), np.asarray(b), atol=1e-7)
        jac = self.variant(jax.jacfwd(lambda r: spherical_update(b, r, math.pi / 4)))(jnp.zeros(Z))
        # S(b, r) ~ b + r_perp for small r, so dS/dr = I - b b^T at r = 0.
        np.testing.assert_allclose(np.asarray(jac), np.eye(Z) - np.outer(b, b), atol=1e-6)
        r0 = jnp.stack([jnp.zeros(Z), jnp.full(Z, 1e-20), b * 3.0])  # the last: purely radial r
        g = self.variant(jax.grad(lambda r: jnp.sum(spherical_update(b, r, math.pi / 4) * jnp.arange(Z))))(r0)
        assert np.all(np.isfinite(np.asarray(g)))
        gb = self.variant(jax.grad(lambda bb: jnp.sum(spherical_update(bb, jnp.zeros(Z), math.pi / 4))))(b)
        assert np.all(np.isfinite(np.asarray(gb)))

    def test_continuous_across_taylor_threshold(self):
        b = _unit(_rand(8, Z))
        t = _rand(9, Z)
        t = _unit(t - (t @ b) * b)
        tmax = math.pi / 4
        # The Taylor switch sits at |r_perp|^2 = 1e-6 * min(1, tmax^2); probe both sides of it in float64.
        n0 = math.sqrt(1e-6) * tmax
        scales = np.array([n0 * (1 - 1e-6), n0 * (1 + 1e-6)])
        with jax.enable_x64(True):
            s = np.asarray(spherical_update(jnp.asarray(b)[None], jnp.asarray(scales[:, None] * t), tmax))
        np.testing.assert_allclose(s, _ref_update(np.stack([b, b]), scales[:, None] * t, tmax), atol=1e-12)

    def test_bf16_no_nan(self):
        b = jnp.asarray(_unit(_rand(10, 6, Z)), jnp.bfloat16)
        r = jnp.asarray(_rand(11, 6, Z) * np.array([0, 1e-30, 1e-4, 1, 1e4, 1e15])[:, None], jnp.bfloat16)
        s = _update(b, r, math.pi / 4)
        assert s.dtype == jnp.bfloat16
        assert np.all(np.isfinite(np.asarray(s, np.float32)))
        np.testing.assert_allclose(np.asarray(s[0], np.float32), np.asarray(b[0], np.float32), atol=0)
        g = jax.jit(jax.grad(lambda r: jnp.sum(spherical_update(b, r, math.pi / 4).astype(jnp.float32))))(r)
        assert np.all(np.isfinite(np.asarray(g, np.float32)))

    def test_bad_theta_max(self):
        with pytest.raises(ValueError, match="theta_max"):
            spherical_update(jnp.ones(4), jnp.ones(4), 0.0)
        with unchecked(), pytest.raises(TypeError, match="floating"):  # the annotations would answer first
            spherical_update(jnp.ones(4, jnp.int32), jnp.ones(4, jnp.int32), 0.5)


def _ref_basis(d, seeds):
    m = np.concatenate([_unit(d)[:, None], seeds.T], axis=1)
    q, r = np.linalg.qr(m)
    return (q * np.sign(np.diag(r)))[:, 1:].T


def _check_basis(q, d, atol=2e-6):
    q = np.asarray(q, np.float64)
    k = q.shape[-2]
    np.testing.assert_allclose(
        np.einsum("...kz,...jz->...kj", q, q), np.broadcast_to(np.eye(k), q.shape[:-1] + (k,)), atol=atol
    )
    np.testing.assert_allclose(np.einsum("...kz,...z->...k", q, _unit(np.asarray(d, np.float64))), 0.0, atol=atol)


class TangentBasisTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_matches_sign_fixed_qr(self):
        d, seeds = _rand(0, Z) * 3.0, _rand(1, 4, Z)
        q = self.variant(tangent_basis)(jnp.float32(d), jnp.float32(seeds))
        chex.assert_shape(q, (4, Z))
        np.testing.assert_allclose(np.asarray(q), _ref_basis(d, seeds), atol=2e-6)
        _check_basis(q, d)

    @chex.variants(with_jit=True, without_jit=True)
    def test_batched_shared_and_per_sample_seeds(self):
        d = _rand(2, 3, 5, Z)
        shared, per = _rand(3, 4, Z), _rand(4, 3, 5, 4, Z)
        q1 = self.variant(tangent_basis)(jnp.float32(d), jnp.float32(shared))
        q2 = self.variant(tangent_basis)(jnp.float32(d), jnp.float32(per))
        chex.assert_shape([q1, q2], (3, 5, 4, Z))
        _check_basis(q1, d)
        _check_basis(q2, d)
        np.testing.assert_allclose(np.asarray(q2[1, 2]), _ref_basis(d[1, 2], per[1, 2]), atol=2e-6)

    @parameterized.named_parameters(
        ("exactly_parallel", lambda d, s: s.at[1].set(3.0 * d)),
        ("nearly_parallel", lambda d, s: s.at[0].set(d + 1e-7 * s[0])),
        ("antiparallel", lambda d, s: s.at[2].set(-d)),
        ("zero_seed", lambda d, s: s.at[3].set(0.0)),
        ("duplicate_seed", lambda d, s: s.at[2].set(s[0] * 2.0)),
        ("all_parallel", lambda d, s: jnp.stack([d] * 4)),
    )
    def test_degenerate_seeds_stay_orthonormal_and_finite(self, make):
        d = jnp.float32(_unit(_rand(5, Z)))
        seeds = make(d, jnp.float32(_rand(6, 4, Z)))
        q = _basis(d, seeds)
        assert np.all(np.isfinite(np.asarray(q)))
        _check_basis(q, d)
        g = _basis_grad(seeds, d)
        assert all(np.all(np.isfinite(np.asarray(x))) for x in g)

    def test_degenerate_with_d_along_a_fallback_axis(self):
        # d = e_0 makes the first fallback candidate useless; the basis must pick another.
        d = jnp.zeros(Z).at[0].set(1.0)
        q = _basis(d, jnp.zeros((4, Z)))
        _check_basis(q, d)

    def test_nondegenerate_unaffected_by_tolerance_and_continuous(self):
        d, seeds = jnp.float32(_rand(7, Z)), jnp.float32(_rand(8, 4, Z))
        q = _basis(d, seeds)
        q_eps = _basis(d, seeds + 1e-4 * jnp.float32(_rand(9, 4, Z)))
        assert float(jnp.max(jnp.abs(q - q_eps))) < 1e-3

    def test_bad_shapes(self):
        with pytest.raises(ValueError, match="at most 3 directions"):
            tangent_basis(jnp.ones(4), jnp.ones((4, 4)))
        with unchecked(), pytest.raises(ValueError, match="seeds must be"):
            tangent_basis(jnp.ones(8), jnp.ones((4, 6)))


class AngleAndHingeTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    @parameterized.parameters(1e-5, 1e-3, 0.3, 1.0, 2.5, math.pi - 1e-3, math.pi - 1e-5)
    def test_geodesic_angle_accurate_near_0_and_pi(self, phi):
        e0, e1 = np.eye(Z)[0], np.eye(Z)[1]
        a = e0 * 2.0
        b = math.cos(phi) * e0 + math.sin(phi) * e1
        got = float(self.variant(geodesic_angle)(jnp.float32(a), jnp.float32(b)))
        assert abs(got - phi) <= 1e-6 * max(phi, 1e-3) + 1e-9 * 0, (got, phi)

    def test_geodesic_angle_matches_reference_and_gradients(self):
        a, b = _rand(0, 32, Z), _rand(1, 32, Z)
        np.testing.assert_allclose(
            np.asarray(geodesic_angle(jnp.float32(a), jnp.float32(b))), _ref_angle(a, b), atol=1e-6
        )
        v = jnp.float32(_unit(_rand(2, Z)))
        others = jnp.stack([v, -v, 2.0 * v])
        g = jax.jit(jax.grad(lambda x, y: jnp.sum(geodesic_angle(x, y)), argnums=(0, 1)))(jnp.stack([v] * 3), others)
        assert all(np.all(np.isfinite(np.asarray(x))) for x in g)

    @chex.variants(with_jit=True, without_jit=True)
    def test_free_cone_hinge(self):
        e0, e1 = np.eye(Z)[0], np.eye(Z)[1]
        degs = np.array([0.0, 10.0, 19.9, 20.1, 30.0, 45.0, 90.0, 179.0])
        phis = np.radians(degs)
        z = np.cos(phis)[:, None] * e0 + np.sin(phis)[:, None] * e1
        b = np.broadcast_to(e0, z.shape)
        got = np.asarray(self.variant(free_cone_hinge)(jnp.float32(z), jnp.float32(b)))
        ref = (np.maximum(phis - np.radians(20), 0) / np.radians(45)) ** 2
        np.testing.assert_allclose(got, ref, atol=1e-6)
        assert np.all(got[:3] == 0.0) and np.all(got[3:] > 0)
        np.testing.assert_allclose(got[5], (25 / 45) ** 2, rtol=1e-5)
        # Zero gradient inside the cone, nonzero outside.
        g = jax.jit(jax.grad(lambda zz: jnp.sum(free_cone_hinge(zz, jnp.float32(b)))))(jnp.float32(z))
        assert np.all(np.asarray(g[:3]) == 0.0) and np.abs(np.asarray(g[4])).sum() > 0
        with pytest.raises(ValueError, match="free_angle"):
            free_cone_hinge(jnp.float32(z), jnp.float32(b), free_angle=-0.1)

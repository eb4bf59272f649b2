"""Flow-matching ops (openpi convention: t=1 noise, t=0 data) against numpy and scipy, and the one RTC-clamped Euler
integrator against a float64 numpy loop written from the formula (clamp, per-token time, step count)."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
from absl.testing import parameterized

from amc_jax.ops import euler_integrate
from amc_jax.ops import euler_step
from amc_jax.ops import interpolate
from amc_jax.ops import masked_flow_loss
from amc_jax.ops import rtc_clamp_mask
from amc_jax.ops import sample_time
from amc_jax.ops import velocity_target
from amc_jax.typing import unchecked

B, H, A = 3, 5, 4


def _arrays(seed):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(B, H, A)), rng.normal(size=(B, H, A))


class FlowTest(chex.TestCase):
    def test_sample_time_distribution(self):
        t = np.asarray(sample_time(jax.random.key(0), (20000,)), np.float64)
        assert t.min() >= 0.001 and t.max() <= 1.0
        # (t - 0.001) / 0.999 ~ Beta(1.5, 1): Kolmogorov-Smirnov against scipy.
        assert scipy.stats.kstest((t - 0.001) / 0.999, scipy.stats.beta(1.5, 1.0).cdf).pvalue > 1e-3
        assert scipy.stats.kstest((t - 0.001) / 0.999, scipy.stats.uniform().cdf).pvalue < 1e-6
        chex.assert_shape(sample_time(jax.random.key(1), (2, 7)), (2, 7))
        assert sample_time(jax.random.key(1), (2,), dtype=jnp.bfloat16).dtype == jnp.bfloat16

    @chex.variants(with_jit=True, without_jit=True)
    @parameterized.parameters("per_sample", "per_token")
    def test_interpolate_and_target(self, mode):
        noise, a = _arrays(0)
        rng = np.random.default_rng(1)
        t = rng.random(B) if mode == "per_sample" else rng.random((B, H))
        te = t[:, None, None] if mode == "per_sample" else t[:, :, None]
        got = self.variant(interpolate)(jnp.float32(noise), jnp.float32(a), jnp.float32(t))
        np.testing.assert_allclose(np.asarray(got), te * noise + (1 - te) * a, atol=1e-6)
        u = self.variant(velocity_target)(jnp.float32(noise), jnp.float32(a))
        np.testing.assert_allclose(np.asarray(u), noise - a, atol=1e-6)
        # u is the time derivative of x_t, and the end points are noise (t=1) and data (t=0).
        _, dx = jax.jvp(
            lambda s: interpolate(jnp.float32(noise), jnp.float32(a), s),
            (jnp.float32(t),),
            (jnp.ones_like(jnp.float32(t)),),
        )
        np.testing.assert_allclose(np.asarray(dx), np.asarray(u), atol=1e-6)
        np.testing.assert_allclose(
            np.asarray(interpolate(jnp.float32(noise), jnp.float32(a), jnp.ones(B))), noise, atol=1e-7
        )
        np.testing.assert_allclose(
            np.asarray(interpolate(jnp.float32(noise), jnp.float32(a), jnp.zeros(B))), a, atol=1e-7
        )

    def test_euler_with_exact_velocity_recovers_data(self):
        noise, a = _arrays(2)
        x = jnp.float32(noise)
        for _ in range(10):
            x = euler_step(x, velocity_target(jnp.float32(noise), jnp.float32(a)), 0.1)
        np.testing.assert_allclose(np.asarray(x), a, atol=1e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_masked_flow_loss(self):
        v, u = _arrays(3)
        rng = np.random.default_rng(4)
        mask = (rng.random((B, H, A)) < 0.5).astype(np.float32)
        mask[0] = 0.0
        got = np.asarray(self.variant(masked_flow_loss)(jnp.float32(v), jnp.float32(u), jnp.float32(mask)))
        chex.assert_shape(got, (B,))
        ref = [np.sum(mask[b] * (v[b] - u[b]) ** 2) / max(mask[b].sum(), 1.0) for b in range(B)]
        np.testing.assert_allclose(got, ref, rtol=1e-5)
        assert got[0] == 0.0
        # Bool masks, broadcast masks (B, 1, A) and no mask.
        np.testing.assert_allclose(
            np.asarray(masked_flow_loss(jnp.float32(v), jnp.float32(u), mask > 0)), ref, rtol=1e-5
        )
        chan = np.zeros((B, 1, A), np.float32)
        chan[:, :, :2] = 1
        ref_c = ((v - u) ** 2)[:, :, :2].mean(axis=(1, 2))
        np.testing.assert_allclose(np.asarray(masked_flow_loss(jnp.float32(v), jnp.float32(u), chan)), ref_c, rtol=1e-5)
        np.testing.assert_allclose(
            np.asarray(masked_flow_loss(jnp.float32(v), jnp.float32(u))), ((v - u) ** 2).mean(axis=(1, 2)), rtol=1e-5
        )

    def test_masked_flow_loss_zero_mask_gradients_and_dtype(self):
        v, u = _arrays(5)
        g = jax.grad(lambda v: masked_flow_loss(v, jnp.float32(u), jnp.zeros((B, H, A))).sum())(jnp.float32(v))
        assert np.all(np.asarray(g) == 0.0)
        out = masked_flow_loss(jnp.bfloat16(v), jnp.bfloat16(u), jnp.ones((B, H, A)))
        assert out.dtype == jnp.float32

    def test_bad_shapes(self):
        x = jnp.zeros((B, H, A))
        with unchecked(), pytest.raises(ValueError, match="flow time"):  # the annotations would answer first
            interpolate(x, x, jnp.zeros((B + 1,)))
        with unchecked(), pytest.raises(ValueError, match="same shape"):
            interpolate(x, jnp.zeros((B, H, A + 1)), jnp.zeros(B))
        with pytest.raises(ValueError, match="does not broadcast"):
            masked_flow_loss(x, x, jnp.zeros((B, H, A + 1)))
        with pytest.raises(ValueError, match="same shape"):
            masked_flow_loss(x, jnp.zeros((B, H)))


# ------------------------------------------------------------------------------------------- the Euler integrator
HZ = 12  # horizon of the integrator tests


def _field(seed, a=A):
    """A nonlinear, time-dependent velocity field v(x, t) = tanh(x W + t c) + 0.3 x, in JAX and float64 numpy."""
    rng = np.random.default_rng(seed)
    w, c = rng.normal(size=(a, a)) / np.sqrt(a), rng.normal(size=(a,))

    def jax_v(x, t):
        return jnp.tanh(x @ jnp.float32(w) + t[..., None] * jnp.float32(c)) + 0.3 * x

    def np_v(x, t):
        return np.tanh(x @ w + t[..., None] * c) + 0.3 * x

    return jax_v, np_v


def _reference(np_v, noise, n, prefix=None, offset=None):
    """x <- x - dt v(x, t) from t = 1, steps h < offset held at the prefix with t = 0 (float64, written out)."""
    b, h, _ = noise.shape
    offset = np.zeros(b, int) if offset is None else np.broadcast_to(np.asarray(offset), (b,))
    prefix = np.zeros_like(noise) if prefix is None else prefix
    x = noise.astype(np.float64).copy()
    for i in range(n):
        t = np.full((b, h), 1.0 - i / n)
        for r in range(b):
            x[r, : offset[r]] = prefix[r, : offset[r]]
            t[r, : offset[r]] = 0.0
        x = x - (1.0 / n) * np_v(x, t)
    for r in range(b):
        x[r, : offset[r]] = prefix[r, : offset[r]]
    return x


class EulerIntegrateTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    @parameterized.parameters((1, None), (4, 0), (4, 5), (7, (0, 3, 11)), (3, HZ))
    def test_matches_float64_reference(self, n, offset):
        jax_v, np_v = _field(0)
        rng = np.random.default_rng(1)
        noise, prefix = rng.normal(size=(B, HZ, A)), rng.normal(size=(B, HZ, A))
        kw = {} if offset is None else {"rtc_prefix": jnp.float32(prefix), "rtc_offset": jnp.int32(offset)}
        got = self.variant(lambda x, **k: euler_integrate(jax_v, x, n, **k))(jnp.float32(noise), **kw)
        want = _reference(np_v, noise, n, None if offset is None else prefix, offset)
        np.testing.assert_allclose(np.asarray(got), want, atol=2e-5, rtol=2e-5)
        if offset is not None:  # the committed prefix comes back bit-identical
            for r, o in enumerate(np.broadcast_to(offset, (B,))):
                np.testing.assert_array_equal(np.asarray(got)[r, :o], np.float32(prefix)[r, :o])
        assert np.max(np.abs(np.asarray(got) - noise)) > 0.1  # the field moves the sample

    def test_velocity_sees_per_token_time_and_the_clamped_state(self):
        seen = []

        def v(x, t):
            seen.append((np.asarray(x), np.asarray(t)))
            return jnp.ones_like(x)

        noise = jnp.zeros((2, HZ, A))
        prefix = jnp.full((2, HZ, A), 5.0)
        with jax.disable_jit():  # the loop body runs eagerly once per step, so every call is recorded
            out = euler_integrate(v, noise, 4, rtc_prefix=prefix, rtc_offset=jnp.array([0, 3]))
        assert len(seen) == 4
        for i, (x, t) in enumerate(seen):
            np.testing.assert_allclose(t[0], 1.0 - i / 4)  # row 0: nothing held
            np.testing.assert_array_equal(t[1, :3], 0.0)  # row 1: the committed steps are data (t = 0)
            np.testing.assert_allclose(t[1, 3:], 1.0 - i / 4)
            np.testing.assert_array_equal(x[1, :3], 5.0)  # held at the prefix before every step
        np.testing.assert_allclose(np.asarray(out)[0], -1.0)  # 4 steps of dt = 1/4 with v = 1
        np.testing.assert_array_equal(np.asarray(out)[1, :3], 5.0)
        np.testing.assert_allclose(np.asarray(out)[1, 3:], -1.0)

    def test_exact_velocity_recovers_data_and_traced_steps_equal_static(self):
        noise, a = _arrays(6)
        u = velocity_target(jnp.float32(noise), jnp.float32(a))
        x = euler_integrate(lambda x, t: u, jnp.float32(noise), 10)
        np.testing.assert_allclose(np.asarray(x), a, atol=1e-5)
        jax_v, _ = _field(2)
        static = euler_integrate(jax_v, jnp.float32(noise), 5)
        traced = jax.jit(lambda x, n: euler_integrate(jax_v, x, n))(jnp.float32(noise), jnp.int32(5))
        np.testing.assert_allclose(np.asarray(traced), np.asarray(static), atol=1e-6, rtol=1e-6)

    def test_one_compile_for_every_rtc_offset_and_step_count(self):
        """The offset and a traced step count are values, not shapes: the jitted sampler traces once."""
        jax_v, _ = _field(3)
        h = 50
        fn = jax.jit(
            chex.assert_max_traces(lambda x, p, o, n: euler_integrate(jax_v, x, n, rtc_prefix=p, rtc_offset=o), n=1)
        )
        noise = jnp.zeros((B, h, A))
        prefix = jnp.ones((B, h, A))
        outs = [fn(noise, prefix, jnp.int32(o), jnp.int32(10)) for o in (0, 10, 20, 30, 40)]
        outs.append(fn(noise, prefix, jnp.int32(20), jnp.int32(4)))
        for o, out in zip((0, 10, 20, 30, 40), outs):
            np.testing.assert_array_equal(np.asarray(out)[:, :o], 1.0)
        assert fn._cache_size() == 1

    def test_clamp_mask_and_errors(self):
        np.testing.assert_array_equal(rtc_clamp_mask(jnp.array([0, 2]), 2, 4), [[0, 0, 0, 0], [1, 1, 0, 0]])
        np.testing.assert_array_equal(rtc_clamp_mask(3, 1, 4), [[1, 1, 1, 0]])
        x = jnp.zeros((B, HZ, A))
        v = lambda x, t: x  # noqa: E731
        with pytest.raises(ValueError, match="num_steps"):
            euler_integrate(v, x, 0)
        with pytest.raises(ValueError, match="go together"):
            euler_integrate(v, x, 2, rtc_prefix=x)
        with pytest.raises(ValueError, match="go together"):
            euler_integrate(v, x, 2, rtc_offset=3)
        with unchecked():  # wrong shapes: the annotations would answer first
            with pytest.raises(ValueError, match="noise's shape"):
                euler_integrate(v, x, 2, rtc_prefix=jnp.zeros((B, HZ + 1, A)), rtc_offset=3)
            with pytest.raises(ValueError, match="B, H, A"):
                euler_integrate(v, jnp.zeros((HZ, A)), 2)


def test_guided_velocity_is_exact_at_the_ends_and_linear_between():
    """RSS's mix: gamma = 1 is the conditional velocity and gamma = 0 the null one bit for bit (written gamma v_c +
    (1 - gamma) v_u, not v_u + gamma (v_c - v_u)); between, v_u + gamma (v_c - v_u)."""
    from amc_jax.ops import guided_velocity

    v_c, v_u = (jnp.asarray(x, jnp.float32) for x in _arrays(7))
    np.testing.assert_array_equal(np.asarray(guided_velocity(v_c, v_u, 1.0)), np.asarray(v_c))
    np.testing.assert_array_equal(np.asarray(guided_velocity(v_c, v_u, 0.0)), np.asarray(v_u))
    want = np.asarray(v_u, np.float64) + 1.25 * (np.asarray(v_c, np.float64) - np.asarray(v_u, np.float64))
    np.testing.assert_allclose(np.asarray(guided_velocity(v_c, v_u, 1.25)), want, rtol=1e-5, atol=1e-6)

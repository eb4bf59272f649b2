"""Flow-matching ops (openpi convention: t=1 noise, t=0 data) against numpy and scipy."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
from absl.testing import parameterized

from amc_jax.ops import euler_step
from amc_jax.ops import interpolate
from amc_jax.ops import masked_flow_loss
from amc_jax.ops import sample_time
from amc_jax.ops import velocity_target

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
        with pytest.raises(ValueError, match="flow time"):
            interpolate(x, x, jnp.zeros((B + 1,)))
        with pytest.raises(ValueError, match="same shape"):
            interpolate(x, jnp.zeros((B, H, A + 1)), jnp.zeros(B))
        with pytest.raises(ValueError, match="does not broadcast"):
            masked_flow_loss(x, x, jnp.zeros((B, H, A + 1)))
        with pytest.raises(ValueError, match="same shape"):
            masked_flow_loss(x, jnp.zeros((B, H)))

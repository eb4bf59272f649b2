"""DCT-II basis and low-pass against scipy.fft.dct(type=2, norm='ortho')."""

import chex
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.fft
from absl.testing import parameterized

from amc_jax.ops import dct_basis
from amc_jax.ops import dct_coeffs
from amc_jax.ops import dct_lowpass


class DctTest(chex.TestCase):
    @parameterized.parameters((50, 3), (7, 7), (1, 1), (12, 4))
    def test_basis_matches_scipy(self, n, k):
        d = dct_basis(n, k)
        chex.assert_shape(d, (k, n))
        ref = scipy.fft.dct(np.eye(n), type=2, norm="ortho", axis=0)[:k]  # columns = transforms of e_n
        np.testing.assert_allclose(d, ref, atol=1e-12)
        np.testing.assert_allclose(d @ d.T, np.eye(k), atol=1e-12)

    @chex.variants(with_jit=True, without_jit=True)
    @parameterized.parameters(0, 1, -1)
    def test_coeffs_match_scipy(self, axis):
        y = np.random.default_rng(0).normal(size=(3, 50, 5))
        ref = np.moveaxis(np.moveaxis(scipy.fft.dct(y, type=2, norm="ortho", axis=axis), axis, 0)[:3], 0, axis)
        np.testing.assert_allclose(dct_coeffs(y, 3, axis=axis), ref, atol=1e-12)  # numpy path, float64
        got = self.variant(lambda x: dct_coeffs(x, 3, axis=axis))(jnp.asarray(y, jnp.float32))
        np.testing.assert_allclose(np.asarray(got), ref, atol=2e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_lowpass_matches_scipy_idct_of_truncation(self):
        y = np.random.default_rng(1).normal(size=(2, 50, 4))
        c = scipy.fft.dct(y, type=2, norm="ortho", axis=1)
        c[:, 3:] = 0.0
        ref = scipy.fft.idct(c, type=2, norm="ortho", axis=1)
        np.testing.assert_allclose(dct_lowpass(y, 3, axis=1), ref, atol=1e-12)
        got = self.variant(lambda x: dct_lowpass(x, 3, axis=1))(jnp.asarray(y, jnp.float32))
        np.testing.assert_allclose(np.asarray(got), ref, atol=2e-5)

    def test_lowpass_idempotent_and_exact_on_low_modes(self):
        rng = np.random.default_rng(2)
        y = rng.normal(size=(6, 50))
        once = dct_lowpass(y, 3)
        np.testing.assert_allclose(dct_lowpass(once, 3), once, atol=1e-12)
        low = rng.normal(size=(6, 3)) @ dct_basis(50, 3)  # signals spanned by modes 0..2
        np.testing.assert_allclose(dct_lowpass(low, 3), low, atol=1e-12)
        np.testing.assert_allclose(np.asarray(dct_lowpass(jnp.asarray(low, jnp.float32), 3)), low, atol=1e-5)
        # A mode outside the band is removed entirely.
        high = dct_basis(50, 5)[4]
        np.testing.assert_allclose(dct_lowpass(high, 3), 0.0, atol=1e-12)
        # K = N keeps everything.
        np.testing.assert_allclose(dct_lowpass(y, 50), y, atol=1e-12)

    def test_dtypes(self):
        y = jnp.ones((2, 50, 3), jnp.bfloat16)
        assert dct_lowpass(y, 3, axis=1).dtype == jnp.bfloat16
        assert dct_lowpass(np.ones((50,), np.float32), 3).dtype == np.float32
        assert dct_lowpass(np.ones((50,), np.int32), 3).dtype == np.float32

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="k must be"):
            dct_basis(50, 0)
        with pytest.raises(ValueError, match="k must be"):
            dct_lowpass(np.ones((2, 5)), 6)
        with pytest.raises(ValueError, match="out of range"):
            dct_lowpass(np.ones((2, 5)), 3, axis=2)
        with pytest.raises(ValueError, match="positive integer"):
            dct_basis(0, 1)

"""Two-Way loss, weighted-cosine (Top-2 / Top-5) loss and counterfactual hinge against float64 numpy."""

import itertools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import settings
from hypothesis import strategies as st
from scipy.special import logsumexp
from scipy.special import softmax

from amc_jax.ops import cf_hinge
from amc_jax.ops import masked_logsumexp
from amc_jax.ops import mixture_target
from amc_jax.ops import two_way_loss
from amc_jax.ops import weighted_cosine_loss
from amc_jax.typing import unchecked

M, Z = 13, 32
HYP = settings(max_examples=15, deadline=None)
_two_way = jax.jit(two_way_loss, static_argnames="tau")


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _ref_two_way(d, e, pos, tau=0.1):
    """Float64 eq. (twoway), one sample at a time with scipy's logsumexp over explicit index sets."""
    d, e = _unit(np.asarray(d, np.float64)), _unit(np.asarray(e, np.float64))
    out = []
    for i in range(d.shape[0]):
        s = e @ d[i] / tau
        p, n = np.flatnonzero(pos[i]), np.flatnonzero(~pos[i])
        if len(p) == 0 or len(n) == 0:
            out.append(0.0)
            continue
        out.append(np.logaddexp(0.0, logsumexp(-s[p]) + logsumexp(s[n])))
    return np.array(out)


def _data(seed, b=12, max_pos=3):
    rng = np.random.default_rng(seed)
    d, e = rng.normal(size=(b, Z)), rng.normal(size=(M, Z))
    pos = np.zeros((b, M), bool)
    for i in range(b):
        pos[i, rng.choice(M, size=rng.integers(1, max_pos + 1), replace=False)] = True
    return d, e, pos


class TwoWayTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_matches_float64_reference(self):
        d, e, pos = _data(0)
        pos[0] = False  # unlabeled sample
        pos[1] = True  # no negatives
        got = self.variant(two_way_loss)(jnp.float32(d), jnp.float32(e), pos)
        np.testing.assert_allclose(np.asarray(got), _ref_two_way(d, e, pos), rtol=1e-5, atol=1e-6)
        assert got[0] == 0.0 and got[1] == 0.0

    @HYP
    @given(seed=st.integers(0, 2**16), tau=st.sampled_from([0.05, 0.1, 1.0]))
    def test_matches_reference_property(self, seed, tau):
        d, e, pos = _data(seed, b=6)
        got = _two_way(jnp.float32(d), jnp.float32(e), pos, tau=tau)
        np.testing.assert_allclose(np.asarray(got), _ref_two_way(d, e, pos, tau), rtol=2e-5, atol=1e-5)

    def test_per_arm_codebooks_broadcast(self):
        # (B, 2, Z) directions against per-arm codebooks (2, M, Z), the layout of the training losses.
        rng = np.random.default_rng(1)
        d, e = rng.normal(size=(4, 2, Z)), rng.normal(size=(2, M, Z))
        pos = rng.random((4, 2, M)) < 0.2
        pos[..., 0] = True
        got = np.asarray(two_way_loss(jnp.float32(d), jnp.float32(e), pos))
        chex.assert_shape(got, (4, 2))
        for a in range(2):
            np.testing.assert_allclose(got[:, a], _ref_two_way(d[:, a], e[a], pos[:, a]), rtol=1e-5, atol=1e-6)

    def test_decreases_as_positives_align(self):
        e = np.eye(Z)[:M]  # orthonormal atoms
        pos = np.zeros((1, M), bool)
        pos[0, [2, 5]] = True
        target = _unit(e[2] + e[5])
        x = np.eye(Z)[M + 1]  # orthogonal to every atom
        alphas = np.linspace(0, 1, 11)
        ds = _unit((1 - alphas)[:, None] * x + alphas[:, None] * target)
        losses = np.asarray(two_way_loss(jnp.float32(ds), jnp.float32(e), np.repeat(pos, 11, 0)))
        assert np.all(np.diff(losses) < 0), losses
        # Gradient descent on d lowers the loss on a random codebook too.
        d0, er, posr = _data(3, b=1)
        f = jax.jit(lambda d: two_way_loss(d, jnp.float32(er), posr).sum())
        grad = jax.jit(jax.grad(f))
        d = jnp.float32(_unit(d0))
        hist = [float(f(d))]
        for _ in range(30):
            d = d - 0.01 * grad(d)
            hist.append(float(f(d)))
        assert np.all(np.diff(hist) < 0) and hist[-1] < 0.5 * hist[0], hist

    def test_invariant_to_permuting_positives(self):
        d, e, pos = _data(4, b=1, max_pos=1)
        pos[0, :] = False
        pos[0, [1, 4, 7]] = True
        base = float(two_way_loss(jnp.float32(d), jnp.float32(e), pos)[0])
        for perm in itertools.permutations([1, 4, 7]):
            e2 = e.copy()
            e2[[1, 4, 7]] = e[list(perm)]
            np.testing.assert_allclose(float(two_way_loss(jnp.float32(d), jnp.float32(e2), pos)[0]), base, rtol=1e-6)
        # Permuting all atoms together with the mask changes nothing either.
        perm = np.random.default_rng(5).permutation(M)
        np.testing.assert_allclose(
            float(two_way_loss(jnp.float32(d), jnp.float32(e[perm]), pos[:, perm])[0]), base, rtol=1e-6
        )

    def test_dual_positive_reaches_low_loss_unlike_softmax(self):
        # Orthonormal atoms; a dual label {2, 5}; d halfway between the two positives.
        e = np.eye(Z)[:M]
        pos = np.zeros((1, M), bool)
        pos[0, [2, 5]] = True
        d = _unit(e[2] + e[5])[None]
        two_way = float(two_way_loss(jnp.float32(d), jnp.float32(e), pos)[0])
        # Softmax cross-entropy with a single label must split probability between the two equally close atoms:
        # it is >= log 2 at this d for every temperature, and the best single-label d abandons the other atom.
        for tau in [0.1, 0.01]:
            logits = e @ d[0] / tau
            ce = -np.log(softmax(logits)[2])
            assert ce >= np.log(2) - 1e-9
            assert two_way < 0.05 < np.log(2)
            np.testing.assert_allclose(two_way, _ref_two_way(d, e, pos)[0], rtol=1e-5)
        # With a sharper temperature the two-way loss keeps falling toward 0 while both positives stay at 45 deg.
        assert float(two_way_loss(jnp.float32(d), jnp.float32(e), pos, tau=0.02)[0]) < 1e-6

    def test_gradients_finite_for_empty_sets(self):
        d, e, pos = _data(6, b=3)
        pos[0] = False
        pos[1] = True
        g = jax.jit(jax.grad(lambda d, e: two_way_loss(d, e, pos).sum(), argnums=(0, 1)))(
            jnp.float32(d), jnp.float32(e)
        )
        assert all(np.all(np.isfinite(np.asarray(x))) for x in g)
        assert np.all(np.asarray(g[0][:2]) == 0.0)

    def test_bad_inputs(self):
        with pytest.raises(ValueError, match="tau"):
            two_way_loss(jnp.ones((1, 4)), jnp.ones((3, 4)), jnp.ones((1, 3), bool), tau=0.0)
        with unchecked(), pytest.raises(ValueError, match="codebook"):  # the annotations would answer first
            two_way_loss(jnp.ones((1, 4)), jnp.ones((3, 5)), jnp.ones((1, 3), bool))

    def test_masked_logsumexp(self):
        x = np.random.default_rng(7).normal(size=(5, M)) * 30
        mask = np.random.default_rng(8).random((5, M)) < 0.5
        mask[0] = False
        got = np.asarray(masked_logsumexp(jnp.float32(x), mask))
        assert got[0] == -np.inf
        for i in range(1, 5):
            np.testing.assert_allclose(got[i], logsumexp(x[i][mask[i]]), rtol=1e-6)


class WeightedCosineTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_matches_float64_reference(self):
        rng = np.random.default_rng(0)
        d, e = rng.normal(size=(8, Z)), rng.normal(size=(M, Z))
        w = rng.random((8, M)) * (rng.random((8, M)) < 0.4)
        w[:, 0] += 0.1  # every sample labeled
        en = _unit(e)
        u = _unit(w @ en)
        np.testing.assert_allclose(
            np.asarray(self.variant(mixture_target)(jnp.float32(e), jnp.float32(w))), u, atol=1e-6
        )
        ref = 1 - np.sum(_unit(d) * u, -1)
        got = self.variant(weighted_cosine_loss)(jnp.float32(d), jnp.float32(e), jnp.float32(w))
        np.testing.assert_allclose(np.asarray(got), ref, atol=2e-6)

    def test_top2_top5_and_scale_invariance(self):
        e = _unit(np.random.default_rng(1).normal(size=(M, Z)))
        w2 = np.zeros(M)
        w2[[3, 8]] = [0.7, 0.3]
        u = _unit(0.7 * e[3] + 0.3 * e[8])
        assert abs(float(weighted_cosine_loss(jnp.float32(u), jnp.float32(e), jnp.float32(w2)))) < 1e-6
        w5 = np.zeros(M)
        w5[[0, 2, 4, 6, 12]] = [0.4, 0.2, 0.2, 0.1, 0.1]
        l_a = weighted_cosine_loss(jnp.float32(e[0]), jnp.float32(e), jnp.float32(w5))
        l_b = weighted_cosine_loss(jnp.float32(e[0]), jnp.float32(e), jnp.float32(10 * w5))
        np.testing.assert_allclose(float(l_a), float(l_b), rtol=1e-6)
        np.testing.assert_allclose(float(l_a), 1 - e[0] @ _unit(w5 @ e), atol=1e-6)

    def test_zero_weights_give_zero_without_nan(self):
        e = jnp.float32(np.random.default_rng(2).normal(size=(M, Z)))
        d = jnp.float32(np.random.default_rng(3).normal(size=(2, Z)))
        w = jnp.zeros((2, M)).at[1, 4].set(1.0)
        loss = weighted_cosine_loss(d, e, w)
        assert float(loss[0]) == 0.0 and float(loss[1]) > 0
        g = jax.jit(jax.grad(lambda d, e: weighted_cosine_loss(d, e, w).sum(), argnums=(0, 1)))(d, e)
        assert all(np.all(np.isfinite(np.asarray(x))) for x in g)
        assert np.all(np.asarray(g[0][0]) == 0.0)
        with unchecked(), pytest.raises(ValueError, match="atoms"):
            mixture_target(e, jnp.ones((2, M - 1)))


class CfHingeTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_values_and_gradients(self):
        lc = np.array([0.10, 0.10, 0.10, 0.10, 0.30])
        lw = np.array([0.05, 0.10, 0.1019, 0.1021, 0.50])
        got = np.asarray(self.variant(cf_hinge)(jnp.float32(lc), jnp.float32(lw)))
        np.testing.assert_allclose(got, np.maximum(2e-3 + lc - lw, 0), atol=1e-7)
        assert np.all(got[3:] == 0.0) and np.all(got[:3] > 0)
        gc, gw = self.variant(jax.grad(lambda a, b: cf_hinge(a, b).sum(), argnums=(0, 1)))(
            jnp.float32(lc), jnp.float32(lw)
        )
        np.testing.assert_array_equal(np.asarray(gc), [1, 1, 1, 0, 0])
        np.testing.assert_array_equal(np.asarray(gw), [-1, -1, -1, 0, 0])
        np.testing.assert_allclose(float(cf_hinge(0.1, 0.1, margin=0.05)), 0.05, rtol=1e-6)

"""Attention-mask algebra (brute force), RoPE and the sincos time embedding (float64 numpy references)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
import test_backbone_reference as ref

from amc_jax.nn.masks import make_attn_mask
from amc_jax.nn.masks import positions_from_mask
from amc_jax.nn.masks import suffix_attn_mask
from amc_jax.nn.posemb import apply_rope
from amc_jax.nn.posemb import posemb_sincos


@pytest.mark.parametrize("seed", range(4))
def test_make_attn_mask_matches_brute_force(seed):
    rs = np.random.RandomState(seed)
    b, s = 3, 11
    input_mask = rs.rand(b, s) > 0.25
    ar = rs.rand(b, s) > 0.6
    np.testing.assert_array_equal(np.asarray(make_attn_mask(input_mask, ar)), ref.brute_force_attn_mask(input_mask, ar))
    ar1 = rs.rand(s) > 0.6  # shared (S,) ar mask broadcasts over the batch
    np.testing.assert_array_equal(
        np.asarray(make_attn_mask(input_mask, ar1)), ref.brute_force_attn_mask(input_mask, ar1[None].repeat(b, 0))
    )


def test_pi05_layout_prefix_bidirectional_suffix_blocked():
    p, h = 6, 4
    input_mask = np.ones((1, p + h), bool)
    input_mask[0, 4] = False  # a padding prefix token
    ar = np.array([False] * p + [True] + [False] * (h - 1))
    m = np.asarray(make_attn_mask(input_mask, ar))[0]
    assert not m[:p, p:].any()  # prefix never sees the suffix
    valid = input_mask[0, :p]
    assert (m[:p, :p] == np.outer(valid, valid)).all()  # prefix: one bidirectional block over valid tokens
    assert (m[p:, :p] == valid[None]).all() and m[p:, p:].all()  # suffix: all valid prefix + itself


def test_suffix_attn_mask_equals_rows_of_joint_mask():
    rs = np.random.RandomState(0)
    b, p, h = 2, 7, 5
    pm = rs.rand(b, p) > 0.3
    sm = np.ones((b, h), bool)
    sar = np.array([True] + [False] * (h - 1))
    joint = np.asarray(make_attn_mask(np.concatenate([pm, sm], 1), np.concatenate([np.zeros(p, bool), sar])))
    np.testing.assert_array_equal(np.asarray(suffix_attn_mask(pm, sm, sar)), joint[:, p:])


def test_positions_skip_padding():
    m = np.array([[1, 1, 0, 1, 0, 1], [0, 1, 1, 1, 1, 1]], bool)
    want = np.cumsum(m, 1) - 1
    np.testing.assert_array_equal(np.asarray(positions_from_mask(m)), want)
    np.testing.assert_array_equal(np.asarray(positions_from_mask(m, jnp.array([3, 5]))), want + np.array([[3], [5]]))


def test_rope_matches_float64_reference_and_is_relative():
    rs = np.random.RandomState(0)
    x = rs.normal(size=(2, 5, 3, 16)).astype(np.float32)
    pos = rs.randint(0, 900, size=(2, 5))
    np.testing.assert_allclose(
        np.asarray(apply_rope(jnp.asarray(x), jnp.asarray(pos))), ref.rope(x.astype(np.float64), pos), atol=2e-5
    )
    # q.k depends only on the position difference
    q, k = rs.normal(size=(1, 1, 1, 16)), rs.normal(size=(1, 1, 1, 16))

    def dot(pq, pk):
        rq = apply_rope(jnp.asarray(q, jnp.float32), jnp.full((1, 1), pq))
        rk = apply_rope(jnp.asarray(k, jnp.float32), jnp.full((1, 1), pk))
        return float(jnp.sum(rq * rk))

    assert dot(10, 3) == pytest.approx(dot(107, 100), abs=1e-4)
    assert dot(0, 0) == pytest.approx(float(np.sum(q * k)), abs=1e-5)
    with pytest.raises(ValueError, match="even"):
        apply_rope(jnp.zeros((1, 1, 1, 5)), jnp.zeros((1, 1)))


def test_posemb_sincos_matches_reference():
    t = np.array([[0.0, 0.001, 0.37], [0.5, 0.999, 1.0]])
    got = np.asarray(posemb_sincos(jnp.asarray(t, jnp.float32), 64))
    # angles reach 2 pi / 4e-3 = 1571 rad, so float32 rounding of the angle alone is ~1e-4
    np.testing.assert_allclose(got, ref.sincos(t, 64), atol=3e-4)
    assert got.shape == (2, 3, 64)
    np.testing.assert_allclose(got[0, 0, :32], 0.0, atol=1e-7)  # sin half first: sin(0) = 0
    np.testing.assert_allclose(got[0, 0, 32:], 1.0, atol=1e-7)
    with pytest.raises(ValueError, match="even"):
        posemb_sincos(jnp.zeros(2), 7)

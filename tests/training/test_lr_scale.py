"""Per-group learning rates (`optim.OptimConfig.lr_scale`): the scaled group's AdamW step is exactly k times the
unscaled one (checked against a float64 numpy AdamW step), every other leaf's step is unchanged, frozen leaves stay
put, and a prefix that matches no parameter is refused naming it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amc_jax.config import load_config
from amc_jax.training import optim


def _params():
    rng = np.random.default_rng(0)
    return {
        "amc": {"codebook": jnp.asarray(rng.normal(size=(2, 13, 4)), jnp.float32),
                "queries": jnp.asarray(rng.normal(size=(4, 8)), jnp.float32)},
        "expert": {"w": jnp.asarray(rng.normal(size=(3, 3)), jnp.float32)},
    }  # fmt: skip


def _grads(params):
    rng = np.random.default_rng(1)
    return jax.tree.map(lambda p: jnp.asarray(rng.normal(size=p.shape) * 1e-3, jnp.float32), params)


def _adamw_first_step64(g, p, lr, cfg):
    """One AdamW step from zero moments in float64 (bias-corrected m = g, v = g^2), gradients below the clip."""
    g, p = np.float64(g), np.float64(p)
    return -lr * (g / (np.abs(g) + cfg.eps) + cfg.weight_decay * p)


def _updates(lr_scale, mask=None):
    params = _params()
    mask = mask or jax.tree.map(lambda _: True, params)
    cfg = optim.OptimConfig(lr_scale=lr_scale, weight_decay=1e-2)
    tx = optim.make_optimizer(1e-3, mask, cfg)
    upd, _ = tx.update(_grads(params), tx.init(params), params)
    return params, upd, cfg


def test_scaled_group_steps_k_times_the_reference():
    params, upd, cfg = _updates((("amc/codebook", 10.0),))
    grads = _grads(params)
    for path, k in ((("amc", "codebook"), 10.0), (("amc", "queries"), 1.0), (("expert", "w"), 1.0)):
        p, g, u = params, grads, upd
        for key in path:
            p, g, u = p[key], g[key], u[key]
        ref = _adamw_first_step64(g, p, 1e-3 * k, cfg)
        np.testing.assert_allclose(np.asarray(u), ref, rtol=2e-5, atol=1e-10, err_msg="/".join(path))


def test_first_matching_prefix_wins_and_group_prefix_covers_children():
    params, upd, cfg = _updates((("amc/codebook", 0.0), ("amc", 3.0)))
    _, base, _ = _updates(())
    np.testing.assert_array_equal(np.asarray(upd["amc"]["codebook"]), 0.0)
    np.testing.assert_allclose(np.asarray(upd["amc"]["queries"]), 3.0 * np.asarray(base["amc"]["queries"]), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(upd["expert"]["w"]), np.asarray(base["expert"]["w"]))


def test_frozen_leaves_stay_frozen_under_a_scale():
    params = _params()
    mask = {"amc": {"codebook": False, "queries": True}, "expert": {"w": True}}
    _, upd, _ = _updates((("amc/codebook", 10.0),), mask)
    np.testing.assert_array_equal(np.asarray(upd["amc"]["codebook"]), 0.0)
    assert np.abs(np.asarray(upd["amc"]["queries"])).max() > 0
    del params


def test_unknown_prefix_is_refused_naming_it():
    with pytest.raises(ValueError, match=r"amc/codebok.*match no parameter"):
        _updates((("amc/codebok", 10.0),))


@pytest.mark.parametrize("bad", [(("amc", -1.0),), (("", 2.0),), (("amc", float("nan")),)])
def test_bad_items_are_refused(bad):
    with pytest.raises(ValueError, match="optim.lr_scale"):
        optim.OptimConfig(lr_scale=bad)


def test_set_override_parses_pairs():
    cfg = load_config("zt.py:tiny", ["optim.lr_scale=(('amc/codebook', 10.0), ('amc/queries', 2))"])
    assert cfg.optim.lr_scale == (("amc/codebook", 10.0), ("amc/queries", 2.0))


def test_scale_holds_for_lr_scale_steps_then_base_rate():
    params = _params()
    mask = jax.tree.map(lambda _: True, params)
    grads = _grads(params)
    scaled = optim.make_optimizer(1e-3, mask, optim.OptimConfig(lr_scale=(("amc/codebook", 0.0),), lr_scale_steps=2))
    base = optim.make_optimizer(1e-3, mask, optim.OptimConfig())
    s_scaled, s_base = scaled.init(params), base.init(params)
    for step in range(4):
        u, s_scaled = scaled.update(grads, s_scaled, params)
        ub, s_base = base.update(grads, s_base, params)
        cb, cb_base = np.asarray(u["amc"]["codebook"]), np.asarray(ub["amc"]["codebook"])
        if step < 2:
            np.testing.assert_array_equal(cb, 0.0)
        else:  # the moments kept accumulating meanwhile: the same step as the unscaled optimizer's
            np.testing.assert_allclose(cb, cb_base, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(u["expert"]["w"]), np.asarray(ub["expert"]["w"]), rtol=1e-6)

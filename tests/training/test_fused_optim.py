"""The fused optimizer update (`optim.OptimConfig.fused`): clip + AdamW over one flat vector of the trainable
parameters takes the steps of a float64 numpy clip + AdamW (several steps, the clip active, a schedule, a frozen
leaf, a per-group rate) and of the per-array optimizer; its state is two flat moment vectors; FSDP is refused."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from amc_jax.config import load_config
from amc_jax.training import optim

SHAPES = {"amc": {"codebook": (2, 13, 4), "queries": (4, 8)}, "expert": {"w": (3, 3), "b": (3,)}}
MASK = {"amc": {"codebook": True, "queries": True}, "expert": {"w": True, "b": False}}


def _params():
    rng = np.random.default_rng(0)
    leaf = lambda s: jnp.asarray(rng.normal(size=s), jnp.float32)  # noqa: E731
    return jax.tree.map(leaf, SHAPES, is_leaf=lambda x: isinstance(x, tuple))


def _grads(step, params):
    """Step `step`'s gradients (a fixed draw; only the shapes of `params` are read)."""
    rng = np.random.default_rng(100 + step)
    # norms well above the clip of 1.0 on some steps, below on others
    scale = 3.0 if step % 2 == 0 else 1e-2
    return jax.tree.map(lambda p: jnp.asarray(rng.normal(size=p.shape) * scale, jnp.float32), params)


def _reference64(params, steps, lr_fn, cfg, scale):
    """clip_by_global_norm (trainable leaves only) + AdamW in float64 numpy, per leaf path."""
    flat = {k: np.float64(v) for k, v in _flat(params).items()}
    trainable = [k for k, m in _flat(MASK).items() if m]
    m = {k: np.zeros_like(flat[k]) for k in trainable}
    v = {k: np.zeros_like(flat[k]) for k in trainable}
    for t in range(steps):
        g = {k: np.float64(x) for k, x in _flat(_grads(t, params)).items()}
        norm = np.sqrt(sum(np.sum(g[k] ** 2) for k in trainable))
        c = min(1.0, cfg.clip_norm / norm)
        lr = lr_fn(t)
        for k in trainable:
            gk = g[k] * c
            m[k] = cfg.b1 * m[k] + (1 - cfg.b1) * gk
            v[k] = cfg.b2 * v[k] + (1 - cfg.b2) * gk**2
            mh, vh = m[k] / (1 - cfg.b1 ** (t + 1)), v[k] / (1 - cfg.b2 ** (t + 1))
            step = mh / (np.sqrt(vh) + cfg.eps) + cfg.weight_decay * flat[k]
            flat[k] = flat[k] - lr * scale.get(k, 1.0) * step
    return flat


def _flat(tree):
    return {"/".join(str(p.key) for p in path): x for path, x in jax.tree_util.tree_leaves_with_path(tree)}


def _run(cfg, steps, lr_fn):
    tx = optim.make_optimizer(lr_fn, MASK, cfg)
    params = _params()
    state = tx.init(params)
    update = jax.jit(tx.update)
    for t in range(steps):
        u, state = update(_grads(t, params), state, params)
        params = optax.apply_updates(params, u)
    return params, state


@pytest.mark.parametrize("lr_scale", [(), (("amc/codebook", 5.0),)])
def test_fused_update_equals_float64_adamw_and_the_per_array_update(lr_scale):
    lr_fn = optax.linear_schedule(1e-2, 2e-3, 6)
    cfg = optim.OptimConfig(weight_decay=1e-2, lr_scale=lr_scale, fused=True)
    steps = 6
    fused, state = _run(cfg, steps, lr_fn)
    plain, _ = _run(optim.OptimConfig(weight_decay=1e-2, lr_scale=lr_scale), steps, lr_fn)
    ref = _reference64(_params(), steps, lr_fn, cfg, dict(lr_scale))
    for k, x in _flat(fused).items():
        np.testing.assert_allclose(np.asarray(x), ref[k], rtol=1e-5, atol=1e-6, err_msg=k)
        np.testing.assert_allclose(np.asarray(x), np.asarray(_flat(plain)[k]), rtol=1e-6, atol=1e-7, err_msg=k)
    np.testing.assert_array_equal(np.asarray(fused["expert"]["b"]), np.asarray(_params()["expert"]["b"]))
    # the trainable moments are one flat vector each (mu, nu), holding the trainable parameters only
    n_trainable = sum(x.size for k, x in _flat(_params()).items() if _flat(MASK)[k])
    vectors = [x for x in jax.tree.leaves(state) if hasattr(x, "ndim") and x.ndim > 0]
    assert [x.shape for x in vectors] == [(n_trainable,), (n_trainable,)]


def test_fused_is_refused_with_fsdp_and_set_from_the_cli():
    assert load_config("zt.py:tiny", ["optim.fused=true"]).optim.fused
    with pytest.raises(ValueError, match=r"optim.fused.*fsdp=1"):
        load_config("zt.py:tiny", ["optim.fused=true", "fsdp=2"])

"""Remat policies (`ModelConfig.remat_policy`, `ModelOptions.remat_policy`): every policy gives the same gradients
(remat changes memory and speed, never values), and the run's option reaches the model of every route."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amc_jax.nn import Pi05
from amc_jax.nn import get_variant
from amc_jax.nn.config import REMAT_POLICIES
from amc_jax.nn.config import ModelOptions
from amc_jax.nn.pi05 import fake_observation
from amc_jax.nn.pi05 import param_shapes
from amc_jax.nn.routes import get_route
from amc_jax.typing import unchecked
from tests.nn.conftest import random_params

FAST = {"xla_backend_optimization_level": 0}


def test_policies_give_the_same_gradients():
    cfg = get_variant("tiny")
    params = random_params(param_shapes(Pi05(cfg)))
    obs = fake_observation(cfg, 2)
    actions = jax.random.normal(jax.random.key(1), (2, cfg.action_horizon, cfg.action_dim))
    grads = {}
    for policy in ("none", "save_attention", "dots_saveable"):
        model = Pi05(cfg.replace(remat_policy=policy))

        def loss(p, model=model):
            return jnp.mean(model.apply({"params": p}, jax.random.key(0), obs, actions, method="compute_loss"))

        grads[policy] = jax.jit(jax.grad(loss), compiler_options=FAST)(params)
    for policy in ("save_attention", "dots_saveable"):
        for a, b in zip(jax.tree.leaves(grads[policy]), jax.tree.leaves(grads["none"])):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6, rtol=1e-5)


def test_option_reaches_every_route():
    for route in ("amc", "plain", "forcevla"):
        model = get_route(route).build("tiny", options=ModelOptions(remat_policy="save_attention"))
        assert model.config.remat_policy == "save_attention"
        assert get_route(route).build("tiny", options=ModelOptions()).config.remat_policy == "nothing_saveable"
    assert "save_attention" in REMAT_POLICIES
    with unchecked(), pytest.raises(ValueError, match="remat_policy"):
        ModelOptions(remat_policy="everything")


def test_save_attention_keeps_the_attention_outputs():
    """Beyond nothing_saveable, save_attention keeps exactly the two experts' attention outputs, stacked per layer."""
    import collections
    import contextlib
    import io

    import jax.ad_checkpoint

    cfg = get_variant("tiny")
    params = random_params(param_shapes(Pi05(cfg)))
    obs = fake_observation(cfg, 1)
    actions = jnp.zeros((1, cfg.action_horizon, cfg.action_dim))
    saved = {}
    for policy in ("nothing_saveable", "save_attention"):
        model = Pi05(cfg.replace(remat_policy=policy))

        def loss(p, model=model):
            return jnp.mean(model.apply({"params": p}, jax.random.key(0), obs, actions, method="compute_loss"))

        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            jax.ad_checkpoint.print_saved_residuals(loss, params)
        saved[policy] = collections.Counter(line.split(" from ")[0] for line in buf.getvalue().splitlines())
    extra = saved["save_attention"] - saved["nothing_saveable"]
    s0 = cfg.prefix_len
    depth, d0, d1, h = cfg.llm.depth, cfg.llm.width, cfg.expert.width, cfg.action_horizon
    assert sorted(extra) == sorted(
        [f"f32[{depth},1,{s0},{d0}] output of scan", f"f32[{depth},1,{h},{d1}] output of scan"]
    )

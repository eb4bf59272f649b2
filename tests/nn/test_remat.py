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
    for policy in ("none", "save_attention", "dots_saveable", "offload_attention", "offload_dots"):
        model = Pi05(cfg.replace(remat_policy=policy))

        def loss(p, model=model):
            return jnp.mean(model.apply({"params": p}, jax.random.key(0), obs, actions, method="compute_loss"))

        grads[policy] = jax.jit(jax.grad(loss), compiler_options=FAST)(params)
    for policy in ("save_attention", "dots_saveable", "offload_attention", "offload_dots"):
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


def test_offload_policies_move_their_residuals_to_the_host():
    """offload_attention sends exactly the attention outputs to pinned host memory (and back for the backward
    pass); offload_dots sends more (every weight matmul); the saving policies send nothing. Read from the jaxpr of
    the gradient, so it holds on CPU, where XLA later drops the transfers."""
    import re

    cfg = get_variant("tiny")
    params = random_params(param_shapes(Pi05(cfg)))
    obs = fake_observation(cfg, 1)
    actions = jnp.zeros((1, cfg.action_horizon, cfg.action_dim))
    to_host = {}
    for policy in ("save_attention", "dots_saveable", "offload_attention", "offload_dots"):
        model = Pi05(cfg.replace(remat_policy=policy))

        def loss(p, model=model):
            return jnp.mean(model.apply({"params": p}, jax.random.key(0), obs, actions, method="compute_loss"))

        text = str(jax.make_jaxpr(jax.grad(loss))(params))
        # a residual on the host is typed with the <host> memory space in the jaxpr (f32<host>[...])
        to_host[policy] = re.findall(r"(\w+<host>\[[\d,]*\])", text)
    assert to_host["save_attention"] == [] and to_host["dots_saveable"] == []
    depth, s0, d0, d1, h = cfg.llm.depth, cfg.prefix_len, cfg.llm.width, cfg.expert.width, cfg.action_horizon
    shapes = set(to_host["offload_attention"])
    # per layer inside the scan, and stacked over the layers as the scan's residual output
    per_layer = {f"1,{s0},{d0}", f"1,{h},{d1}"}
    assert shapes == {f"f32<host>[{x}]" for x in per_layer | {f"{depth},{x}" for x in per_layer}}, shapes
    assert len(set(to_host["offload_dots"])) > len(shapes)

"""Shared fixtures of the export tests: a tiny AMCPolicy with every parameter randomized, exported once."""

from __future__ import annotations

import numpy as np
import pytest

STD = 0.1  # every leaf ~ N(0, STD): zero-initialized layers (W_o, AdaRMS, xattn out, head) carry signal too


@pytest.fixture(scope="session")
def tiny_policy():
    import jax

    from amc_jax.nn.config import get_variant
    from amc_jax.nn.policy import model_from_config
    from amc_jax.nn.policy import policy_param_shapes
    from amc_jax.paths import flatten
    from amc_jax.paths import unflatten

    model = model_from_config(get_variant("tiny", dtype="float32"))
    shapes = flatten(policy_param_shapes(model))
    rng = np.random.default_rng(0)
    flat = {k: (STD * rng.standard_normal(s.shape)).astype(np.float32) for k, s in shapes.items()}
    params = jax.tree.map(jax.numpy.asarray, unflatten(flat))
    return model, params, flat


@pytest.fixture(scope="session")
def exported(tiny_policy, tmp_path_factory):
    from amc_jax.export import export

    model, params, _ = tiny_policy
    out = tmp_path_factory.mktemp("export")
    summary = export(
        params,
        out,
        model_config=model.config,
        amc_config=model.amc_config,
        force_config=model.force_config,
        norm_stats={"norm_stats": {"state": {"mean": [0.0]}}},
    )
    return out, summary

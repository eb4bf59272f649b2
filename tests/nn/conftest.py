"""Shared helpers for the network tests (and the eval tests that build plain backbones)."""

import jax.numpy as jnp
import numpy as np

from amc_jax.paths import flatten
from amc_jax.paths import unflatten


def random_params(shapes, seed=0):
    """Random values for every leaf from the shape tree (no init compile): std 1/sqrt(fan-in axis), <= 0.2."""
    rs = np.random.RandomState(seed)
    flat = flatten(shapes)
    out = {}
    for k in sorted(flat):
        shp = flat[k].shape
        std = 0.1 if len(shp) < 2 else min(0.2, 1 / np.sqrt(shp[-2]))
        out[k] = jnp.asarray(rs.normal(0, std, shp), flat[k].dtype)
    return unflatten(out)

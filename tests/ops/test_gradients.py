"""Gradients of the ops against float64 central finite differences (jax.test_util.check_grads).

Checked away from the points where the functions are not differentiable (angle 0 / pi, hinge kinks); the behaviour
at those points (finite, zero or the analytic limit) is tested next to each op.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from amc_jax import ops

Z = 8
_update = jax.jit(lambda b, r: ops.spherical_update(b, r, math.pi / 4))  # shared: compiled once for all scales


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


def _rand(seed, *shape):
    return jnp.asarray(np.random.default_rng(seed).normal(size=shape))


def _unit(x):
    return x / jnp.linalg.norm(x, axis=-1, keepdims=True)


@pytest.mark.parametrize("scale", [1e-5, 0.3, 3.0])  # 1e-5: the Taylor branch
def test_spherical_update_grads(scale):
    b, r = _unit(_rand(0, 2, Z)), _rand(1, 2, Z) * scale
    check_grads(
        lambda b, r: ops.spherical_update(b, r, math.pi / 4),
        (b, r),
        order=1,
        modes=["fwd", "rev"],
        eps=1e-7 * max(scale, 1e-2),
    )


def test_tangent_basis_grads():
    d, seeds = _rand(2, 2, Z), _rand(3, 3, Z)
    check_grads(jax.jit(ops.tangent_basis), (d, seeds), order=1, modes=["rev"], eps=1e-6)


def test_angle_hinge_and_losses_grads():
    a, b = _rand(4, 3, Z), _rand(5, 3, Z)
    check_grads(jax.jit(ops.geodesic_angle), (a, b), order=1, modes=["rev"], eps=1e-6)
    # Random vectors in 8-D are typically 60..120 deg apart: outside the 20 deg cone, away from the kink.
    check_grads(jax.jit(ops.free_cone_hinge), (a, b), order=1, modes=["rev"], eps=1e-6)
    e = _rand(6, 13, Z)
    pos = np.zeros((3, 13), bool)
    pos[0, 1] = pos[1, [2, 3]] = pos[2, [0, 5, 9]] = True
    check_grads(jax.jit(lambda d, e: ops.two_way_loss(d, e, pos)), (a, e), order=1, modes=["rev"], eps=1e-6)
    w = jnp.asarray(np.abs(np.random.default_rng(7).normal(size=(3, 13))))
    check_grads(jax.jit(ops.weighted_cosine_loss), (a, e, w), order=1, modes=["rev"], eps=1e-6)


def test_so3_and_flow_grads():
    w = _rand(8, 4, 3)
    check_grads(jax.jit(ops.so3_exp), (w,), order=1, modes=["fwd", "rev"], eps=1e-6)
    check_grads(jax.jit(ops.so3_exp), (w * 1e-4,), order=1, modes=["rev"], eps=1e-9)  # Taylor branch
    r = ops.so3_exp(w * 0.5)
    check_grads(jax.jit(ops.so3_log), (r,), order=1, modes=["rev"], eps=1e-6)
    v, u = _rand(9, 2, 3, 4), _rand(10, 2, 3, 4)
    mask = jnp.asarray(np.random.default_rng(11).random((2, 3, 4)) < 0.5, jnp.float64)
    check_grads(jax.jit(lambda v: ops.masked_flow_loss(v, u, mask)), (v,), order=1, modes=["rev"], eps=1e-6)

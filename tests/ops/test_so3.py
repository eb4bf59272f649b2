"""so3_exp / so3_log against scipy's Rotation, including angles at and within 1e-6 of pi."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from amc_jax.ops import hat
from amc_jax.ops import so3_exp
from amc_jax.ops import so3_log
from amc_jax.ops import vee
from amc_jax.typing import unchecked

N = 200


def _axes(n, seed):
    ax = np.random.default_rng(seed).normal(size=(n, 3))
    return ax / np.linalg.norm(ax, axis=-1, keepdims=True)


class So3Test(chex.TestCase):
    # Every batch below has N rotations, so the eager (without_jit) variants reuse compiled primitives.
    @chex.variants(with_jit=True, without_jit=True)
    def test_log_matches_scipy_random(self):
        rot = Rotation.random(N, random_state=0)
        got = self.variant(so3_log)(jnp.asarray(rot.as_matrix(), jnp.float32))
        np.testing.assert_allclose(np.asarray(got), rot.as_rotvec(), atol=2e-6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_log_near_pi_matches_scipy(self):
        gaps = np.repeat([1e-6, 1e-5, 1e-3, 0.1], N // 4)
        ang = np.pi - gaps
        mats = Rotation.from_rotvec(_axes(N, 1) * ang[:, None]).as_matrix()
        got = np.asarray(self.variant(so3_log)(jnp.asarray(mats, jnp.float32)))
        ref = Rotation.from_matrix(mats).as_rotvec()
        # Within ~1e-5 of pi the float32 matrix no longer fixes which of +-axis has w >= 0; both are the same
        # rotation, so accept either sign there, and require the exact scipy answer further away.
        err = np.abs(got - ref).max(-1)
        near = gaps < 1e-4
        err[near] = np.minimum(err[near], np.abs(got + ref).max(-1)[near])
        assert err.max() < 5e-6, err.max()
        np.testing.assert_allclose(np.linalg.norm(got, axis=-1), ang, atol=3e-6)

    def test_log_near_pi_float64_sign_matches_scipy(self):
        # In float64 the hemisphere (w = cos(angle / 2) ~ 5e-7 > 0) is resolved: the exact scipy sign is required.
        gaps = np.repeat([1e-6, 1e-5, 1e-3], 20)
        mats = Rotation.from_rotvec(_axes(60, 7) * (np.pi - gaps)[:, None]).as_matrix()
        with jax.enable_x64(True):
            got = np.asarray(jax.jit(so3_log)(jnp.asarray(mats)))
        np.testing.assert_allclose(got, Rotation.from_matrix(mats).as_rotvec(), atol=1e-9)

    @chex.variants(with_jit=True, without_jit=True)
    def test_log_exact_pi_and_identity(self):
        mats = np.stack([Rotation.from_rotvec(a * np.pi).as_matrix() for a in np.eye(3)] + [np.eye(3)])
        got = np.asarray(self.variant(so3_log)(jnp.asarray(mats, jnp.float32)))
        assert np.all(np.isfinite(got))
        np.testing.assert_allclose(np.abs(got[:3]), np.pi * np.eye(3), atol=1e-6)
        np.testing.assert_allclose(got[3], 0.0, atol=0)

    @chex.variants(with_jit=True)  # gradient-heavy: eager dispatch is slow, same math
    def test_gradients_finite_at_singular_points(self):
        f = self.variant(jax.grad(lambda m: jnp.sum(so3_log(m) * jnp.array([1.0, 2.0, 3.0]))))
        for m in [
            np.eye(3),
            Rotation.from_rotvec([np.pi, 0, 0]).as_matrix(),
            Rotation.from_rotvec([0, 0, 1e-7]).as_matrix(),
        ]:
            g = np.asarray(f(jnp.asarray(m, jnp.float32)))
            assert np.all(np.isfinite(g)), g
        # Near the identity log(R) ~ vee(R), so the gradient there is the vee adjoint.
        g = np.asarray(f(jnp.eye(3)))
        np.testing.assert_allclose(
            g, np.asarray(jax.grad(lambda m: jnp.sum(vee(m) * jnp.array([1.0, 2.0, 3.0])))(jnp.eye(3))), atol=1e-6
        )
        ge = self.variant(jax.jacfwd(so3_exp))(jnp.zeros(3))
        assert np.all(np.isfinite(np.asarray(ge)))
        # d exp(w)/dw at 0 is hat(e_i).
        np.testing.assert_allclose(np.moveaxis(np.asarray(ge), -1, 0), np.asarray(hat(jnp.eye(3))), atol=1e-7)

    @chex.variants(with_jit=True, without_jit=True)
    def test_exp_matches_scipy_and_round_trips(self):
        ang = np.repeat([0.0, 1e-8, 1e-4, 1e-3, 0.5, 2.0, 3.0, np.pi - 1e-3], N // 8)
        w = _axes(N, 2) * ang[:, None]
        r = np.asarray(self.variant(so3_exp)(jnp.asarray(w, jnp.float32)))
        np.testing.assert_allclose(r, Rotation.from_rotvec(w).as_matrix(), atol=1e-6)
        back = np.asarray(self.variant(so3_log)(jnp.asarray(r)))
        np.testing.assert_allclose(back, w, atol=3e-6)

    def test_batched_shapes_and_bad_shapes(self):
        w = jnp.asarray(Rotation.random(6, random_state=3).as_rotvec().reshape(2, 3, 3), jnp.float32)
        chex.assert_shape(so3_exp(w), (2, 3, 3, 3))
        chex.assert_shape(so3_log(so3_exp(w)), (2, 3, 3))
        with unchecked(), pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):  # the annotations would answer first
            so3_exp(jnp.zeros((4, 2)))
        with unchecked(), pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
            so3_log(jnp.zeros((4, 3)))

    def test_hat_vee(self):
        w, v = _axes(10, 4), _axes(10, 5)
        np.testing.assert_allclose(np.einsum("nij,nj->ni", np.asarray(hat(w)), v), np.cross(w, v), atol=1e-6)
        np.testing.assert_allclose(np.asarray(vee(hat(w))), w, atol=1e-7)

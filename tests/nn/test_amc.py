"""Tests of amc_jax.nn.amc: query mask, heads, z_M, tangent basis, arm tokens, arm isolation (float64 references)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amc_jax import atoms
from amc_jax.nn import amc as amc_mod
from amc_jax.nn.amc import AMC
from amc_jax.nn.amc import AMCConfig
from amc_jax.nn.amc import query_attention_mask
from amc_jax.typing import unchecked

D = 24
CFG = AMCConfig.tiny()
_jit = lambda f: jax.jit(f, compiler_options={"xla_backend_optimization_level": 0})  # noqa: E731


@pytest.fixture(scope="module")
def model_and_params():
    m = AMC(CFG, D, dtype="float32")
    h = jax.random.normal(jax.random.key(0), (3, 4, D))
    params = _jit(lambda k: m.init(k, h))(jax.random.key(1))
    return m, params


_COORDS = {}


def _coords(m, params, h, d_override=None):
    """Jitted AMC.coordinates (one compile per call signature for the whole module)."""
    key = d_override is None
    if key not in _COORDS:
        _COORDS[key] = _jit(lambda p, h, d: m.apply(p, h, d, method=AMC.coordinates))
    return _COORDS[key](params, h, d_override)


def nearest_atom(d, codebook):
    """Index of the nearest code (max cosine) per arm, (B, 2): the nearest-code readout of a direction."""
    sims = jnp.einsum("baz,amz->bam", d / jnp.linalg.norm(d, axis=-1, keepdims=True), codebook)
    return jnp.argmax(sims, axis=-1)


def _brute_mask(prefix_mask, mode):
    b, s = prefix_mask.shape
    out = np.zeros((b, s + 4, s + 4), bool)
    for bi in range(b):
        for i in range(s + 4):
            for j in range(s + 4):
                if i < s:  # prefix row: valid-valid only, never a query
                    out[bi, i, j] = j < s and prefix_mask[bi, i] and prefix_mask[bi, j]
                elif j < s:  # query reads valid prefix
                    out[bi, i, j] = prefix_mask[bi, j]
                else:
                    qi, qj = i - s, j - s
                    same = qi // 2 == qj // 2
                    out[bi, i, j] = same and (mode == "bidirectional" or qj <= qi)
    return out


@pytest.mark.parametrize("mode", ["causal", "bidirectional"])
def test_query_mask_matches_brute_force(mode):
    rng = np.random.default_rng(0)
    pm = rng.random((3, 7)) > 0.3
    got = np.asarray(query_attention_mask(jnp.asarray(pm), mode))
    np.testing.assert_array_equal(got, _brute_mask(pm, mode))


def test_query_mask_bad_mode():
    with unchecked(), pytest.raises(ValueError, match="causal"):  # the Literal annotation would answer first
        query_attention_mask(jnp.ones((1, 3), bool), "full")


def _np_params(params):
    return jax.tree.map(lambda x: np.asarray(x, np.float64), params["params"])


def _np_tangent_basis(d, seeds):
    """QR of [d, seeds] with a positive R diagonal, minus the first column (float64)."""
    q, r = np.linalg.qr(np.concatenate([d[:, None], seeds.T], axis=1))
    q = q * np.sign(np.diag(r))[None, :]
    return q[:, 1:].T


def _np_spherical_update(b, r, theta_max):
    b = b / np.linalg.norm(b)
    rp = r - (r @ b) * b
    n = np.linalg.norm(rp)
    if n == 0:
        return b
    th = theta_max * np.tanh(n / theta_max)
    s = np.cos(th) * b + np.sin(th) * rp / n
    return s / np.linalg.norm(s)


def test_coordinates_match_float64_reference(model_and_params):
    m, params = model_and_params
    h = jax.random.normal(jax.random.key(5), (3, 4, D))
    co = _coords(m, params, h)
    p = _np_params(params)
    hn = np.asarray(h, np.float64)
    for b in range(3):
        for a in range(2):
            hd, hc = hn[b, 2 * a], hn[b, 2 * a + 1]  # Q1/Q3 direction, Q2/Q4 detail
            y = (hd @ p["dir_fc1"]["kernel"][a] + p["dir_fc1"]["bias"][a]) @ p["dir_fc2"]["kernel"][a]
            y = y + p["dir_fc2"]["bias"][a]
            d = y / np.linalg.norm(y)
            c = np.tanh(hc @ p["detail"]["kernel"][a] + p["detail"]["bias"][a])
            basis = _np_tangent_basis(d, p["tangent_seeds"][a])
            r = CFG.detail_scale * (c @ basis)
            z = _np_spherical_update(d, r, CFG.theta_max)
            np.testing.assert_allclose(co.d[b, a], d, atol=2e-5)
            np.testing.assert_allclose(co.c[b, a], c, atol=2e-5)
            np.testing.assert_allclose(co.basis[b, a], basis, atol=2e-4)
            np.testing.assert_allclose(co.r[b, a], r, atol=2e-4)
            np.testing.assert_allclose(co.z_M[b, a], z, atol=2e-5)


def test_coordinates_geometry(model_and_params):
    m, params = model_and_params
    # Large hidden states saturate tanh: |r| reaches 0.5 * sqrt(4) = 1 rad > pi/4, so the cap must bind.
    h = 50.0 * jax.random.normal(jax.random.key(7), (16, 4, D))
    co = _coords(m, params, h)
    np.testing.assert_allclose(np.linalg.norm(co.d, axis=-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(co.z_M, axis=-1), 1.0, atol=1e-5)
    assert np.all(np.abs(co.c) <= 1.0)
    gram = np.einsum("bakz,balz->bakl", co.basis, co.basis)
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(4), gram.shape), atol=1e-5)
    np.testing.assert_allclose(np.einsum("bakz,baz->bak", co.basis, co.d), 0.0, atol=1e-5)
    ang = np.arccos(np.clip(np.sum(np.asarray(co.z_M, np.float64) * np.asarray(co.d), -1), -1, 1))
    assert ang.max() < math.pi / 4
    assert ang.max() > math.radians(30)  # the detail path really rotates


def test_d_override_is_used_and_normalized(model_and_params):
    m, params = model_and_params
    h = jax.random.normal(jax.random.key(2), (2, 4, D))
    cb = m.apply(params, method=AMC.codebook)
    target = 3.0 * jnp.stack([cb[0, 4], cb[1, 12]])[None].repeat(2, 0)  # +z right, hold left, unnormalized
    co = _coords(m, params, h, target)
    np.testing.assert_allclose(co.d, target / 3.0, atol=1e-6)
    with unchecked(), pytest.raises(ValueError, match="d_override"):
        m.apply(params, h, target[:, :1], method=AMC.coordinates)


def test_codebook_normalized_and_named(model_and_params):
    m, params = model_and_params
    assert params["params"]["codebook"].shape == (2, atoms.NUM_ATOMS, CFG.latent_dim)
    cb = m.apply(params, method=AMC.codebook)
    np.testing.assert_allclose(np.linalg.norm(cb, axis=-1), 1.0, atol=1e-6)
    assert amc_mod.ATOM_NAMES == atoms.ATOM_NAMES and amc_mod.ARMS == ("right", "left")
    np.testing.assert_array_equal(amc_mod.OPPOSITE, atoms.OPPOSITE)
    # nearest_atom recovers the code a direction was built from
    d = cb[:, [3, 7]].transpose(1, 0, 2)  # (B=2, arms, Z): right gets -y / -rx, left too
    np.testing.assert_array_equal(nearest_atom(d, cb), [[3, 3], [7, 7]])


def test_arm_isolation_in_heads(model_and_params):
    m, params = model_and_params
    h = jax.random.normal(jax.random.key(3), (2, 4, D))
    base = _coords(m, params, h)
    # perturb the left arm everywhere: its hidden states (Q3, Q4) and every left-arm (index 1) head parameter
    h2 = h.at[:, 2:].add(5.0)
    p2 = jax.tree.map(lambda x: x, params)
    for name in ("dir_fc1", "dir_fc2", "detail"):
        p2["params"][name] = {k: v.at[1].add(1.0) for k, v in params["params"][name].items()}
    p2["params"]["tangent_seeds"] = params["params"]["tangent_seeds"].at[1].add(1.0)
    pert = _coords(m, p2, h2)
    for f in ("d", "c", "basis", "r", "z_M"):
        np.testing.assert_array_equal(getattr(pert, f)[:, 0], getattr(base, f)[:, 0])
        assert not np.allclose(getattr(pert, f)[:, 1], getattr(base, f)[:, 1])


def test_arm_tokens(model_and_params):
    m, params = model_and_params
    z = jax.random.normal(jax.random.key(4), (3, 2, CFG.latent_dim))
    tok = m.apply(params, z, method=AMC.arm_tokens)
    assert tok.shape == (3, 2, CFG.latent_dim)
    # per-token LayerNorm (scale 1, bias 0 at init): zero mean, unit variance per token
    np.testing.assert_allclose(np.mean(tok, -1), 0.0, atol=1e-5)
    np.testing.assert_allclose(np.var(tok, -1), 1.0, atol=1e-3)
    # the arm-type embedding makes the order matter: the same latent on both arms gives different tokens
    same = jnp.repeat(z[:, :1], 2, axis=1)
    t2 = m.apply(params, same, method=AMC.arm_tokens)
    assert not np.allclose(t2[:, 0], t2[:, 1])
    with unchecked(), pytest.raises(ValueError, match="right, left"):
        m.apply(params, z[:, :1], method=AMC.arm_tokens)


def test_config_validation():
    with pytest.raises(ValueError, match="num_atoms"):
        AMCConfig(num_atoms=12)
    with pytest.raises(ValueError, match="theta_max"):
        AMCConfig(theta_max=4.0)
    with unchecked(), pytest.raises(ValueError, match="query_mask"):
        AMCConfig(query_mask="full")
    with pytest.raises(KeyError, match="known"):
        amc_mod.get_amc_variant("huge")
    assert amc_mod.get_amc_variant("paper").latent_dim == 512


def test_query_hidden_shape_checked(model_and_params):
    m, params = model_and_params
    with unchecked(), pytest.raises(ValueError, match="query_hidden"):
        m.apply(params, jnp.zeros((2, 3, D)), method=AMC.coordinates)

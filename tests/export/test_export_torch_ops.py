"""amc_torch.ops against independent float64 numpy references (the formulas, not the JAX code)."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from amc_torch import ops  # noqa: E402

pytestmark = pytest.mark.torch


def _angle(a, b):
    a, b = a / np.linalg.norm(a, axis=-1, keepdims=True), b / np.linalg.norm(b, axis=-1, keepdims=True)
    return 2 * np.arctan2(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1))


@pytest.mark.parametrize("scale", [1e-5, 0.1, 1.0, 30.0])
def test_spherical_update_angle_and_plane(scale):
    """Eq. (spherical-update): angle(b, S) = theta_max tanh(|r_perp| / theta_max); S in span(b, r_perp)."""
    rng = np.random.default_rng(0)
    b = rng.standard_normal((16, 9))
    b /= np.linalg.norm(b, axis=-1, keepdims=True)
    r = scale * rng.standard_normal((16, 9))
    tmax = math.pi / 4
    s = ops.spherical_update(torch.from_numpy(b), torch.from_numpy(r), tmax).numpy()
    r_perp = r - np.sum(r * b, -1, keepdims=True) * b
    want = tmax * np.tanh(np.linalg.norm(r_perp, axis=-1) / tmax)
    np.testing.assert_allclose(_angle(b, s), want, rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(s, axis=-1), 1.0, atol=1e-12)
    resid = s - np.sum(s * b, -1, keepdims=True) * b  # the tangent part of S points along r_perp
    cos = np.sum(resid * r_perp, -1) / (np.linalg.norm(resid, axis=-1) * np.linalg.norm(r_perp, axis=-1))
    np.testing.assert_allclose(cos, 1.0, atol=1e-6)
    radial = ops.spherical_update(torch.from_numpy(b), torch.from_numpy(r + 3.0 * b), tmax).numpy()
    np.testing.assert_allclose(radial, s, atol=1e-12)


def test_spherical_update_rejects_bad_cap():
    with pytest.raises(ValueError, match="theta_max"):
        ops.spherical_update(torch.ones(3), torch.ones(3), 4.0)


def test_tangent_basis_is_qr():
    """Rows = columns 2.. of the thin QR of [d, s_1..s_K] with a positive diagonal (numpy float64 QR)."""
    rng = np.random.default_rng(1)
    d, seeds = rng.standard_normal((5, 12)), rng.standard_normal((5, 4, 12))
    got = ops.tangent_basis(torch.from_numpy(d), torch.from_numpy(seeds)).numpy()
    for i in range(5):
        q, r = np.linalg.qr(np.concatenate([d[i][:, None], seeds[i].T], axis=1))
        q = q * np.sign(np.diag(r))[None]
        np.testing.assert_allclose(got[i], q[:, 1:].T, atol=1e-10)


def test_tangent_basis_degenerate_seed_falls_back():
    d = torch.tensor([[1.0, 0, 0, 0, 0, 0]])
    seeds = torch.stack([d[0] * 2.0, torch.tensor([0, 1.0, 0, 0, 0, 0]), torch.zeros(6)])  # parallel, fine, zero
    basis = ops.tangent_basis(d, seeds).double().numpy()[0]
    np.testing.assert_allclose(basis @ basis.T, np.eye(3), atol=1e-6)
    np.testing.assert_allclose(basis @ d.double().numpy()[0], 0.0, atol=1e-6)
    with pytest.raises(ValueError, match="at most"):
        ops.tangent_basis(torch.ones(1, 3), torch.ones(3, 3))


def test_rope_matches_rotation_formula():
    """Pair k rotates by pos / 10000^(2k/Hd) (split halves); hence q.k depends on the position difference only."""
    rng = np.random.default_rng(2)
    x = rng.standard_normal((1, 3, 2, 8))
    pos = np.array([[0, 5, 17]])
    got = ops.apply_rope(torch.from_numpy(x).float(), torch.from_numpy(pos)).double().numpy()
    theta = pos[..., None, None] / 10_000.0 ** (2 * np.arange(4) / 8)
    x1, x2 = x[..., :4], x[..., 4:]
    want = np.concatenate([x1 * np.cos(theta) - x2 * np.sin(theta), x2 * np.cos(theta) + x1 * np.sin(theta)], -1)
    np.testing.assert_allclose(got, want, atol=1e-5)
    q, k = torch.randn(1, 1, 1, 8), torch.randn(1, 1, 1, 8)
    dots = [
        float((ops.apply_rope(q, torch.tensor([[m + 3]])) * ops.apply_rope(k, torch.tensor([[m]]))).sum())
        for m in (0, 4, 11)
    ]
    np.testing.assert_allclose(dots, dots[0], rtol=1e-5)


def test_sincos_and_phase_embeddings():
    t = np.array([0.0, 0.3, 1.0])
    got = ops.posemb_sincos(torch.from_numpy(t), 8).double().numpy()
    period = 4e-3 * (4.0 / 4e-3) ** (np.arange(4) / 3)
    ang = t[:, None] * 2 * np.pi / period
    np.testing.assert_allclose(got, np.concatenate([np.sin(ang), np.cos(ang)], -1), atol=2e-4)  # float32 angles
    i = np.array([0, 10, 40])
    got = ops.phase_embedding(torch.from_numpy(i), 8, 50).double().numpy()
    ang = i[:, None] * 2 * np.pi / (200.0 ** (np.arange(4) / 3))
    np.testing.assert_allclose(
        got, np.concatenate([np.sin(ang), np.cos(ang)], -1), atol=1e-4
    )  # float32 angles up to 250 rad
    with pytest.raises(ValueError, match="even"):
        ops.posemb_sincos(torch.zeros(2), 7)

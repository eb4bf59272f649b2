"""Latent analysis on the tiny model with fake labeled batches: per-arm report against the metric functions applied
by hand, hidden-state RMS change (zero for an identical z, positive when removed / shuffled), t-SNE PNGs written."""

import jax
import numpy as np
import pytest

from amc_jax.data.loader import DataConfig
from amc_jax.data.loader import FakeSource
from amc_jax.eval import latent as lt
from amc_jax.eval import metrics as M
from amc_jax.eval.policy import InferenceConfig
from amc_jax.eval.policy import InferencePolicy
from tests.eval.conftest import FAST


def _batches(n_batches, b=4, seed=0):
    cfg = DataConfig(fake=True, image_size=(32, 32), max_token_len=96)
    src = FakeSource(cfg, seed=seed, vocab_size=512)
    out = []
    for k in range(n_batches):
        ex = [src[k * b + i] for i in range(b)]
        out.append({key: ({c: np.stack([e[key][c] for e in ex]) for c in ex[0][key]} if isinstance(ex[0][key], dict)
                          else np.stack([e[key] for e in ex])) for key in ex[0]})  # fmt: skip
    return out


@pytest.fixture(scope="module")
def policy(tiny):
    model, params, stats, tok = tiny
    return InferencePolicy(model, params, stats, tok, InferenceConfig(num_steps=2), compiler_options=FAST)


def test_report_matches_metrics():
    rng = np.random.default_rng(0)
    cb = rng.normal(size=(2, 13, 8))
    cb /= np.linalg.norm(cb, axis=-1, keepdims=True)
    kind = np.array([[1, 2], [1, 1], [2, 0], [2, 2], [3, 4]])
    w = np.zeros((5, 2, 13))
    w[0, 0, 3] = w[1, 0, 5] = w[1, 1, 0] = 1
    w[0, 1, [1, 4]] = [0.7, 0.3]
    w[2, 0, [2, 6]] = [0.4, 0.6]
    w[3, 0, [0, 8]] = [0.5, 0.5]
    w[3, 1, [9, 2]] = [0.9, 0.1]
    d = rng.normal(size=(5, 2, 8))
    rep = lt.latent_report(d, kind, w, cb)
    r = rep["right"]
    assert r["n_single"] == 2 and r["n_dual"] == 2
    assert r["nearest_code_acc"] == M.nearest_code_accuracy(d[[0, 1], 0], cb[0], np.array([3, 5]))
    tgt = np.stack([0.4 * cb[0, 2] + 0.6 * cb[0, 6], 0.5 * cb[0, 0] + 0.5 * cb[0, 8]])
    assert r["dual_angle_deg"] == pytest.approx(np.mean(M.angles_deg(d[[2, 3], 0], tgt)))
    assert r["top2_acc"] == M.top2_accuracy(d[[2, 3], 0], cb[0], np.array([[6, 2], [0, 8]]))
    # a direction exactly on its dual target: angle 0, top-2 = the two atoms
    d2 = d.copy()
    d2[0, 1] = 0.7 * cb[1, 1] + 0.3 * cb[1, 4]
    t3 = 0.9 * cb[1, 9] + 0.1 * cb[1, 2]
    want = M.angles_deg(d[3:4, 1], t3[None])[0] / 2  # row 0 contributes exactly 0 degrees
    assert lt.latent_report(d2, kind, w, cb)["left"]["dual_angle_deg"] == pytest.approx(want, abs=1e-5)
    assert rep["left"]["codebook_separation_deg"] == pytest.approx(M.codebook_separation_deg(cb[1]))


@pytest.mark.slow
def test_run_latent_outputs(policy, tmp_path):
    batches = _batches(3)
    res = lt.run_latent(policy, batches, tmp_path, rms_batches=batches[:1])
    assert res["n"] == 12
    for f in ("latent.md", "latent.json", "tsne_right.png", "tsne_left.png"):
        assert (tmp_path / f).stat().st_size > 100
    assert res["hidden_rms"]["removed_pct"] > 0 and res["hidden_rms"]["shuffled_pct"] > 0
    # d_M on the sphere, codebooks normalized
    data = lt.collect(policy, batches)
    np.testing.assert_allclose(np.linalg.norm(data["d"], axis=-1), 1.0, atol=1e-5)
    assert data["d"].shape == (12, 2, policy.model.config.amc_latent_dim)
    with pytest.raises(ValueError, match="at least 2"):
        one = {k: ({c: x[:1] for c, x in v.items()} if isinstance(v, dict) else v[:1]) for k, v in batches[0].items()}
        lt.hidden_rms_change(policy, one, jax.random.key(0))


def test_latent_and_force_protocols_refuse_baselines(tmp_path):
    """Called directly (not through the CLI), both protocols name the problem instead of failing inside jit."""
    from amc_jax.eval.force_ablation import run_force_ablation
    from amc_jax.eval.latent import run_latent
    from amc_jax.eval.policy import InferencePolicy

    class Baseline:
        route = "plain"
        require_amc = InferencePolicy.require_amc

    with pytest.raises(ValueError, match="latent analysis needs the AMC latent z_M.*route 'plain'"):
        run_latent(Baseline(), [], tmp_path)
    with pytest.raises(ValueError, match="force-route ablation needs the AMC latent z_M.*route 'plain'"):
        run_force_ablation(Baseline(), None, [], tmp_path)

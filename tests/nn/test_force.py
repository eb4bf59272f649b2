"""Tests of amc_jax.nn.force: validity masks, encoder causality / end alignment, eq. (force) vs a float64 reference,
the 45-degree cap for any history (extreme, huge, NaN), zero-init identity and non-accumulation."""

import inspect
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amc_jax.nn import force as F
from amc_jax.nn.force import ForceConfig
from amc_jax.nn.force import ForceRoute
from amc_jax.typing import unchecked

CFG = ForceConfig.tiny()
B = 5
_jit = lambda f: jax.jit(f, compiler_options={"xla_backend_optimization_level": 0})  # noqa: E731


def _unit(x):
    return x / jnp.linalg.norm(x, axis=-1, keepdims=True)


def _inputs(key, scale=1.0, offsets=(0, 10, 20, 30, 40)):
    k1, k2, k3 = jax.random.split(key, 3)
    z_m = _unit(jax.random.normal(k1, (B, 2, CFG.latent_dim)))
    slow = scale * jax.random.normal(k2, (B, 2, CFG.slow_samples, CFG.channels))
    fast = scale * jax.random.normal(k3, (B, 2, CFG.fast_samples, CFG.channels))
    off = jnp.asarray(offsets, jnp.int32)
    valid = jnp.broadcast_to(F.fast_valid_mask(off)[:, None], (B, 2, CFG.fast_samples))
    return z_m, slow, fast, valid, off


@pytest.fixture(scope="module")
def route():
    m = ForceRoute(CFG)
    params = _jit(lambda k: m.init(k, *_inputs(jax.random.key(0))))(jax.random.key(1))
    correct = _jit(lambda p, *a: m.apply(p, *a, method=ForceRoute.correct))
    return m, params, correct


def _loud(params, scale=30.0):
    """Params with a large random W_o, so z_F is big and the 45-degree cap binds."""
    p = jax.tree.map(lambda x: x, params)
    w = p["params"]["adapter"]["w_o"]
    p["params"]["adapter"]["w_o"] = {"kernel": scale * jax.random.normal(jax.random.key(9), w["kernel"].shape),
                                     "bias": w["bias"]}  # fmt: skip
    return p


def test_fast_valid_mask_brute_force():
    offs = np.arange(0, 51)
    got = np.asarray(F.fast_valid_mask(jnp.asarray(offs)))
    for i, row in zip(offs, got):
        n = min(4 * i, 40)
        np.testing.assert_array_equal(row, [j >= 40 - n for j in range(40)])


def test_phase_embedding_reference():
    off = np.array([0, 10, 40])
    got = np.asarray(F.phase_embedding(jnp.asarray(off), 16, 50))
    period = (200.0) ** np.linspace(0, 1, 8)
    ang = off[:, None] * 2 * np.pi / period
    np.testing.assert_allclose(got, np.concatenate([np.sin(ang), np.cos(ang)], -1), atol=5e-5)


def test_zero_init_identity(route):
    m, params, correct = route
    z_m, slow, fast, valid, off = _inputs(jax.random.key(2))
    z_f, z_exec = correct(params, z_m, slow, fast, valid, off)
    np.testing.assert_array_equal(z_f, 0.0)
    np.testing.assert_allclose(z_exec, z_m, atol=1e-6)


@pytest.mark.parametrize("scale", [1.0, 1e6, 1e12])
def test_cap_and_unit_norm_for_any_history(route, scale):
    m, params, correct = route
    p = _loud(params)
    z_m, slow, fast, valid, off = _inputs(jax.random.key(3), scale)
    z_f, z_exec = correct(p, z_m, slow, fast, valid, off)
    assert np.all(np.isfinite(z_exec))
    np.testing.assert_allclose(np.linalg.norm(z_exec, axis=-1), 1.0, atol=1e-5)
    cos = np.sum(np.asarray(z_exec, np.float64) * np.asarray(z_m, np.float64), -1)
    ang = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    assert ang.max() <= 45.0 + 1e-3
    assert ang.min() > 20.0  # the loud adapter really rotates, so the cap is what binds


def test_nan_history_falls_back_to_nominal(route):
    m, params, correct = route
    p = _loud(params)
    z_m, slow, fast, valid, off = _inputs(jax.random.key(4))
    slow = slow.at[0, 1, 5, 2].set(jnp.nan)
    z_f, z_exec = correct(p, z_m, slow, fast, valid, off)
    assert np.all(np.isfinite(z_exec))
    np.testing.assert_allclose(z_exec[0, 1], z_m[0, 1], atol=1e-6)  # poisoned arm: z_exec = z_M
    assert not np.allclose(z_exec[1:], z_m[1:], atol=1e-3)  # the other examples still get corrected


def test_invalid_fast_samples_are_ignored(route):
    m, params, correct = route
    p = _loud(params)
    z_m, slow, fast, valid, off = _inputs(jax.random.key(5))
    garbage = jnp.where(valid[..., None], fast, 1e6)
    a = correct(p, z_m, slow, fast, valid, off)[0]
    b = correct(p, z_m, slow, garbage, valid, off)[0]
    np.testing.assert_allclose(a, b, atol=1e-5)
    # but a valid sample does matter
    c = correct(p, z_m, slow, fast.at[:, :, -1].add(3.0), valid, off)[0]
    assert not np.allclose(a[1:], c[1:], atol=1e-4)  # offset 0 (example 0) has no valid fast sample


def test_non_accumulation(route):
    """The correction depends on the current windows only; there is no way to feed z_exec back."""
    m, params, correct = route
    p = _loud(params)
    z_m, _, _, _, _ = _inputs(jax.random.key(6))
    stream = jax.random.normal(jax.random.key(7), (B, 2, 400, CFG.channels))
    other_past = stream.at[:, :, :200].set(100.0 * jax.random.normal(jax.random.key(8), (B, 2, 200, CFG.channels)))
    off = jnp.full((B,), 20, jnp.int32)
    valid = jnp.broadcast_to(F.fast_valid_mask(off)[:, None], (B, 2, 40))
    results = []
    for s in (stream, other_past):
        # a sequence of earlier updates (different in the two runs), then the same current update
        for t in (200, 240):
            correct(p, z_m, s[:, :, t - 120 : t], s[:, :, t : t + 40], valid, off)
        results.append(correct(p, z_m, stream[:, :, 320 - 120 : 320], stream[:, :, 320:360], valid, off))
    np.testing.assert_array_equal(results[0][1], results[1][1])
    # recomputing from the fixed z_M: feeding a corrected latent as the "nominal" one changes the answer
    z1 = results[0][1]
    again = correct(p, z1, stream[:, :, 200:320], stream[:, :, 320:360], valid, off)[1]
    assert not np.allclose(again, z1, atol=1e-4)
    # no previous-latent argument and no mutable state
    sig = inspect.signature(ForceRoute.correct)
    assert list(sig.parameters) == ["self", "z_m", "wrench_slow", "wrench_fast", "fast_valid", "rtc_offset"]
    _, state = jax.eval_shape(
        lambda q: m.apply(q, *_inputs(jax.random.key(0)), method=ForceRoute.correct, mutable=True), p
    )
    assert set(state) <= {"params"}  # no state collection to carry a previous correction


def test_encoder_causal_and_end_aligned(route):
    m, params, _ = route
    enc = _jit(lambda p, x, v: m.apply(p, x, v, method=lambda mdl, x, v: mdl.encoder(x, v)))
    x = jax.random.normal(jax.random.key(10), (2, 2, CFG.slow_samples, CFG.channels))
    ones = jnp.ones(x.shape[:3], bool)
    tok, ok = enc(params, x, ones)
    assert tok.shape == (2, 2, CFG.slow_tokens, CFG.latent_dim) and bool(ok.all())
    # causality: changing the newest sample changes only the newest token
    tok2, _ = enc(params, x.at[:, :, -1].add(1.0), ones)
    np.testing.assert_allclose(tok2[:, :, :-1], tok[:, :, :-1], atol=1e-5)
    assert not np.allclose(tok2[:, :, -1], tok[:, :, -1])
    # end alignment: the 10 newest tokens of a 30-token window whose 20 oldest tokens are invalid equal the
    # encoding of the 40-sample window alone (same lags, same visible tokens)
    short, _ = enc(params, x[:, :, -CFG.fast_samples :], jnp.ones((2, 2, CFG.fast_samples), bool))
    masked_valid = ones.at[:, :, : CFG.slow_samples - CFG.fast_samples].set(False)
    long, ok = enc(params, x, masked_valid)
    np.testing.assert_allclose(long[:, :, -CFG.fast_tokens :], short, atol=1e-5)
    assert not bool(ok[:, :, :20].any()) and bool(ok[:, :, 20:].all())
    # arm-specific projection: identical samples on both arms give different tokens
    same = jnp.repeat(x[:, :1], 2, axis=1)
    t3, _ = enc(params, same, ones)
    assert not np.allclose(t3[:, 0], t3[:, 1])


def _np_ln(x, p, eps=1e-6):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * p["scale"] + p["bias"]


def test_adapter_matches_float64_reference(route):
    m, params, _ = route
    p = _loud(params, 1.0)
    ap = jax.tree.map(lambda x: np.asarray(x, np.float64), p["params"]["adapter"])
    z_m, *_ = _inputs(jax.random.key(11))
    mem = jax.random.normal(jax.random.key(12), (B, 2, 40, CFG.latent_dim))
    mem_ok = jax.random.uniform(jax.random.key(13), (B, 2, 40)) > 0.3
    off = jnp.array([0, 10, 20, 30, 40])
    got = _jit(lambda q, *a: m.apply(q, *a, method=lambda mdl, *b: mdl.adapter(*b)))(p, z_m, mem, mem_ok, off)
    zm, mm, ok = (np.asarray(t, np.float64) for t in (z_m, mem, mem_ok))
    phi = np.asarray(F.phase_embedding(off, CFG.latent_dim, CFG.max_offset), np.float64)
    ca = ap["cross_attn"]
    nh = CFG.adapter_heads
    hd = CFG.latent_dim // nh
    for b in range(B):
        for a in range(2):
            q = _np_ln(zm[b, a] @ ap["w_q"]["kernel"] + ap["w_q"]["bias"] + phi[b], ap["ln_q"])
            qh = np.einsum("d,dnh->nh", q, ca["q"]["kernel"]) + ca["q"]["bias"]
            kh = np.einsum("sd,dnh->snh", mm[b, a], ca["k"]["kernel"]) + ca["k"]["bias"]
            vh = np.einsum("sd,dnh->snh", mm[b, a], ca["v"]["kernel"]) + ca["v"]["bias"]
            logit = np.einsum("nh,snh->ns", qh, kh) / math.sqrt(hd)
            logit = np.where(ok[b, a][None] > 0, logit, -np.inf)
            w = np.exp(logit - logit.max(-1, keepdims=True))
            w /= w.sum(-1, keepdims=True)
            o = np.einsum("nhd,nh->d", ca["out"]["kernel"], np.einsum("ns,snh->nh", w, vh)) + ca["out"]["bias"]
            hh = o @ ap["w_h"]["kernel"] + ap["w_h"]["bias"]
            hh = hh / (1 + np.exp(-hh))
            ref = hh @ ap["w_o"]["kernel"] + ap["w_o"]["bias"]
            np.testing.assert_allclose(got[b, a], ref, rtol=1e-4, atol=1e-4 * np.abs(ref).max())


def test_predictor_shapes_and_inputs(route):
    m, params, _ = route
    assert set(params["params"]) == {"encoder", "adapter", "predictor"}
    x = jax.random.normal(jax.random.key(14), (3, 2, CFG.slow_samples, CFG.channels))
    pred = _jit(lambda q, x: m.apply(q, x, method=ForceRoute.predict))
    y = pred(params, x)
    assert y.shape == (3, 2, CFG.predictor_steps, CFG.predictor_channels)
    assert np.all(np.isfinite(y))
    y2 = pred(params, x.at[:, 1].add(1.0))
    np.testing.assert_allclose(y2[:, 0], y[:, 0], atol=1e-6)  # arms do not mix
    assert not np.allclose(y2[:, 1], y[:, 1])


def test_input_validation(route):
    m, params, _ = route
    z_m, slow, fast, valid, off = _inputs(jax.random.key(0))
    with pytest.raises(ValueError, match="wrench_slow"):
        m.apply(params, z_m, slow[:, :, :100], fast, valid, off, method=ForceRoute.correct)
    with unchecked(), pytest.raises(ValueError, match="wrench_fast"):
        m.apply(params, z_m, slow, fast[..., :5], valid, off, method=ForceRoute.correct)
    with unchecked(), pytest.raises(ValueError, match="fast_valid"):
        m.apply(params, z_m, slow, fast, valid[:, :, :8], off, method=ForceRoute.correct)
    with pytest.raises(ValueError, match="multiple of group"):
        ForceConfig(slow_samples=118)
    with pytest.raises(KeyError, match="known"):
        F.get_force_variant("huge")

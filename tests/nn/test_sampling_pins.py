"""Every in-model sampler is `amc_jax.ops.flow.euler_integrate` over that model's velocity: Pi05.sample_actions,
AMCPolicy.sample_actions / denoise, PlainPolicy.denoise and ForceVLA.sample_actions / denoise equal the op called
with the model's own velocity as velocity_fn (float32 tolerance), RTC clamp included. If a model grows its own loop
again, these fail.

Tiny variant, horizon 6, random parameters from the shape trees (no init compile), cross-attention output and
AdaRMS gates randomized too, so the latent and the time condition reach the actions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amc_jax.nn import Pi05
from amc_jax.nn import get_variant
from amc_jax.nn import param_shapes
from amc_jax.nn.pi05 import Observation
from amc_jax.nn.policy import ForceInputs
from amc_jax.nn.routes import get_route
from amc_jax.ops.flow import euler_integrate
from amc_jax.ops.flow import rtc_clamp_mask
from tests.nn.conftest import random_params

B, H, S, N = 2, 6, 8, 3
FAST = {"xla_backend_optimization_level": 0}
pytestmark = pytest.mark.slow  # one tiny compile per model (~5-10 s each on the shared 2-core CPU)


def _jit(f):
    return jax.jit(f, compiler_options=FAST)


def _obs(cfg, seed=0):
    rs = np.random.RandomState(seed)
    s = cfg.image_size
    return Observation(
        images={k: jnp.asarray(rs.uniform(-1, 1, (B, s, s, 3)), jnp.float32) for k in cfg.camera_names},
        image_masks={k: jnp.ones((B,), bool) for k in cfg.camera_names},
        state=jnp.asarray(rs.normal(size=(B, cfg.action_dim)), jnp.float32),
        tokenized_prompt=jnp.asarray(rs.randint(1, 200, (B, S)), jnp.int32),
        tokenized_prompt_mask=jnp.asarray(np.arange(S)[None] < np.array([[5], [8]])),
    )


def _inputs(cfg):
    noise = jax.random.normal(jax.random.key(1), (B, H, cfg.action_dim))
    committed = jax.random.normal(jax.random.key(2), (B, H, cfg.action_dim))
    return _obs(cfg), noise, committed, jnp.array([0, 4], jnp.int32)


def _model(route, seed):
    model = get_route(route).build("tiny", action_horizon=H, max_token_len=S)
    return model, random_params(get_route(route).shapes(model), seed=seed)


def _close(got, want):
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-6, rtol=1e-6)


def test_pi05_sample_actions_is_the_op():
    cfg = get_variant("tiny", action_horizon=H, max_token_len=S)
    model = Pi05(cfg)
    params = random_params(param_shapes(model), seed=1)
    obs, noise, _, _ = _inputs(cfg)

    def paths(p):
        got = model.apply({"params": p}, None, obs, noise=noise, num_steps=N, method="sample_actions")

        def kv(mdl):
            p_tok, p_mask, p_ar = mdl.embed_prefix(obs)
            return mdl.prefix_kv(p_tok, p_mask, p_ar), p_mask

        cache, mask = model.apply({"params": p}, method=kv)
        v = lambda x, t: model.apply({"params": p}, cache, mask, x, t, method="denoise_step")  # noqa: E731
        return got, euler_integrate(v, noise, N)

    got, want = _jit(paths)(params)
    _close(got, want)
    assert np.max(np.abs(np.asarray(got) - np.asarray(noise))) > 0.1


def test_amc_sample_actions_and_denoise_are_the_op():
    model, params = _model("amc", seed=2)
    obs, noise, committed, off = _inputs(model.config)
    fc = model.force_config
    rs = np.random.RandomState(3)
    force = ForceInputs(
        jnp.asarray(rs.normal(size=(B, 2, fc.slow_samples, fc.channels)), jnp.float32),
        jnp.asarray(rs.normal(size=(B, 2, fc.fast_samples, fc.channels)), jnp.float32),
        jnp.ones((B, 2, fc.fast_samples), bool),
    )

    def paths(p):
        ap = lambda *a, **kw: model.apply({"params": p}, *a, **kw)  # noqa: E731
        got, z = ap(None, obs, noise=noise, num_steps=N, force=force, rtc_prefix=committed, rtc_offset=off,
                    return_latent=True, method="sample_actions")  # fmt: skip
        pre = ap(obs, method="encode")
        den = ap(pre, z, noise, num_steps=N, rtc_prefix=committed, rtc_offset=off, method="denoise")
        free = ap(pre, z, noise, num_steps=N, method="denoise")
        upd = 1.0 - rtc_clamp_mask(off, B, H).astype(jnp.float32)  # the residual leaves the committed steps alone
        v = lambda x, t: ap(pre, x, t, z, upd, method="velocity")  # noqa: E731
        v_free = lambda x, t: ap(pre, x, t, z, jnp.ones((B, H)), method="velocity")  # noqa: E731
        want = euler_integrate(v, noise, N, rtc_prefix=committed, rtc_offset=off)
        return got, den, free, want, euler_integrate(v_free, noise, N)

    got, den, free, want, want_free = _jit(paths)(params)
    _close(got, want)
    _close(den, want)
    _close(free, want_free)
    np.testing.assert_array_equal(np.asarray(got)[1, :4], np.asarray(committed)[1, :4])


@pytest.mark.parametrize("route", ["plain", "forcevla"])
def test_baseline_samplers_are_the_op(route):
    model, params = _model(route, seed=4)
    obs, noise, committed, off = _inputs(model.config)
    kw = {"wrench": jax.random.normal(jax.random.key(5), (B, 12))} if route == "forcevla" else {}

    def paths(p):
        ap = lambda *a, **k: model.apply({"params": p}, *a, **k)  # noqa: E731
        pre = ap(obs, method="encode", **kw)
        den = ap(pre, None, noise, num_steps=N, rtc_prefix=committed, rtc_offset=off, method="denoise")
        v = lambda x, t: ap(pre, x, t, method="velocity")  # noqa: E731
        out = [den, euler_integrate(v, noise, N, rtc_prefix=committed, rtc_offset=off)]
        if route == "forcevla":
            out += [
                ap(None, obs, noise=noise, num_steps=N, method="sample_actions", **kw),
                euler_integrate(v, noise, N),
            ]
        return out

    out = _jit(paths)(params)
    for got, want in zip(out[::2], out[1::2]):
        _close(got, want)
    np.testing.assert_array_equal(np.asarray(out[0])[1, :4], np.asarray(committed)[1, :4])

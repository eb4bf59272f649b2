"""Tests of AMCPolicy (tiny variant): parameter tree, prefix KV cache equal to the plain backbone's, arm isolation
through the LLM, identity with plain pi0.5 at init, cross-attention conditioning and update mask, RTC sampling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amc_jax.nn import Pi05
from amc_jax.nn import get_variant
from amc_jax.nn.pi05 import Observation
from amc_jax.nn.policy import AMCPolicy
from amc_jax.nn.policy import ForceInputs
from amc_jax.nn.policy import init_policy_params
from amc_jax.nn.policy import model_from_config
from amc_jax.nn.policy import policy_param_shapes

B = 2
_jit = lambda f, **kw: jax.jit(f, compiler_options={"xla_backend_optimization_level": 0}, **kw)  # noqa: E731


def _obs(cfg, key):
    k1, k2 = jax.random.split(key)
    s = cfg.image_size
    imgs = {n: jax.random.uniform(jax.random.fold_in(k1, i), (B, s, s, 3), minval=-1, maxval=1)
            for i, n in enumerate(cfg.camera_names)}  # fmt: skip
    masks = {n: jnp.array([True, i != 1]) for i, n in enumerate(cfg.camera_names)}  # one missing camera
    toks = jax.random.randint(k2, (B, cfg.max_token_len), 1, cfg.vocab_size)
    tmask = jnp.arange(cfg.max_token_len)[None] < jnp.array([[20], [33]])
    return Observation(imgs, masks, jnp.zeros((B, cfg.action_dim)), toks, tmask)


def _base_params(params):
    """The plain pi0.5 subset: drop amc/force and the cross-attention residual."""
    p = {k: v for k, v in params.items() if k not in ("amc", "force")}
    layers = {k: v for k, v in p["PaliGemma"]["llm"]["layers"].items() if k != "amc_xattn"}
    llm = {**p["PaliGemma"]["llm"], "layers": layers}
    return {**p, "PaliGemma": {**p["PaliGemma"], "llm": llm}}


def _loud_xattn(params, scale=0.5):
    """A "trained-like" network: random cross-attention output (so z matters) and open AdaRMS gates."""
    x = params["PaliGemma"]["llm"]["layers"]["amc_xattn"]
    k = scale * jax.random.normal(jax.random.key(42), x["out"]["kernel"].shape)
    x = {**x, "out": {**x["out"], "kernel": k}}
    layers = {**params["PaliGemma"]["llm"]["layers"], "amc_xattn": x}
    # open the zero-init AdaRMS gates too, so action tokens interact (at init each expert residual branch is off)
    for norm in ("pre_attention_norm_1", "pre_ffw_norm_1"):
        d = layers[norm]["Dense_0"]
        layers[norm] = {"Dense_0": {**d, "bias": jnp.full_like(d["bias"], 0.5)}}
    llm = {**params["PaliGemma"]["llm"], "layers": layers}
    return {**params, "PaliGemma": {**params["PaliGemma"], "llm": llm}}


@pytest.fixture(scope="module")
def setup():
    cfg = get_variant("tiny")
    model = model_from_config(cfg)
    params = _jit(lambda r: init_policy_params(model, r, B))(jax.random.key(0))
    base = Pi05(cfg)  # amc_xattn off: the plain backbone
    obs = _obs(model.config, jax.random.key(1))
    return model, params, base, obs


def test_param_tree(setup):
    model, params, _, _ = setup
    assert set(params) == {"PaliGemma", "action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out", "amc",
                           "force"}  # fmt: skip
    assert set(params["PaliGemma"]["llm"]["layers"]["amc_xattn"]) == {"ln", "q", "k", "v", "out"}
    assert set(params["force"]) == {"encoder", "adapter", "predictor"}
    shapes = policy_param_shapes(model)
    assert jax.tree.map(lambda x: x.shape, shapes) == jax.tree.map(lambda x: x.shape, params)
    np.testing.assert_array_equal(params["PaliGemma"]["llm"]["layers"]["amc_xattn"]["out"]["kernel"], 0.0)
    np.testing.assert_array_equal(params["force"]["adapter"]["w_o"]["kernel"], 0.0)


def test_factory_validation():
    cfg = get_variant("tiny")
    from amc_jax.nn.amc import AMCConfig

    with pytest.raises(ValueError, match="latent widths"):
        model_from_config(cfg, AMCConfig.tiny(latent_dim=48))
    with pytest.raises(ValueError, match="amc_xattn"):
        m = AMCPolicy(cfg)  # not via the factory: amc_xattn is off
        jax.eval_shape(lambda r: init_policy_params(m, r), jax.random.key(0))


@pytest.mark.parametrize("images", ["full", "drop"])
def test_prefix_kv_equals_plain_backbone(setup, images):
    model, params, base, obs = setup

    def both(p):
        pre = model.apply({"params": p}, obs, images=images, method=AMCPolicy.encode)

        def plain(mdl):
            t, m, ar = mdl.embed_prefix(obs, images=images)
            return mdl.prefix_kv(t, m, ar), m

        kv, pm = base.apply({"params": _base_params(p)}, method=plain)
        return pre, kv, pm

    f = _jit(both)
    pre, kv, pm = f(params)
    s = pm.shape[1]
    assert pre.kv_cache[0].shape[2] == s and pre.query_hidden.shape == (B, 4, model.config.llm.width)
    np.testing.assert_array_equal(pre.prefix_mask, pm)
    valid = np.asarray(pm)[None, :, :, None, None]
    for a, b in zip(pre.kv_cache, kv):
        # Entries at valid prefix positions (the only ones the action expert reads) agree; padding rows attend to
        # nothing, so their softmax is uniform over S (+4 query columns here) and their entries differ, unread.
        # Same math on valid rows; only the extra masked columns change XLA's reduction length.
        np.testing.assert_allclose(np.where(valid, a, 0), np.where(valid, b, 0), rtol=1e-5, atol=1e-5)
    # the queries never change the prefix cache (valid entries): perturb them, the cache is bit-identical
    p2 = {**params, "amc": {**params["amc"], "queries": params["amc"]["queries"] + 3.0}}
    pre2, _, _ = f(p2)
    for a, b in zip(pre.kv_cache, pre2.kv_cache):
        np.testing.assert_array_equal(np.where(valid, a, 0), np.where(valid, b, 0))
    assert not np.allclose(pre.query_hidden, pre2.query_hidden)


def test_arm_isolation_through_the_llm(setup):
    model, params, _, obs = setup

    @_jit
    def coords(p):
        pre = model.apply({"params": p}, obs, method=AMCPolicy.encode)
        return model.apply({"params": p}, pre, method=AMCPolicy.coordinates)

    base = coords(params)
    amc = dict(params["amc"])
    amc["queries"] = amc["queries"].at[2:].add(2.0)  # Q3, Q4 (left arm)
    for name in ("dir_fc1", "dir_fc2", "detail"):
        amc[name] = {k: v.at[1].add(0.5) for k, v in amc[name].items()}
    pert = coords({**params, "amc": amc})
    np.testing.assert_array_equal(pert.d[:, 0], base.d[:, 0])
    np.testing.assert_array_equal(pert.z_M[:, 0], base.z_M[:, 0])
    assert not np.allclose(pert.d[:, 1], base.d[:, 1])
    # and the other way round: the right arm's query moves only the right direction
    amc_r = {**params["amc"], "queries": params["amc"]["queries"].at[0].add(2.0)}
    pr = coords({**params, "amc": amc_r})
    np.testing.assert_array_equal(pr.d[:, 1], base.d[:, 1])
    assert not np.allclose(pr.d[:, 0], base.d[:, 0])


def test_vision_free_and_image_masked_modes_agree(setup):
    """images="mask" keeps the slots but masks them; padding does not advance RoPE positions, so the valid tokens
    see exactly what images="drop" gives them (up to reduction order), while "full" differs."""
    model, params, _, obs = setup

    @_jit
    def run(p):
        z = {}
        for mode in ("full", "drop", "mask"):
            pre = model.apply({"params": p}, obs, images=mode, method=AMCPolicy.encode)
            z[mode] = (pre, model.apply({"params": p}, pre, method=AMCPolicy.coordinates).z_M)
        return z

    z = run(params)
    n_img = model.config.num_cameras * model.config.tokens_per_image
    assert z["mask"][0].prefix_mask.shape[1] == z["drop"][0].prefix_mask.shape[1] + n_img
    assert not bool(z["mask"][0].prefix_mask[:, :n_img].any())
    np.testing.assert_allclose(z["mask"][0].query_hidden, z["drop"][0].query_hidden, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(z["mask"][1], z["drop"][1], atol=1e-5)
    assert not np.allclose(z["full"][1], z["drop"][1], atol=1e-4)


@pytest.mark.slow
def test_identity_with_plain_pi05_at_init(setup):
    model, params, base, obs = setup
    noise = jax.random.normal(jax.random.key(3), (B, model.config.action_horizon, model.config.action_dim))
    force = ForceInputs.zeros(model.force_config, B, 20)
    force = ForceInputs(force.wrench_slow + 1.0, force.wrench_fast - 2.0, force.fast_valid)

    @_jit
    def run(p):
        a = model.apply({"params": p}, None, obs, num_steps=3, noise=noise, method=AMCPolicy.sample_actions)
        af = model.apply({"params": p}, None, obs, num_steps=3, noise=noise, force=force,
                         rtc_offset=jnp.full((B,), 20), method=AMCPolicy.sample_actions)  # fmt: skip
        b = base.apply({"params": _base_params(p)}, None, obs, num_steps=3, noise=noise, method=Pi05.sample_actions)
        return a, af, b

    a, af, b = run(params)
    # The cross-attention residual adds exactly 0 at init; the only difference is the prefix KV cache, equal up to
    # the reduction-order effect measured in test_prefix_kv_equals_plain_backbone.
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(a, af)  # z_F = 0 at init: z_exec = z_M


@pytest.mark.slow
def test_velocity_conditioning_and_update_mask(setup):
    model, params, _, obs = setup
    p = _loud_xattn(params)
    h = model.config.action_horizon
    x_t = jax.random.normal(jax.random.key(4), (B, h, model.config.action_dim))
    t = jnp.array([0.3, 0.8])

    @_jit
    def run(p):
        pre = model.apply({"params": p}, obs, method=AMCPolicy.encode)
        z = model.apply({"params": p}, pre, method=AMCPolicy.coordinates).z_M
        vel = lambda z, m: model.apply({"params": p}, pre, x_t, t, z, m, return_hidden=True,  # noqa: E731
                                       method=AMCPolicy.velocity)  # fmt: skip
        return (vel(None, None), vel(z, None), vel(z, jnp.zeros((B, h))), vel(z[:, ::-1], None),
                vel(z, (jnp.arange(h) >= 10).astype(jnp.float32)[None].repeat(B, 0)))  # fmt: skip

    (v0, h0), (vz, hz), (vm, hm), (vs, hs), (vp, hp) = run(p)
    assert vz.shape == (B, h, model.config.action_dim) and hz.shape == (B, h, model.config.expert.width)
    assert not np.allclose(v0, vz, atol=1e-4)  # the coordinate conditions the expert
    np.testing.assert_array_equal(vm, v0)  # update mask 0 everywhere: the residual is switched off
    rms = float(np.sqrt(np.mean((np.asarray(hs) - np.asarray(hz)) ** 2)))
    assert rms > 1e-3  # swapping the arms' latents moves the final hidden state
    assert not np.allclose(vp, vz, atol=1e-5) and not np.allclose(vp, v0, atol=1e-5)


@pytest.mark.slow
def test_rtc_sampling_matches_manual_euler(setup):
    model, params, _, obs = setup
    p = _loud_xattn(params)
    c = model.config
    h, a, n = c.action_horizon, c.action_dim, 3
    noise = jax.random.normal(jax.random.key(5), (B, h, a))
    prefix_actions = jax.random.normal(jax.random.key(6), (B, h, a))
    off = jnp.array([0, 10])
    cb_z = jax.random.normal(jax.random.key(7), (B, 2, c.amc_latent_dim))
    cb_z = cb_z / jnp.linalg.norm(cb_z, axis=-1, keepdims=True)

    @_jit
    def run(p):
        sample = lambda **kw: model.apply({"params": p}, None, obs, num_steps=n, noise=noise,  # noqa: E731
                                          method=AMCPolicy.sample_actions, **kw)  # fmt: skip
        got, z_used = sample(rtc_prefix=prefix_actions, rtc_offset=off, z_override=cb_z, return_latent=True)
        free = sample(z_override=cb_z)
        # reference: explicit loop with per-token time 0 and update mask 0 on the clamped prefix
        pre = model.apply({"params": p}, obs, method=AMCPolicy.encode)
        clamp = jnp.arange(h)[None] < off[:, None]
        x = noise
        for i in range(n):
            x = jnp.where(clamp[..., None], prefix_actions, x)
            t = jnp.where(clamp, 0.0, 1.0 - i / n)
            v = model.apply({"params": p}, pre, x, t, cb_z, 1.0 - clamp, method=AMCPolicy.velocity)
            x = x - v / n
        ref = jnp.where(clamp[..., None], prefix_actions, x)
        return got, z_used, free, ref

    got, z_used, free, ref = run(p)
    np.testing.assert_array_equal(z_used, cb_z)
    np.testing.assert_array_equal(got[1, :10], prefix_actions[1, :10])  # hard clamp
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got[0], free[0], rtol=1e-5, atol=1e-5)  # offset 0: nothing clamped
    assert not np.allclose(got[1, 10:], free[1, 10:], atol=1e-4)  # the suffix sees the committed prefix


def test_sampling_argument_checks(setup):
    model, params, _, obs = setup
    with pytest.raises(ValueError, match="rtc_offset"):
        jax.eval_shape(
            lambda p: model.apply(
                {"params": p},
                None,
                obs,
                num_steps=1,
                rtc_prefix=jnp.zeros((B, 50, 32)),
                method=AMCPolicy.sample_actions,
            ),  # fmt: skip
            params,
        )


@pytest.mark.slow
def test_gradients_reach_the_intended_modules(setup):
    """The training path encode -> coordinates -> force_correct -> velocity is differentiable end to end."""
    model, params, _, obs = setup
    p = _loud_xattn(params)
    p = {**p, "force": {**p["force"], "adapter": {**p["force"]["adapter"], "w_o": {
        "kernel": 0.1 * jax.random.normal(jax.random.key(8), p["force"]["adapter"]["w_o"]["kernel"].shape),
        "bias": p["force"]["adapter"]["w_o"]["bias"]}}}}  # fmt: skip
    c = model.config
    x_t = jax.random.normal(jax.random.key(9), (B, c.action_horizon, c.action_dim))
    f = ForceInputs.zeros(model.force_config, B, 20)
    f = ForceInputs(f.wrench_slow + 0.5, f.wrench_fast + 0.5, f.fast_valid)

    def loss(p):
        ap = lambda *a, **kw: model.apply({"params": p}, *a, **kw)  # noqa: E731
        pre = ap(obs, method=AMCPolicy.encode)
        z_m = ap(pre, method=AMCPolicy.coordinates).z_M
        _, z = ap(z_m, f.wrench_slow, f.wrench_fast, f.fast_valid, jnp.full((B,), 20), method=AMCPolicy.force_correct)
        v = ap(pre, x_t, jnp.full((B,), 0.5), z, method=AMCPolicy.velocity)
        return jnp.mean(v**2)

    g = _jit(jax.grad(loss))(p)
    norm = lambda t: float(sum(jnp.sum(x**2) for x in jax.tree.leaves(t)))  # noqa: E731
    llm = g["PaliGemma"]["llm"]["layers"]
    for name, sub in [("dir heads", g["amc"]["dir_fc1"]), ("queries", g["amc"]["queries"]),
                      ("arm mlp", g["amc"]["arm_mlp_fc1"]), ("xattn", llm["amc_xattn"]),
                      ("adapter", g["force"]["adapter"]), ("encoder", g["force"]["encoder"]),
                      ("expert", llm["mlp_1"]), ("vlm", llm["mlp"])]:  # fmt: skip
        assert norm(sub) > 0, name
    assert norm(g["force"]["predictor"]) == 0.0  # B1 predictor is off this path
    assert norm(g["amc"]["codebook"]) == 0.0  # the codebook only enters the losses


@pytest.mark.slow
def test_cached_prefix_sampler_compiles_once_across_rtc_offsets(setup):
    """RTC serving calls the sampler at offsets 0, 10, 20, 30, 40 (and any step count) with one compile: the offset
    and the step count are traced values. The committed prefix comes back exactly at every offset."""
    import chex

    from amc_jax.nn.routes import sample

    model, params, _, obs = setup
    p = _loud_xattn(params)
    c = model.config
    noise = jax.random.normal(jax.random.key(11), (B, c.action_horizon, c.action_dim))
    committed = jax.random.normal(jax.random.key(12), noise.shape)
    pre = _jit(lambda p: model.apply({"params": p}, obs, method=AMCPolicy.encode))(p)
    z = _jit(lambda p, pre: model.apply({"params": p}, pre, method=AMCPolicy.coordinates).z_M)(p, pre)
    fn = _jit(chex.assert_max_traces(lambda p, pre, z, x, rp, off, n: sample(model, p, pre, z, x, rp, off, n), n=1))
    outs = {o: np.asarray(fn(p, pre, z, noise, committed, jnp.int32(o), jnp.int32(3))) for o in (0, 10, 20, 30, 40)}
    fn(p, pre, z, noise, committed, jnp.int32(10), jnp.int32(2))
    assert fn._cache_size() == 1
    for o, x in outs.items():
        np.testing.assert_array_equal(x[:, :o], np.asarray(committed)[:, :o])
    assert not np.allclose(outs[10][:, 10:], outs[0][:, 10:], atol=1e-4)  # the suffix sees the committed prefix

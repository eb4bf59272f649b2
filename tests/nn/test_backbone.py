"""pi0.5 backbone (tiny variant): KV cache vs recomputation, masking, AdaRMS, AMC cross-attention, numpy reference.

Parameters are the real init plus noise on every leaf, so zero-initialized paths (AdaRMS Dense_0, SigLIP head,
the cross-attention output) are live unless a test switches them off on purpose.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import test_backbone_reference as ref

from amc_jax.nn import Observation
from amc_jax.nn import Pi05
from amc_jax.nn import get_variant
from amc_jax.nn import init_params
from amc_jax.nn import param_shapes
from amc_jax.nn.masks import make_attn_mask
from amc_jax.paths import flatten
from amc_jax.paths import unflatten
from amc_jax.typing import unchecked
from tests.nn.conftest import random_params

B, H, S_TXT = 2, 10, 12


def tiny_config(**kw):
    return get_variant("tiny", action_horizon=H, max_token_len=S_TXT, amc_xattn=True, **kw)


def randomize(params, seed=0, scale=0.05):
    """params + numpy noise on every leaf (numpy: per-shape jax RNG compiles slowly on XLA:CPU)."""
    rs = np.random.RandomState(seed)
    flat = flatten(params)
    return unflatten({k: v + jnp.asarray(rs.normal(0, scale, v.shape), v.dtype) for k, v in sorted(flat.items())})


def make_obs(cfg, seed=0, prompt_len=(9, 5)):
    rs = np.random.RandomState(seed)
    s = cfg.image_size
    images = {k: jnp.asarray(rs.uniform(-1, 1, (B, s, s, 3)), jnp.float32) for k in cfg.camera_names}
    masks = {k: jnp.ones((B,), bool) for k in cfg.camera_names}
    masks[cfg.camera_names[2]] = jnp.array([True, False])  # one missing wrist camera
    tok = rs.randint(1, cfg.vocab_size, (B, cfg.max_token_len)).astype(np.int32)
    tmask = np.arange(cfg.max_token_len)[None] < np.array(prompt_len)[:, None]
    tok = np.where(tmask, tok, 0)
    return Observation(
        images=images,
        image_masks=masks,
        state=jnp.zeros((B, cfg.action_dim)),
        tokenized_prompt=jnp.asarray(tok),
        tokenized_prompt_mask=jnp.asarray(tmask),
    )


@pytest.fixture(scope="module")
def setup():
    cfg = tiny_config()
    model = Pi05(cfg)
    params = random_params(param_shapes(model))
    obs = make_obs(cfg)
    x = jax.random.normal(jax.random.key(1), (B, H, cfg.action_dim))
    zc = jax.random.normal(jax.random.key(2), (B, 2, cfg.amc_latent_dim))
    return cfg, model, params, obs, x, zc


_FWD = {}


def forward_fn(model, **kw):
    """jit of forward_full, one compile per (config, options)."""
    key = (model.config, tuple(sorted(kw.items())))
    if key not in _FWD:
        _FWD[key] = jax.jit(
            lambda p, obs, x, t, zc=None, um=None: model.apply(
                {"params": p}, obs, x, t, method=Pi05.forward_full, xattn_cond=zc, xattn_update_mask=um, **kw
            )
        )
    return _FWD[key]


def test_param_tree_names(setup):
    cfg, model, params, *_ = setup
    flat = flatten(params)
    L = cfg.llm.depth
    assert flat["PaliGemma/llm/layers/attn/q_einsum_1/w"].shape == (L, 2, cfg.expert.width, 16)
    w = cfg.expert.width  # AdaRMS: the time embedding (width) -> scale, shift, gate (3 x width)
    assert flat["PaliGemma/llm/layers/pre_attention_norm_1/Dense_0/kernel"].shape == (L, w, 3 * w)
    assert flat["PaliGemma/llm/final_norm_1/Dense_0/kernel"].shape == (w, 3 * w)
    assert "PaliGemma/llm/layers/pre_attention_norm/scale" in flat
    assert not any(k.startswith("PaliGemma/llm/layers/pre_attention_norm_1/scale") for k in flat)
    for name in ("ln/scale", "q/kernel", "k/kernel", "v/kernel", "out/kernel"):
        assert flat[f"PaliGemma/llm/layers/amc_xattn/{name}"].shape[0] == L
    assert flat["PaliGemma/llm/layers/amc_xattn/k/kernel"].shape == (L, cfg.amc_latent_dim, 2, 16)
    assert set(params) == {"PaliGemma", "action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out"}


def test_kv_cache_sampling_equals_full_recomputation(setup):
    cfg, model, params, obs, _, zc = setup
    noise = jax.random.normal(jax.random.key(5), (B, H, cfg.action_dim))
    for cond in (None,):  # the xattn path through the cache is covered by the denoise-step test
        cached = jax.jit(
            lambda p, n, c: model.apply(
                {"params": p}, jax.random.key(0), obs, method=Pi05.sample_actions, noise=n, xattn_cond=c
            )
        )(params, noise, cond)
        fwd = forward_fn(model)
        x = noise
        for i in range(10):
            t = jnp.full((B,), 1.0 - i / 10)
            x = x - 0.1 * fwd(params, obs, x, t, cond)
        np.testing.assert_allclose(np.asarray(cached), np.asarray(x), atol=2e-5, rtol=1e-5)
    assert float(jnp.max(jnp.abs(cached - noise))) > 1e-2  # the sampler did something


def test_prefix_never_attends_to_suffix(setup):
    cfg, model, params, obs, x, zc = setup
    fwd = forward_fn(model, return_hidden=True)
    v1, (p1, s1) = fwd(params, obs, x, jnp.full((B,), 0.3), zc)
    v2, (p2, s2) = fwd(params, obs, 3.0 * x + 1.0, jnp.full((B,), 0.9), -zc)
    # valid prefix tokens only: a padding query has no valid key and its (unused) output is arbitrary
    tok, valid, _ = jax.jit(lambda p: model.apply({"params": p}, obs, method=Pi05.embed_prefix))(params)
    valid = np.asarray(valid)
    assert valid.sum() < valid.size  # the fixture has padding and a missing camera
    np.testing.assert_array_equal(np.asarray(p1)[valid], np.asarray(p2)[valid])
    assert float(jnp.max(jnp.abs(s1 - s2))) > 1e-3

    # the cached prefix pass computes the same prefix hidden states
    def prefix(p):
        def f(mdl):
            tok, m, ar = mdl.embed_prefix(obs)
            return mdl.prefix_kv(tok, m, ar, return_hidden=True)

        return model.apply({"params": p}, method=f)

    (k, v), hidden = jax.jit(prefix)(params)
    np.testing.assert_allclose(np.asarray(hidden)[valid], np.asarray(p1)[valid], atol=1e-5)
    assert k.shape == (cfg.llm.depth, B, 3 * cfg.tokens_per_image + S_TXT, 1, 16)


def test_denoise_step_matches_joint_pass_suffix(setup):
    """One cached step equals the joint pass with the same x_t, t (incl. per-token time and xattn)."""
    cfg, model, params, obs, x, zc = setup
    t = jax.random.uniform(jax.random.key(3), (B, H))

    def step(p):
        def f(mdl):
            tok, m, ar = mdl.embed_prefix(obs)
            kv = mdl.prefix_kv(tok, m, ar)
            return mdl.denoise_step(kv, m, x, t, xattn_cond=zc)

        return model.apply({"params": p}, method=f)

    np.testing.assert_allclose(
        np.asarray(jax.jit(step)(params)), np.asarray(forward_fn(model)(params, obs, x, t, zc)), atol=2e-5
    )


def _expert_subtree_zeroed(params, keys=("pre_attention_norm_1", "pre_ffw_norm_1", "final_norm_1")):
    flat = flatten(params)
    return unflatten({k: (jnp.zeros_like(v) if any(f"/{n}/" in k for n in keys) else v) for k, v in flat.items()})


def test_zero_adarms_switches_off_every_expert_branch(setup):
    """All expert-1 Dense_0 zero: gates 0, so the expert output is RMSNorm(action_in_proj(x_t)) exactly,
    whatever the prefix or the time. The AMC cross-attention is not gated by AdaRMS (an independent path, paper
    eq. latent-conditioning), so with a live out projection it still acts. With only the layer norms zeroed, the
    output is the final AdaRMS modulation of the input tokens (checks scale|shift|gate order and the time MLP)."""
    cfg, model, params, obs, x, zc = setup
    p0 = _expert_subtree_zeroed(params)
    fwd = forward_fn(model, return_hidden=True)
    _, (_, s_out) = fwd(p0, obs, x, jnp.full((B,), 0.4))
    fp = {k: np.asarray(v, np.float64) for k, v in flatten(p0).items()}
    tok = np.asarray(x, np.float64) @ fp["action_in_proj/kernel"] + fp["action_in_proj/bias"]
    want, _ = ref.rms(tok, scale=np.zeros(tok.shape[-1]))
    np.testing.assert_allclose(np.asarray(s_out), want, atol=1e-5)
    obs2 = make_obs(cfg, seed=7, prompt_len=(3, 11))
    _, (_, s_out2) = fwd(p0, obs2, x, jnp.full((B,), 0.8))
    np.testing.assert_allclose(np.asarray(s_out2), np.asarray(s_out), atol=1e-6)
    _, (_, s_out3) = fwd(p0, obs, x, jnp.full((B,), 0.4), zc)
    assert float(jnp.max(jnp.abs(s_out3 - s_out))) > 1e-3

    p1 = _expert_subtree_zeroed(params, keys=("pre_attention_norm_1", "pre_ffw_norm_1"))
    t = np.array([0.25, 0.7])
    _, (_, s_out) = fwd(p1, obs, x, jnp.asarray(t, jnp.float32))
    fp = {k: np.asarray(v, np.float64) for k, v in flatten(p1).items()}
    emb = ref.sincos(np.repeat(t[:, None], H, 1), cfg.expert.width)
    cond = ref.swish(
        ref.swish(emb @ fp["time_mlp_in/kernel"] + fp["time_mlp_in/bias"]) @ fp["time_mlp_out/kernel"]
        + fp["time_mlp_out/bias"]
    )
    dense = {
        "kernel": fp["PaliGemma/llm/final_norm_1/Dense_0/kernel"],
        "bias": fp["PaliGemma/llm/final_norm_1/Dense_0/bias"],
    }
    want, _ = ref.rms(tok, dense=dense, cond=cond)
    np.testing.assert_allclose(np.asarray(s_out), want, atol=1e-4)


@pytest.mark.slow
def test_fresh_init_action_expert_is_identity_path(setup):
    """At real init (no noise) every AdaRMS gate is zero: the joint pass gives RMSNorm(tokens) for the suffix."""
    cfg, model, _, obs, x, _ = setup
    fresh = init_params(model, jax.random.key(11), B)
    _, (_, s_out) = forward_fn(model, return_hidden=True)(fresh, obs, x, jnp.full((B,), 0.5))
    tok = np.asarray(x, np.float64) @ np.asarray(fresh["action_in_proj"]["kernel"]) + np.asarray(
        fresh["action_in_proj"]["bias"]
    )
    np.testing.assert_allclose(np.asarray(s_out), ref.rms(tok, scale=np.zeros(tok.shape[-1]))[0], atol=1e-5)


def test_per_token_time_equal_times_matches_per_example(setup):
    cfg, model, params, obs, x, _ = setup
    fwd = forward_fn(model)
    t = jnp.array([0.2, 0.9])
    v_ex = fwd(params, obs, x, t)
    v_tok = fwd(params, obs, x, jnp.broadcast_to(t[:, None], (B, H)))
    np.testing.assert_array_equal(np.asarray(v_ex), np.asarray(v_tok))
    # per-token times matter: changing one token's time changes the chunk
    t2 = jnp.broadcast_to(t[:, None], (B, H)).at[:, 0].set(0.0)
    assert float(jnp.max(jnp.abs(fwd(params, obs, x, t2) - v_ex))) > 1e-4

    # the module-level condition (B, D) broadcast equals (B, S, D)
    from amc_jax.nn.gemma import RMSNorm

    xs = jax.random.normal(jax.random.key(0), (B, 5, 8))
    c = jax.random.normal(jax.random.key(1), (B, 8))
    norm = RMSNorm()
    pv = randomize(norm.init(jax.random.key(2, impl="rbg"), xs, c), seed=3, scale=1.0)
    y1, g1 = norm.apply(pv, xs, c)
    y2, g2 = norm.apply(pv, xs, jnp.broadcast_to(c[:, None], (B, 5, 8)))
    np.testing.assert_allclose(np.asarray(y1), np.asarray(y2), atol=1e-6)
    np.testing.assert_allclose(np.broadcast_to(np.asarray(g1), g2.shape), np.asarray(g2), atol=1e-6)
    with pytest.raises(ValueError, match="AdaRMS condition"):
        norm.apply(pv, xs, jnp.zeros((B, 4, 8)))


def _xattn_out_zeroed(params):
    flat = flatten(params)
    return unflatten({k: (jnp.zeros_like(v) if "/amc_xattn/out/" in k else v) for k, v in flat.items()})


def test_amc_xattn_zero_init_is_identity_and_random_init_conditions(setup):
    cfg, model, params, obs, x, zc = setup
    fwd = forward_fn(model)
    t = jnp.array([0.3, 0.6])
    p0 = _xattn_out_zeroed(params)
    v_none = fwd(p0, obs, x, t)
    np.testing.assert_array_equal(np.asarray(fwd(p0, obs, x, t, zc)), np.asarray(v_none))

    # a model built without amc_xattn, given the same backbone params, is exactly the skipped path
    plain = Pi05(cfg.replace(amc_xattn=False))
    pp = unflatten({k: v for k, v in flatten(params).items() if "amc_xattn" not in k})
    v_plain = forward_fn(plain)(pp, obs, x, t)
    np.testing.assert_array_equal(np.asarray(v_plain), np.asarray(v_none))

    v_a = fwd(params, obs, x, t, zc)
    v_b = fwd(params, obs, x, t, zc.at[:, 1].set(-zc[:, 1]))
    assert float(jnp.max(jnp.abs(v_a - v_none))) > 1e-4
    assert float(jnp.max(jnp.abs(v_a - v_b))) > 1e-4
    # attention over the two arm tokens carries no position: swapping them changes nothing, so arm identity must
    # be in the tokens themselves (the AMC route's per-arm projections)
    np.testing.assert_allclose(np.asarray(fwd(params, obs, x, t, zc[:, ::-1])), np.asarray(v_a), atol=1e-5)
    # an all-zero update mask leaves every token untouched
    um0 = jnp.zeros((B, H))
    np.testing.assert_array_equal(np.asarray(fwd(params, obs, x, t, zc, um0)), np.asarray(v_none))
    with pytest.raises(ValueError, match="xattn_cond"):
        forward_fn(plain)(pp, obs, x, t, zc)


def test_amc_xattn_update_mask_per_token():
    """Module level: tokens with update mask 0 are passed through exactly; others match the numpy reference."""
    from amc_jax.nn.gemma import LatentCrossAttention

    mod = LatentCrossAttention(width=24, num_heads=2, head_dim=8)
    xs = jax.random.normal(jax.random.key(0), (2, 6, 24))
    zc = jax.random.normal(jax.random.key(1), (2, 2, 12))
    um = jnp.array([[1, 0, 1, 0, 1, 1], [0, 0, 0, 1, 1, 0]], jnp.float32)
    pv = mod.init(jax.random.key(2, impl="rbg"), xs, zc, um)
    assert float(jnp.abs(pv["params"]["out"]["kernel"]).max()) == 0.0
    pv = randomize(pv, seed=4, scale=0.3)
    y = np.asarray(mod.apply(pv, xs, zc, um))
    keep = np.asarray(um) == 0
    np.testing.assert_array_equal(y[keep], np.asarray(xs)[keep])
    p = {f"layers/amc_xattn/{k}": np.asarray(v)[None] for k, v in flatten(pv["params"]).items()}
    h = ref.layer_norm(np.asarray(xs, np.float64), p["layers/amc_xattn/ln/scale"][0], p["layers/amc_xattn/ln/bias"][0])
    g = {k.split("amc_xattn/")[1]: v[0] for k, v in p.items()}
    q = np.einsum("btd,dnh->btnh", h, g["q/kernel"]) + g["q/bias"]
    k = np.einsum("bsz,znh->bsnh", np.asarray(zc, np.float64), g["k/kernel"]) + g["k/bias"]
    v = np.einsum("bsz,znh->bsnh", np.asarray(zc, np.float64), g["v/kernel"]) + g["v/bias"]
    a = ref.softmax(np.einsum("btnh,bsnh->bnts", q, k) / np.sqrt(8))
    o = np.einsum("btnh,nhd->btd", np.einsum("bnts,bsnh->btnh", a, v), g["out/kernel"]) + g["out/bias"]
    np.testing.assert_allclose(y, np.asarray(xs) + o * np.asarray(um)[..., None], atol=1e-5)


def test_gemma_matches_numpy_reference(setup):
    """The whole expert mixture (joint and KV-cached) against the float64 numpy reference."""
    cfg, model, params, *_ = setup
    from amc_jax.nn.gemma import Gemma

    llm = Gemma(
        configs=(cfg.llm, cfg.expert),
        vocab_size=cfg.vocab_size,
        dtype="float32",
        amc_xattn=True,
        amc_xattn_head_dim=cfg.amc_xattn_head_dim,
    )
    lp = params["PaliGemma"]["llm"]
    rs = np.random.RandomState(0)
    s0, s1 = 7, 4
    x0 = rs.normal(size=(B, s0, cfg.llm.width)).astype(np.float32)
    x1 = rs.normal(size=(B, s1, cfg.expert.width)).astype(np.float32)
    c1 = rs.normal(size=(B, s1, cfg.expert.width)).astype(np.float32)
    zc = rs.normal(size=(B, 2, cfg.amc_latent_dim)).astype(np.float32)
    um = np.array([[1, 1, 0, 1], [1, 0, 1, 1]], np.float32)
    in_mask = np.ones((B, s0 + s1), bool)
    in_mask[1, 5:7] = False
    ar = np.array([False] * s0 + [True] + [False] * (s1 - 1))
    mask = np.asarray(make_attn_mask(in_mask, ar))
    pos = np.cumsum(in_mask, 1) - 1
    (o0, o1), kv = jax.jit(
        lambda p: llm.apply({"params": p}, [x0, x1], pos, mask, [None, c1], xattn_cond=zc, xattn_update_mask=um)
    )(lp)
    flat = flatten(lp)
    (r0, r1), rkv = ref.gemma_forward(flat, [x0, x1], pos, mask, [None, c1], xattn_cond=zc, update_mask=um)
    np.testing.assert_allclose(np.asarray(o0), r0, atol=2e-4, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(o1), r1, atol=2e-4, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(kv[0]), rkv[0], atol=2e-4, rtol=1e-4)

    # cached: expert 1 alone over expert 0's cache
    pre_mask, pre_pos = mask[:, :s0, :s0], pos[:, :s0]
    _, cache = ref.gemma_forward(flat, [x0, None], pre_pos, pre_mask, [None, None])
    (_, o1c), _ = jax.jit(
        lambda p: llm.apply(
            {"params": p},
            [None, x1],
            pos[:, s0:],
            mask[:, s0:],
            [None, c1],
            kv_cache=cache,
            xattn_cond=zc,
            xattn_update_mask=um,
        )
    )(lp)
    np.testing.assert_allclose(np.asarray(o1c), r1, atol=2e-4, rtol=1e-4)


def test_image_modes(setup):
    cfg, model, params, obs, x, _ = setup
    t = jnp.array([0.5, 0.5])
    v = {m: forward_fn(model, images=m)(params, obs, x, t) for m in ("full", "drop", "mask")}
    np.testing.assert_allclose(np.asarray(v["mask"]), np.asarray(v["drop"]), atol=1e-5)
    assert float(jnp.max(jnp.abs(v["full"] - v["drop"]))) > 1e-4
    no_cams = obs.replace(image_masks={k: jnp.zeros((B,), bool) for k in cfg.camera_names})
    np.testing.assert_allclose(np.asarray(forward_fn(model)(params, no_cams, x, t)), np.asarray(v["drop"]), atol=1e-5)

    def prefix(mode):
        return jax.jit(lambda p: model.apply({"params": p}, obs, method=Pi05.embed_prefix, images=mode))(params)

    tok, m, ar = prefix("drop")
    assert tok.shape == (B, S_TXT, cfg.llm.width) and not bool(ar.any())
    tok, m, _ = prefix("mask")
    p = 3 * cfg.tokens_per_image
    assert tok.shape[1] == p + S_TXT and not bool(m[:, :p].any())
    _, m, _ = prefix("full")
    # camera order base, left, right; the right wrist of example 1 is missing
    assert bool(m[1, : 2 * cfg.tokens_per_image].all()) and not bool(m[1, 2 * cfg.tokens_per_image : p].any())
    with unchecked(), pytest.raises(ValueError, match="images must be"):
        model.apply({"params": params}, obs, method=Pi05.embed_prefix, images="blur")


@pytest.mark.slow
def test_compute_loss_matches_manual_flow_loss(setup):
    cfg, model, params, obs, _, _ = setup
    from amc_jax.ops.flow import sample_time

    actions = jax.random.normal(jax.random.key(8), (B, H, cfg.action_dim))
    rng = jax.random.key(9)
    loss = jax.jit(lambda p: model.apply({"params": p}, rng, obs, actions, method=Pi05.compute_loss))(params)
    assert loss.shape == (B, H)
    nr, tr = jax.random.split(rng)
    noise = jax.random.normal(nr, actions.shape)
    t = sample_time(tr, (B,))
    v = forward_fn(model)(params, obs, t[:, None, None] * noise + (1 - t[:, None, None]) * actions, t)
    np.testing.assert_allclose(np.asarray(loss), np.asarray(jnp.mean((v - (noise - actions)) ** 2, -1)), rtol=1e-5)
    grads = jax.jit(jax.grad(lambda p: model.apply({"params": p}, rng, obs, actions, method=Pi05.compute_loss).mean()))(
        params
    )
    gflat = flatten(grads)
    assert all(bool(jnp.isfinite(g).all()) for g in gflat.values())
    assert float(jnp.abs(gflat["PaliGemma/img/embedding/kernel"]).max()) > 0
    assert float(jnp.abs(gflat["PaliGemma/llm/embedder/input_embedding"]).max()) > 0


@pytest.mark.slow
def test_execution_options_do_not_change_outputs(setup):
    """Unrolled layers and remat policies are exact; bfloat16 compute stays close to float32."""
    cfg, model, params, obs, x, _ = setup
    t = jnp.array([0.3, 0.7])
    v = np.asarray(forward_fn(model)(params, obs, x, t))
    v_unrolled = forward_fn(Pi05(cfg.replace(scan=False, remat_policy="dots_saveable")))(params, obs, x, t)
    np.testing.assert_allclose(np.asarray(v_unrolled), v, atol=1e-6)
    v_bf16 = np.asarray(forward_fn(Pi05(cfg.replace(dtype="bfloat16")))(params, obs, x, t), np.float32)
    assert np.abs(v_bf16 - v).max() < 0.05 * np.abs(v).max()


def test_observation_from_batch():
    cfg = tiny_config()
    s = cfg.image_size
    img = np.zeros((B, s, s, 3), np.uint8)
    img[0, 0, 0] = [0, 128, 255]
    batch = {
        "image": {k: img for k in cfg.camera_names},
        "image_mask": {k: np.ones(B, bool) for k in cfg.camera_names},
        "state": np.zeros((B, 32), np.float32),
        "tokenized_prompt": np.zeros((B, S_TXT), np.int64),
        "tokenized_prompt_mask": np.ones((B, S_TXT), bool),
    }
    obs = Observation.from_batch(batch)
    px = np.asarray(obs.images["base_0_rgb"][0, 0, 0])
    np.testing.assert_allclose(px, [-1.0, 128 / 127.5 - 1, 1.0], atol=1e-6)
    assert obs.tokenized_prompt.dtype == jnp.int32 and obs.image_masks["base_0_rgb"].dtype == jnp.bool_
    del batch["state"]
    with pytest.raises(KeyError, match="state"):
        Observation.from_batch(batch)

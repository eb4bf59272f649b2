"""The inference fast paths (`amc_jax.nn.fast_infer`) equal the module methods (the reference) on the tiny variant
with random weights: the VLM pass (scan and loop layers, the KV cache in float32 and bfloat16, fused projections)
and the RTC-clamped Euler loop with the shared-time AdaRMS (two modulations per norm and step, or every step's
hoisted before the loop), the cross-attention folded through the arm tokens, fused QKV / gate-up matmuls, the
attention through `jax.nn.dot_product_attention` and the unrolled step loop, at offset 0 and inside a chunk."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amc_jax.nn import fast_infer
from amc_jax.nn import get_variant
from amc_jax.nn.fast_infer import FastOptions
from amc_jax.nn.pi05 import Observation
from amc_jax.nn.pi05 import param_shapes
from amc_jax.nn.policy import PlainPolicy
from amc_jax.nn.policy import model_from_config
from amc_jax.nn.policy import policy_param_shapes
from amc_jax.typing import unchecked
from tests.nn.conftest import random_params

B, STEPS = 2, 3
FAST = {"xla_backend_optimization_level": 0}
jit = functools.partial(jax.jit, compiler_options=FAST)
EXACT = FastOptions(layers="loop", kv_dtype=None, shared_time=True)
BF16 = FastOptions(layers="loop", kv_dtype="bfloat16", shared_time=True)
UNFUSED = FastOptions(
    layers="loop", kv_dtype=None, fused_qkv=False, fused_mlp=False, hoist_xattn=False, unstack_layers=False
)
SPLIT = FastOptions(layers="loop", kv_dtype=None, split_kv=True)


def _obs(cfg):
    rs = np.random.RandomState(0)
    s = cfg.image_size
    imgs = {n: jnp.asarray(rs.uniform(-1, 1, (B, s, s, 3)), jnp.float32) for n in cfg.camera_names}
    masks = {n: jnp.array([True, i != 1]) for i, n in enumerate(cfg.camera_names)}  # one missing camera
    toks = jnp.asarray(rs.randint(1, cfg.vocab_size, (B, cfg.max_token_len)), jnp.int32)
    tmask = jnp.arange(cfg.max_token_len)[None] < jnp.array([[20], [33]])
    return Observation(imgs, masks, jnp.zeros((B, cfg.action_dim)), toks, tmask)


@pytest.fixture(scope="module")
def amc():
    model = model_from_config(get_variant("tiny"))
    return model, random_params(policy_param_shapes(model))


@pytest.fixture(scope="module")
def plain():
    model = PlainPolicy(get_variant("tiny", amc_xattn=False))
    return model, random_params(param_shapes(model))


def _close(a, b, atol, rtol=0.0):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x, np.float32), np.asarray(y, np.float32), atol=atol, rtol=rtol)


def _bf16_close(a, b, rel=3e-2):
    """bf16 tolerance: the error relative to the reference's scale (bf16 carries 8 mantissa bits)."""
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    assert np.max(np.abs(a - b)) <= rel * max(1.0, float(np.max(np.abs(b)))), np.max(np.abs(a - b))


@pytest.mark.parametrize("layers,fused", [("scan", True), ("loop", True), ("loop", False)])
def test_prefix_pass_equals_encode(amc, layers, fused):
    model, params = amc
    obs = _obs(model.config)
    ref = jit(lambda p, o: model.apply({"params": p}, o, method="encode"))(params, obs)
    f32 = FastOptions(layers=layers, kv_dtype=None, fused_qkv=fused, fused_mlp=fused)
    ours = jit(lambda p, o: fast_infer.prefix_pass(model, p, o, opts=f32))(params, obs)
    _close(ours, ref, atol=1e-5)
    bf = jit(lambda p, o: fast_infer.prefix_pass(model, p, o, opts=FastOptions(layers=layers)))(params, obs)
    assert bf.kv_cache[0].dtype == jnp.bfloat16
    for x, y in zip(bf.kv_cache, ref.kv_cache):
        _bf16_close(x, y, rel=1e-2)


def _denoise_cases(model, params, z_fn, options):
    """(opts, offset, fast chunk, reference chunk, rtc prefix) for every option set at offsets 0 and 20; the
    reference is compiled and run once for all of them."""
    obs = _obs(model.config)
    noise = jax.random.normal(jax.random.key(1), (B, model.config.action_horizon, model.config.action_dim))
    rp = jax.random.normal(jax.random.key(2), noise.shape)

    @jit
    def ref(p, off):
        pre = model.apply({"params": p}, obs, method="encode")
        z = z_fn(p, pre)
        return model.apply({"params": p}, pre, z, noise, num_steps=STEPS, rtc_prefix=rp, rtc_offset=off,
                           method="denoise")  # fmt: skip

    offsets = [jnp.full((B,), off, jnp.int32) for off in (0, 20)]
    refs = [np.asarray(ref(params, o)) for o in offsets]
    for opts in options:

        @jit
        def fast(p, off, opts=opts):
            pre = fast_infer.prefix_pass(model, p, obs, opts=opts)
            z = z_fn(p, pre)
            return fast_infer.denoise(model, p, pre, z, noise, num_steps=STEPS, rtc_prefix=rp, rtc_offset=off,
                                      opts=opts)  # fmt: skip

        for o, r in zip(offsets, refs):
            yield opts, int(o[0]), np.asarray(fast(params, o)), r, np.asarray(rp)


def test_denoise_amc_equals_reference(amc):
    model, params = amc

    def z_fn(p, pre):
        return model.apply({"params": p}, pre, method="coordinates").z_M

    options = (EXACT, UNFUSED, SPLIT, dataclasses.replace(EXACT, unroll_steps=True, step_attention="xla"), BF16)
    for opts, off, ours, ref, rp in _denoise_cases(model, params, z_fn, options):
        assert np.abs(ref).max() > 0.1  # a non-trivial chunk
        if opts is BF16:
            _bf16_close(ours, ref)
            continue
        np.testing.assert_allclose(ours, ref, atol=2e-5, err_msg=f"{opts} offset {off}")
        np.testing.assert_array_equal(ours[:, :off], rp[:, :off])  # the committed steps, bit-identical


def test_folded_cross_attention_is_live(amc):
    """The AMC residual is zero-initialized; with random (nonzero) out-projections the folded cross-attention
    (equal to the reference in the test above) must carry z: two latents give two chunks."""
    model, params = amc
    assert float(jnp.abs(params["PaliGemma"]["llm"]["layers"]["amc_xattn"]["out"]["kernel"]).max()) > 0
    obs = _obs(model.config)
    noise = jax.random.normal(jax.random.key(1), (B, model.config.action_horizon, model.config.action_dim))
    z0 = jnp.zeros((B, 2, model.amc_config.latent_dim)).at[..., 0].set(1.0)
    z1 = jnp.zeros((B, 2, model.amc_config.latent_dim)).at[..., 1].set(1.0)

    @jit
    def run(p, z):
        pre = fast_infer.prefix_pass(model, p, obs, opts=EXACT)
        return fast_infer.denoise(model, p, pre, z, noise, num_steps=STEPS, opts=EXACT)

    assert np.abs(np.asarray(run(params, z0)) - np.asarray(run(params, z1))).max() > 1e-3


def test_denoise_plain_equals_reference_scan_and_per_token(plain):
    model, params = plain
    options = (
        FastOptions(layers="scan", kv_dtype=None, shared_time=False),
        FastOptions(layers="scan", kv_dtype=None, hoist_adarms=True),  # hoisted tables through the layer scan
        FastOptions(layers="loop", kv_dtype=None, hoist_adarms=False),  # two modulations per norm per step
        FastOptions.reference(),
        dataclasses.replace(EXACT, unroll_steps=True),
        EXACT,
    )
    for opts, off, ours, ref, _ in _denoise_cases(model, params, lambda p, pre: None, options):
        np.testing.assert_allclose(ours, ref, atol=2e-5, err_msg=f"{opts} offset {off}")


def test_prepare_params_lays_out_the_expert_once(amc):
    """The fused weights are the two projections side by side (one matmul gives both outputs), added once; a fused
    block on raw parameters names the missing layout."""
    model, params = amc
    prepared = fast_infer.prepare_params(model, params)
    assert fast_infer.prepare_params(model, prepared) is prepared  # idempotent
    layers = prepared["PaliGemma"]["llm"]["layers"]
    x = jax.random.normal(jax.random.key(5), (3, model.config.expert.width))
    wq, wkv = layers["attn"]["q_einsum_1"]["w"][0], layers["attn"]["kv_einsum_1"]["w"][0]
    y = x @ layers["attn"]["qkv_fused_1"][0]
    nq = wq.shape[0] * wq.shape[2]
    np.testing.assert_allclose(y[:, :nq].reshape(3, *wq.shape[::2]), jnp.einsum("TD,NDH->TNH", x, wq), atol=1e-5)
    kv = y[:, nq:].reshape(3, 2, *wkv.shape[1:2], wkv.shape[-1])
    np.testing.assert_allclose(kv, jnp.einsum("TD,CKDH->TCKH", x, wkv), atol=1e-5)
    g = layers["mlp_1"]["gating_einsum"][0]
    both = x @ layers["mlp_1"]["gating_fused"][0]
    np.testing.assert_allclose(both, jnp.concatenate([x @ g[0], x @ g[1]], axis=-1), atol=1e-5)
    block = fast_infer._block(model, FastOptions(), step=True)
    one = jax.tree.map(lambda a: a[0], params["PaliGemma"]["llm"]["layers"])
    tok = jnp.zeros((1, 4, model.config.expert.width))
    with pytest.raises(Exception, match="qkv_fused_1|prepare_params"):
        block.apply({"params": one}, [None, tok], None, jnp.zeros((1, 4), jnp.int32), jnp.ones((1, 4, 4), bool),
                    [None, tok], None, None)  # fmt: skip


def test_unsupported_and_bad_options():
    with unchecked(), pytest.raises(ValueError, match="layers"):
        FastOptions(layers="unroll")
    with pytest.raises(ValueError, match="step_attention"):
        FastOptions(step_attention="flash")
    with pytest.raises(TypeError, match="covers"):
        fast_infer.check_supported(object())

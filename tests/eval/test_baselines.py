"""Baselines: RSS prompt dropout and two-pass guided sampling, ForceVLA late fusion, the baseline configs, and
their evaluation: a trained tiny RSS / route-plain checkpoint (written as before the rename, with route none in its
config asset) through `load_policy` and the steering protocol,
ForceVLA's current-wrench token and RTC refresh in `InferencePolicy` / `RTCRunner`.

The backbone is the tiny pi0.5 with random parameters drawn from its shape tree (no init compile), so every path,
including the zero-initialized ones, is live.
"""

from __future__ import annotations

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amc_jax.eval.baselines import guided_sample_actions
from amc_jax.eval.baselines import null_observation
from amc_jax.eval.baselines import prompt_dropout
from amc_jax.nn import Pi05
from amc_jax.nn import get_variant
from amc_jax.nn import param_shapes
from amc_jax.nn.pi05 import Observation
from amc_jax.typing import unchecked
from tests.nn.conftest import random_params

B, H, S_TXT = 2, 6, 8
CONFIGS = pathlib.Path(__file__).resolve().parents[2] / "configs"


def tiny_config(**kw):
    return get_variant("tiny", action_horizon=H, max_token_len=S_TXT, **kw)


def make_obs(cfg, seed=0, batch=B):
    rs = np.random.RandomState(seed)
    s = cfg.image_size
    return Observation(
        images={k: jnp.asarray(rs.uniform(-1, 1, (batch, s, s, 3)), jnp.float32) for k in cfg.camera_names},
        image_masks={k: jnp.ones((batch,), bool) for k in cfg.camera_names},
        state=jnp.asarray(rs.normal(size=(batch, cfg.action_dim)), jnp.float32),
        tokenized_prompt=jnp.asarray(rs.randint(1, 200, (batch, cfg.max_token_len)), jnp.int32),
        tokenized_prompt_mask=jnp.asarray(np.arange(cfg.max_token_len)[None] < np.array([[5], [8]])[:batch]),
    )


@pytest.fixture(scope="module")
def pi05():
    cfg = tiny_config()
    model = Pi05(cfg)
    return model, random_params(param_shapes(model))


# ------------------------------------------------------------------------------------------- prompt dropout
def test_prompt_dropout_rows_whole_and_rate():
    b, s = 4000, 5
    rs = np.random.RandomState(0)
    tok = jnp.asarray(rs.randint(10, 100, (b, s)), jnp.int32)
    mask = jnp.asarray(rs.uniform(size=(b, s)) < 0.7)
    null_tok = jnp.arange(1, s + 1, dtype=jnp.int32)
    null_mask = jnp.array([True, True, False, False, False])
    t2, m2, dropped = prompt_dropout(tok, mask, null_tok, null_mask, jax.random.key(1), 0.1)
    t2, m2, dropped = np.asarray(t2), np.asarray(m2), np.asarray(dropped)
    np.testing.assert_array_equal(t2[dropped], np.broadcast_to(np.asarray(null_tok), (dropped.sum(), s)))
    np.testing.assert_array_equal(m2[dropped], np.broadcast_to(np.asarray(null_mask), (dropped.sum(), s)))
    np.testing.assert_array_equal(t2[~dropped], np.asarray(tok)[~dropped])
    np.testing.assert_array_equal(m2[~dropped], np.asarray(mask)[~dropped])
    # binomial(4000, 0.1): sd = 19; 5 sd either side
    assert abs(int(dropped.sum()) - 400) < 95


def test_prompt_dropout_extremes_and_per_row_null():
    tok = jnp.arange(12, dtype=jnp.int32).reshape(3, 4)
    mask = jnp.ones((3, 4), bool)
    null_tok = -jnp.arange(12, dtype=jnp.int32).reshape(3, 4)
    null_mask = jnp.zeros((3, 4), bool)
    t0, m0, d0 = prompt_dropout(tok, mask, null_tok, null_mask, jax.random.key(0), 0.0)
    np.testing.assert_array_equal(t0, tok)
    assert not np.any(d0)
    t1, m1, d1 = prompt_dropout(tok, mask, null_tok, null_mask, jax.random.key(0), 1.0)
    np.testing.assert_array_equal(t1, null_tok)
    np.testing.assert_array_equal(m1, null_mask)
    assert np.all(d1)


def test_prompt_dropout_bad_input():
    tok, mask = jnp.zeros((2, 4), jnp.int32), jnp.ones((2, 4), bool)
    with pytest.raises(ValueError, match="p must be in"):
        prompt_dropout(tok, mask, tok[0], mask[0], jax.random.key(0), 1.5)
    with unchecked():  # wrong shapes: the annotations would answer first
        with pytest.raises(ValueError, match="null_tokens"):
            prompt_dropout(tok, mask, jnp.zeros((3,), jnp.int32), mask[0], jax.random.key(0), 0.1)
        with pytest.raises(ValueError, match=r"\(B, S\)"):
            prompt_dropout(tok, mask[:, :3], tok[0], mask[0], jax.random.key(0), 0.1)


# ------------------------------------------------------------------------------------------- guided sampling
def _null(cfg):
    null_tok = jnp.full((cfg.max_token_len,), 3, jnp.int32)
    null_mask = jnp.arange(cfg.max_token_len) < 2
    return null_tok, null_mask


@pytest.mark.slow  # 10-25 s on the shared 2-core CPU under load (tiny model compiles)
def test_guided_sampler_limits_exact(pi05):
    model, params = pi05
    cfg = model.config
    obs = make_obs(cfg)
    null_obs = null_observation(obs, *_null(cfg))
    noise = jax.random.normal(jax.random.key(3), (B, H, cfg.action_dim))

    plain = jax.jit(lambda p, o, n: model.apply({"params": p}, None, o, noise=n, num_steps=4, method="sample_actions"))
    guided = jax.jit(lambda p, o, u, n, g: guided_sample_actions(model, p, o, u, n, gamma=g, num_steps=4))
    cond = np.asarray(plain(params, obs, noise))
    uncond = np.asarray(plain(params, null_obs, noise))
    assert np.max(np.abs(cond - uncond)) > 1e-3  # the prompt matters, so the checks below can fail
    np.testing.assert_array_equal(np.asarray(guided(params, obs, null_obs, noise, 1.0)), cond)
    np.testing.assert_array_equal(np.asarray(guided(params, obs, null_obs, noise, 0.0)), uncond)
    g125 = np.asarray(guided(params, obs, null_obs, noise, 1.25))
    assert np.max(np.abs(g125 - cond)) > 1e-4


@pytest.mark.slow  # 10-25 s on the shared 2-core CPU under load (tiny model compiles)
def test_guided_sampler_one_step_is_extrapolation(pi05):
    """One Euler step from t=1: x0 = noise - (gamma v_c + (1 - gamma) v_u), v from the uncached full pass."""
    model, params = pi05
    cfg = model.config
    obs = make_obs(cfg, seed=1)
    null_obs = null_observation(obs, *_null(cfg))
    noise = jax.random.normal(jax.random.key(4), (B, H, cfg.action_dim))
    t = jnp.ones((B,))
    v_c = np.asarray(model.apply({"params": params}, obs, noise, t, method="forward_full"), np.float64)
    v_u = np.asarray(model.apply({"params": params}, null_obs, noise, t, method="forward_full"), np.float64)
    gamma = 1.25
    want = np.asarray(noise, np.float64) - (v_u + gamma * (v_c - v_u))
    got = guided_sample_actions(model, params, obs, null_obs, noise, gamma=gamma, num_steps=1)
    np.testing.assert_allclose(np.asarray(got), want, atol=2e-5, rtol=1e-5)


def test_guided_sampler_bad_input(pi05):
    model, params = pi05
    cfg = model.config
    obs = make_obs(cfg)
    with pytest.raises(ValueError, match="noise must be"):
        guided_sample_actions(model, params, obs, obs, jnp.zeros((B, H + 1, cfg.action_dim)))
    with pytest.raises(ValueError, match="num_steps"):
        guided_sample_actions(model, params, obs, obs, jnp.zeros((B, H, cfg.action_dim)), num_steps=0)
    with pytest.raises(ValueError, match="null_tokens"):
        null_observation(obs, jnp.zeros((S_TXT + 1,), jnp.int32), jnp.ones((S_TXT + 1,), bool))


# ------------------------------------------------------------------------------------------- ForceVLA
from amc_jax.nn.forcevla import TopOneMoE  # noqa: E402
from amc_jax.nn.forcevla import forcevla_from_variant  # noqa: E402
from amc_jax.nn.forcevla import top1_route  # noqa: E402
from amc_jax.nn.routes import sample as route_sample  # noqa: E402


def test_top1_moe_matches_brute_force():
    rs = np.random.RandomState(0)
    x = jnp.asarray(rs.normal(size=(3, 7, 16)), jnp.float32)
    moe = TopOneMoE(num_experts=4, hidden=24)
    params = moe.init(jax.random.key(0), x)["params"]
    params = jax.tree.map(lambda p: p + 0.1 * jnp.asarray(rs.normal(size=p.shape), p.dtype), params)
    y, onehot = moe.apply({"params": params}, x)
    p64 = jax.tree.map(lambda a: np.asarray(a, np.float64), params)
    xn = np.asarray(x, np.float64)
    want = np.zeros_like(xn)
    chosen = np.zeros(xn.shape[:2], int)
    from scipy.special import erf

    for b in range(3):
        for s in range(7):
            logits = xn[b, s] @ p64["router"]["kernel"]
            probs = np.exp(logits - logits.max())
            probs /= probs.sum()
            e = int(np.argmax(probs))
            chosen[b, s] = e
            pre = xn[b, s] @ p64["w_in"][e] + p64["b_in"][e]
            h = 0.5 * pre * (1 + erf(pre / np.sqrt(2)))  # exact GELU
            want[b, s] = probs[e] * (h @ p64["w_out"][e] + p64["b_out"][e])
    onehot = np.asarray(onehot)
    np.testing.assert_array_equal(onehot.sum(-1), 1.0)  # exactly one expert per token
    np.testing.assert_array_equal(onehot.argmax(-1), chosen)
    assert len(np.unique(chosen)) > 1  # the router is not degenerate, so the check can fail
    # flax's gelu is the tanh approximation by default: allow its ~1e-3 relative deviation
    np.testing.assert_allclose(np.asarray(y), want, atol=5e-3, rtol=5e-3)


def test_top1_route_gate():
    logits = jnp.array([[0.0, 2.0, 1.0, -1.0], [3.0, 3.0, 0.0, 0.0]])
    onehot, gate = top1_route(logits)
    np.testing.assert_array_equal(onehot, [[0, 1, 0, 0], [1, 0, 0, 0]])  # ties: the first expert
    p = np.exp(np.asarray(logits, np.float64))
    p /= p.sum(-1, keepdims=True)
    np.testing.assert_allclose(gate, [p[0, 1], p[1, 0]], rtol=1e-6)


@pytest.fixture(scope="module")
def forcevla():
    model = forcevla_from_variant("tiny", force_dim=12, action_horizon=H, max_token_len=S_TXT)
    params = random_params(param_shapes(model), seed=5)
    return model, params


def _apply(model, params, *args, method, **kw):
    return model.apply({"params": params}, *args, method=method, **kw)


@pytest.mark.slow  # 10-25 s on the shared 2-core CPU under load (tiny model compiles)
def test_forcevla_shapes_and_routes(forcevla):
    model, params = forcevla
    cfg = model.config
    assert set(params["force"]) == {"adapter"}
    obs = make_obs(cfg)
    wrench = jax.random.normal(jax.random.key(1), (B, 2, 6))
    prefix = _apply(model, params, obs, wrench=wrench, method="encode")
    assert prefix.fusion.shape == (B, H, cfg.expert.width)
    x = jax.random.normal(jax.random.key(2), (B, H, cfg.action_dim))
    v = _apply(model, params, prefix, x, jnp.full((B,), 0.5), method="velocity")
    assert v.shape == (B, H, cfg.action_dim)

    def routes(mdl, o, w):
        p_tok, p_mask, p_ar = mdl.embed_prefix(o)
        _, hidden = mdl.prefix_kv(p_tok, p_mask, p_ar, return_hidden=True)
        return mdl.fuse(hidden, p_mask, w, return_routes=True)[1]

    r = np.asarray(model.apply({"params": params}, obs, wrench, method=routes))
    assert r.shape == (B, cfg.prefix_len + 1, 4)
    np.testing.assert_array_equal(r.sum(-1), 1.0)
    loss = _apply(model, params, jax.random.key(0), obs, x, wrench=wrench, method="compute_loss")
    assert loss.shape == (B, H) and np.all(np.isfinite(loss))
    with pytest.raises(ValueError, match="channels"):
        _apply(model, params, obs, wrench=jnp.zeros((B, 6)), method="encode")


@pytest.mark.slow  # 10-25 s on the shared 2-core CPU under load (tiny model compiles)
def test_forcevla_zero_force_ablation(forcevla):
    model, params = forcevla
    obs = make_obs(model.config)
    x = jax.random.normal(jax.random.key(2), (B, H, model.config.action_dim))
    t = jnp.full((B,), 0.7)
    v_none = _apply(model, params, obs, x, t, method="forward_force")
    v_zero = _apply(model, params, obs, x, t, wrench=jnp.zeros((B, 12)), method="forward_force")
    v_f = _apply(model, params, obs, x, t, wrench=3.0 * jnp.ones((B, 12)), method="forward_force")
    np.testing.assert_array_equal(v_none, v_zero)
    assert np.max(np.abs(np.asarray(v_f) - np.asarray(v_zero))) > 1e-4  # force reaches the actions
    # the cached path (encode + velocity) agrees with the joint training pass
    prefix = _apply(model, params, obs, wrench=3.0 * jnp.ones((B, 12)), method="encode")
    v_c = _apply(model, params, prefix, x, t, method="velocity")
    np.testing.assert_allclose(v_c, v_f, atol=1e-4, rtol=1e-4)


@pytest.mark.slow  # 10-25 s on the shared 2-core CPU under load (tiny model compiles)
def test_forcevla_zero_out_proj_is_plain_backbone(forcevla):
    model, params = forcevla
    cfg = model.config
    adapter = dict(params["force"]["adapter"])
    adapter["out_proj"] = jax.tree.map(jnp.zeros_like, adapter["out_proj"])
    params0 = {**params, "force": {"adapter": adapter}}
    backbone = {k: v for k, v in params.items() if k != "force"}
    plain = Pi05(cfg)
    obs = make_obs(cfg, seed=2)
    x = jax.random.normal(jax.random.key(3), (B, H, cfg.action_dim))
    t = jnp.full((B,), 0.3)
    wrench = jax.random.normal(jax.random.key(4), (B, 12))
    prefix = _apply(model, params0, obs, wrench=wrench, method="encode")
    got = _apply(model, params0, prefix, x, t, method="velocity")

    def plain_v(mdl, o, x, t):
        p_tok, p_mask, p_ar = mdl.embed_prefix(o)
        return mdl.denoise_step(mdl.prefix_kv(p_tok, p_mask, p_ar), p_mask, x, t)

    want = plain.apply({"params": backbone}, obs, x, t, method=plain_v)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    # and the sampler equals the plain pi0.5 sampler, also through the evaluation code's Euler loop
    noise = jax.random.normal(jax.random.key(6), (B, H, cfg.action_dim))
    s_plain = plain.apply({"params": backbone}, None, obs, noise=noise, num_steps=3, method="sample_actions")
    s_fv = _apply(model, params0, None, obs, wrench=wrench, noise=noise, num_steps=3, method="sample_actions")
    np.testing.assert_allclose(s_fv, s_plain, atol=1e-5, rtol=1e-5)
    s_eval = route_sample(model, params0, prefix, None, noise, jnp.zeros_like(noise), 0, 3)
    np.testing.assert_allclose(s_eval, s_plain, atol=1e-5, rtol=1e-5)


# ------------------------------------------------------------------------------------------- configs
from amc_jax.config import ConfigError  # noqa: E402
from amc_jax.config import load_config  # noqa: E402
from amc_jax.ops.dct import dct_lowpass  # noqa: E402
from amc_jax.training.train_config import plain_flow  # noqa: E402

AMC_WEIGHTS = ("w_two_way", "w_top2", "w_teacher", "w_top5", "w_cone", "w_cf")


def _cfg(spec):
    return load_config(str(CONFIGS / spec))


@pytest.mark.parametrize("spec", ["baseline_pi05.py:tiny", "baseline_rss.py:tiny", "baseline_forcevla.py:tiny"])
def test_zm_baselines_match_zm_budget_with_plain_flow(spec):
    cfg, zm = _cfg(spec), _cfg("zm.py:tiny")
    assert cfg.stage == "zm" and cfg.data.vision
    for f in ("num_steps", "batch_size", "peak_lr", "min_lr", "warmup_steps", "model_variant"):
        assert getattr(cfg, f) == getattr(zm, f), f
    assert cfg.data.replace(prompt_dropout=0.0) == zm.data  # same data (RSS adds its training-time prompt dropout)
    assert cfg.route == ("forcevla" if "forcevla" in spec else "plain")
    assert all(getattr(cfg.loss, w) == 0.0 for w in AMC_WEIGHTS)
    assert any(getattr(zm.loss, w) > 0 for w in AMC_WEIGHTS)
    assert cfg.cf_from_frac is None and cfg.stabilize_from_frac is None
    assert zm.cf_from_frac is not None
    assert cfg.name.startswith("baseline_") and cfg.name.endswith("_tiny")


def test_la4vla_stages():
    la, vla = (
        _cfg("baseline_la4vla.py:stage=la,variant=tiny"),
        _cfg("baseline_la4vla.py:stage=vla,variant=tiny,steps=7"),
    )
    zt = _cfg("zt.py:tiny")
    assert la.stage == "zt" and not la.data.vision and la.num_steps == zt.num_steps
    assert all(getattr(la.loss, w) == 0.0 for w in AMC_WEIGHTS)
    assert la.data.dct_k == la.data.action_horizon
    assert la.route == vla.route == "plain" and la.vision_free_images == "mask"
    assert vla.stage == "zm" and vla.data.vision and vla.num_steps == 7
    with pytest.raises(ValueError, match="stage must be one of"):
        _cfg("baseline_la4vla.py:stage=xx")
    with pytest.raises(ConfigError):
        _cfg("baseline_la4vla.py:stage=la,bogus=1")


def test_untruncated_dct_is_identity():
    """plain_flow on z_T keeps all H DCT modes, so the z_T flow target is the action chunk itself."""
    y = np.random.RandomState(0).normal(size=(3, 50, 4))
    np.testing.assert_allclose(dct_lowpass(y, 50, axis=1), y, atol=1e-10)
    assert np.max(np.abs(dct_lowpass(y, 3, axis=1) - y)) > 0.1


def test_plain_flow_rejects_force_stages():
    with pytest.raises(ValueError, match="zt or zm"):
        plain_flow(_cfg("b2.py:tiny"), "x")


# ------------------------------------------------------------------------------------------- evaluation of baselines
from amc_jax.data.norm import normalize  # noqa: E402
from amc_jax.data.transforms import NULL_PROMPT  # noqa: E402
from amc_jax.data.transforms import Tokenize  # noqa: E402
from amc_jax.eval import steering as st  # noqa: E402
from amc_jax.eval.cli import EvalConfig  # noqa: E402
from amc_jax.eval.cli import load_policy  # noqa: E402
from amc_jax.eval.policy import InferenceConfig  # noqa: E402
from amc_jax.eval.policy import InferencePolicy  # noqa: E402
from amc_jax.eval.policy import RTCRunner  # noqa: E402
from amc_jax.eval.policy import WrenchHistory  # noqa: E402
from tests.eval.conftest import FAST  # noqa: E402
from tests.eval.conftest import fake_obs  # noqa: E402

QUICK = st.SteeringConfig(num_clusters=1, states_per_cluster=1, min_support=1, max_states=1)


@pytest.fixture(scope="module")
def eval_stats():
    from amc_jax.data.norm import NormStats
    from tests.eval.conftest import _stats

    return NormStats({"state": _stats(16, -1.5, 1.5), "actions": _stats(16, -0.3, 0.3),
                      "wrench": _stats(6, -20.0, 20.0)})  # fmt: skip


@pytest.fixture(scope="module")
def rss_checkpoint(tmp_path_factory, eval_stats):
    """A tiny RSS checkpoint as the trainer wrote it before the route rename (params + the config / norm-stats
    assets, the config saying route none), with random parameters (every path live; training it is covered by
    tests/training/test_baselines.py), and a dataset dir."""
    import optax

    from amc_jax.config import config_to_dict
    from amc_jax.nn.routes import build_model
    from amc_jax.training.checkpoints import Checkpointer
    from amc_jax.training.state import TrainState

    root = tmp_path_factory.mktemp("rss")
    cfg = load_config(str(CONFIGS / "baseline_rss.py:tiny"))
    _, _, shapes = build_model(cfg)
    params = random_params(shapes, seed=3)
    state = TrainState(step=jnp.int32(1), params=params, opt_state={"count": jnp.zeros((), jnp.int32)},
                       ema_params=None, tx=optax.identity())  # fmt: skip
    ck = Checkpointer(root / "ckpt" / "checkpoints", async_save=False)
    old_config = {**config_to_dict(cfg), "route": "none"}  # the plain route's name before the rename
    ck.save(state, assets={"config": old_config, "norm_stats": eval_stats.to_json()})
    ck.wait()
    ck.close()
    (root / "data").mkdir()
    return root / "ckpt", root / "data"


def _memory_dataset():
    from tests.data.conftest import MemoryDataset

    ds = MemoryDataset([12, 10], ["train", "train"], ["plug", "plug"])
    n = ds.num_frames
    atoms = np.full((n, 2, 2), -1, np.int32)
    atoms[:, :, 0] = 4  # "+z" on both arms everywhere: one supported single mode per arm
    return ds, {"label_kind": np.ones((n, 2), np.int32), "label_atoms": atoms}


@pytest.mark.slow  # compiles the tiny backbone's samplers (~20 s on the shared 2-core CPU)
def test_rss_and_plain_checkpoints_run_the_steering_protocol(rss_checkpoint, tmp_path):
    ckpt, data = rss_checkpoint
    ecfg = EvalConfig(num_steps=2, xla_opt_level=0)
    rss, cfg = load_policy(str(ckpt), str(data), ecfg, use_force=False)
    assert cfg.route == "plain" and rss.route == "plain" and rss.cfg.guidance == 1.25  # from the checkpoint config
    assert not any(k in rss.params for k in ("amc", "force"))
    plain_cfg = dataclasses.replace(rss.cfg, guidance=None)
    plain = InferencePolicy(rss.model, rss.params, rss.stats, rss.tokenizer, plain_cfg, compiler_options=FAST)

    # the null prompt the guided sampler feeds is exactly the training pipeline's dropped prompt
    o = fake_obs(np.random.default_rng(0), wrench=False)
    obs_null, _ = rss.observation([o], [NULL_PROMPT])
    state16 = np.asarray(normalize(np.asarray(o["state"], np.float32), rss.stats["state"]))
    train_side = Tokenize(rss.tokenizer, max_len=cfg.data.max_token_len)({"prompt": NULL_PROMPT, "state": state16})
    np.testing.assert_array_equal(np.asarray(obs_null.tokenized_prompt[0]), train_side["tokenized_prompt"])
    np.testing.assert_array_equal(np.asarray(obs_null.tokenized_prompt_mask[0]), train_side["tokenized_prompt_mask"])

    noise = rss.noise(jax.random.key(1), 1)[0]
    prompts = ["move the right arm up", "move the left arm forward"]
    a_plain = plain.infer_batch([o] * 2, prompts, noise=noise)
    a_rss = rss.infer_batch([o] * 2, prompts, noise=noise)
    one, _ = load_policy(str(ckpt), str(data), dataclasses.replace(ecfg, guidance=1.0), use_force=False)
    np.testing.assert_allclose(one.infer_batch([o] * 2, prompts, noise=noise), a_plain, atol=1e-5)  # gamma 1 = plain
    assert np.max(np.abs(a_rss - a_plain)) > 1e-6  # the null-prompt pass is used
    with pytest.raises(ValueError, match="z_M"):
        rss.infer_batch([o], prompts[:1], noise=noise, z_override=np.zeros((1, 2, 32)))

    # RTC on the guided sampler: the executed prefix stays bit-identical, the suffix is regenerated
    runner = RTCRunner(rss)
    c0 = runner.start(o, prompts[0], None, noise=noise)
    c10 = runner.update(10, None)
    np.testing.assert_array_equal(c10[:10], c0[:10])
    assert np.all(np.isfinite(c10))

    ds, labels = _memory_dataset()
    for name, pol in (("rss", rss), ("plain", plain)):
        res = st.run_on_dataset(pol, ds, tmp_path / name, QUICK, labels=labels)
        assert len(res["records"]) == 2 and (tmp_path / name / "steering.md").exists()  # one state x two arms
        assert all(np.all(np.isfinite(r["disp"])) and r["prompt"] for r in res["records"])


@pytest.fixture(scope="module")
def forcevla_policy(eval_stats):
    stats = eval_stats
    model = forcevla_from_variant("tiny", force_dim=12)
    params = random_params(param_shapes(model), seed=11)
    cfg = get_variant("tiny")
    from amc_jax.tokenizer import PaligemmaTokenizer

    tok = PaligemmaTokenizer(max_len=cfg.max_token_len)
    icfg = InferenceConfig(route="forcevla", num_steps=2, rtc_offsets=(0, 10))
    return InferencePolicy(model, params, stats, tok, icfg, compiler_options=FAST)


def _history(seed, frames, tail_seed=None, tail_from=None):
    h = WrenchHistory()
    for f in range(frames):
        s = tail_seed if (tail_from is not None and f >= tail_from) else seed
        h.append(fake_obs(np.random.default_rng(1000 * s + f), size=8))
    return h


@pytest.mark.slow  # tiny ForceVLA compiles (~25 s)
def test_forcevla_current_wrench_token_and_rtc_refresh(forcevla_policy):
    pol = forcevla_policy
    anchor = 5
    h = _history(0, anchor + 11)
    win0 = h.windows(anchor, 0, pol.slow_samples, pol.fast_samples, True)
    w0 = np.asarray(pol.current_wrench([win0], 1, 0))
    want = np.asarray(normalize(h.wrench[anchor][-1], pol.stats["wrench"])).reshape(1, 12)  # [right, left] x 6
    np.testing.assert_allclose(w0, want, rtol=1e-6, atol=1e-6)
    win10 = h.windows(anchor, 10, pol.slow_samples, pol.fast_samples, True)
    w10 = np.asarray(pol.current_wrench([win10], 1, 10))
    want10 = np.asarray(normalize(h.wrench[anchor + 10][-1], pol.stats["wrench"])).reshape(1, 12)
    np.testing.assert_allclose(w10, want10, rtol=1e-6, atol=1e-6)

    # two histories equal up to the anchor, different after it: same chunk at the start, the RTC update regenerates
    # the suffix with the newest wrench (the executed prefix bit-identical)
    obs = fake_obs(np.random.default_rng(5), size=8)
    noise = pol.noise(jax.random.key(2), 1)
    out = {}
    for tag, hist in (
        ("a", _history(0, anchor + 11)),
        ("b", _history(0, anchor + 11, tail_seed=9, tail_from=anchor + 1)),
    ):
        r = RTCRunner(pol)
        short = WrenchHistory()
        short.wrench, short.states = hist.wrench[: anchor + 1], hist.states[: anchor + 1]
        c0 = r.start(obs, "move the right arm up", short, noise=noise)
        c10 = r.update(10, hist)
        out[tag] = (c0, c10, r.committed)
        np.testing.assert_array_equal(c10[:10], c0[:10])
        with pytest.raises(ValueError, match="z_M"):
            _ = r.z_m
    np.testing.assert_array_equal(out["a"][0], out["b"][0])
    assert np.max(np.abs(out["a"][1][10:] - out["b"][1][10:])) > 1e-6  # force reaches the regenerated suffix

    # force route off: the token is zero and the history is never read
    off = InferencePolicy(pol.model, pol.params, pol.stats, pol.tokenizer,
                          dataclasses.replace(pol.cfg, use_force=False), compiler_options=FAST)  # fmt: skip
    np.testing.assert_array_equal(np.asarray(off.current_wrench([win0], 1, 0)), np.zeros((1, 12)))
    a = off.infer(obs, "move the right arm up", noise=noise[0])
    b = off.infer(obs, "move the right arm up", noise=noise[0], force_windows=win0)
    np.testing.assert_array_equal(a, b)


def test_inference_config_routes():
    with pytest.raises(ValueError, match="route"):
        InferenceConfig(route="pi0")
    with pytest.raises(ValueError, match="guidance"):
        InferenceConfig(route="forcevla", guidance=1.25)

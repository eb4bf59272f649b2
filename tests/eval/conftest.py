"""Shared fixtures for the eval tests: a tiny random-init AMCPolicy made "trained-like" (open cross-attention,
open AdaRMS gates, a non-zero force adapter) so that prompts, z and wrench all change the sampled actions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amc_jax.data.norm import KeyStats
from amc_jax.data.norm import NormStats
from amc_jax.nn import get_variant
from amc_jax.nn.policy import init_policy_params
from amc_jax.nn.policy import model_from_config
from amc_jax.tokenizer import PaligemmaTokenizer

FAST = {"xla_backend_optimization_level": 0}  # CPU tests: compile fast, run slower (tiny shapes)


def loud_params(params, scale=0.5):
    layers = dict(params["PaliGemma"]["llm"]["layers"])
    x = layers["amc_xattn"]
    layers["amc_xattn"] = {
        **x,
        "out": {**x["out"], "kernel": scale * jax.random.normal(jax.random.key(42), x["out"]["kernel"].shape)},
    }
    for norm in ("pre_attention_norm_1", "pre_ffw_norm_1"):
        d = layers[norm]["Dense_0"]
        layers[norm] = {"Dense_0": {**d, "bias": jnp.full_like(d["bias"], 0.5)}}
    llm = {**params["PaliGemma"]["llm"], "layers": layers}
    force = dict(params["force"])
    ad = dict(force["adapter"])
    w_o = ad["w_o"]
    ad["w_o"] = {**w_o, "kernel": 0.3 * jax.random.normal(jax.random.key(7), w_o["kernel"].shape)}
    force["adapter"] = ad
    return {**params, "PaliGemma": {**params["PaliGemma"], "llm": llm}, "force": force}


def _stats(d, lo, hi):
    lo, hi = np.broadcast_to(lo, (d,)).astype(float), np.broadcast_to(hi, (d,)).astype(float)
    return KeyStats(q01=lo, q99=hi, mean=(lo + hi) / 2, std=(hi - lo) / 4)


@pytest.fixture(scope="session")
def tiny():
    cfg = get_variant("tiny")
    model = model_from_config(cfg)
    params = jax.jit(lambda r: init_policy_params(model, r, 1), compiler_options=FAST)(jax.random.key(0))
    params = jax.tree.map(np.asarray, loud_params(params))
    stats = NormStats({"state": _stats(16, -1.5, 1.5), "actions": _stats(16, -0.3, 0.3),
                       "wrench": _stats(6, -20.0, 20.0)})  # fmt: skip
    tok = PaligemmaTokenizer(max_len=cfg.max_token_len)
    return model, params, stats, tok


def fake_obs(rng: np.random.Generator, size=24, wrench=True) -> dict:
    state = rng.uniform(-0.6, 0.6, 16).astype(np.float32)
    state[[7, 15]] = rng.uniform(0, 1, 2)
    o = {"state": state, "images": {n: rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
                                    for n in ("base", "left_wrist", "right_wrist")}}  # fmt: skip
    if wrench:
        o["wrench"] = rng.normal(0, 5, (4, 2, 6)).astype(np.float32)
    return o

"""Baselines of the paper's comparison (Sec. "Baselines and Metrics"): same data, same budget, each a config.

baseline         config                               differs from AMC / fidelity notes
---------------  -----------------------------------  ---------------------------------------------------------------
fine-tuned pi0.5 configs/baseline_pi05.py             route "plain": the plain pi0.5 backbone (no AMC heads, no
                                                      cross-attention residual, no force route), z_M-stage recipe,
                                                      plain flow loss on the full observation: no teacher / Top-5 /
                                                      cone / L_cf terms, no final continuation or stabilization.
LA4VLA-style     configs/baseline_la4vla.py           route "plain", vision-MASKED atomic pretraining (image slots
                 :stage=la then :stage=vla            kept, padding mask 0) with a plain flow loss, then
                                                      conventional full-observation training. Original: InternVL3-1B
                                                      + GR00T-style head on LA-33K (DROID), 10k head-only + 80k
                                                      LM+head steps; ours: pi0.5, our data, our stage budgets.
RSS              configs/baseline_rss.py              route "plain", 10% prompt dropout to the null prompt "" in the
                 + guided_sample_actions              data pipeline (`DataConfig.prompt_dropout`; `prompt_dropout`
                                                      below is the same rule on token arrays), two-pass guided
                                                      sampling at evaluation (`TrainConfig.guidance`) with gamma 1.25
                                                      (the paper's best for pi0.5; code default 1.5). MCSI (LLM
                                                      paraphrase averaging) is not reproduced.
ForceVLA         configs/baseline_forcevla.py         route "forcevla": force token from the current wrench (newest
                 + amc_jax.nn.forcevla                slow-window sample), late fusion (1 encoder block + top-1 MoE,
                                                      4 experts) ADDED to the action expert output
                                                      before action_out_proj; force never enters its attention.
                                                      Original on pi0 (13-D state); ours on pi0.5. Plain top-1
                                                      softmax router, unbounded capacity, instead of flaxformer's
                                                      TokensChooseScatterRouter (jitter 0.01, capacity factor 1.0).

Guided sampling (RSS "RAS"): two prefix passes (the conditional prompt and the null prompt) give two KV caches; at
each Euler step v = v_uncond + gamma (v_cond - v_uncond), `amc_jax.ops.flow.guided_velocity` (the one statement of
the mix, exact at gamma = 1 and 0). It is one more `velocity_fn` of the one integrator,
`amc_jax.ops.flow.euler_integrate`; the inference path's version on cached prefixes, RTC clamp included, is the plain
route's `guided_sample` (`amc_jax.nn.routes`).

The recipe constants (`RSS_GAMMA`, `RSS_PROMPT_DROPOUT`) live with the route registry (`amc_jax.nn.routes`) and the
config helper `plain_flow` with `TrainConfig` (`amc_jax.training.train_config`), so configs need not import eval.

Axis legend: B batch, S prompt tokens, H action horizon, A action dim (32).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jaxtyping import Array
from jaxtyping import Bool
from jaxtyping import Float
from jaxtyping import Int

from amc_jax.nn.pi05 import Observation
from amc_jax.nn.pi05 import Pi05
from amc_jax.nn.routes import RSS_GAMMA
from amc_jax.nn.routes import RSS_PROMPT_DROPOUT
from amc_jax.ops.flow import euler_integrate
from amc_jax.ops.flow import guided_velocity

__all__ = [
    "RSS_GAMMA",
    "RSS_PROMPT_DROPOUT",
    "guided_sample_actions",
    "null_observation",
    "prompt_dropout",
]


def _broadcast_null(x: Array, like: Array, name: str) -> Array:
    x = jnp.asarray(x)
    if x.shape == like.shape[1:]:
        x = jnp.broadcast_to(x[None], like.shape)
    if x.shape != like.shape:
        raise ValueError(f"{name} must have shape (S,) = {like.shape[1:]} or (B, S) = {like.shape}, got {x.shape}")
    return x


def prompt_dropout(
    tokens: Int[Array, "B S"],
    mask: Bool[Array, "B S"],
    null_tokens: Int[Array, " S"] | Int[Array, "B S"],
    null_mask: Bool[Array, " S"] | Bool[Array, "B S"],
    rng,
    p: float = RSS_PROMPT_DROPOUT,
) -> tuple[Int[Array, "B S"], Bool[Array, "B S"], Bool[Array, " B"]]:
    """RSS classifier-free training: each example's whole prompt becomes the null prompt with probability p.

    Returns (tokens, mask, dropped). A row is either kept entirely or replaced entirely (never mixed), so the
    null prompt the model learns is exactly the one `guided_sample_actions` feeds at inference. With the pi0.5
    prompt (task text + discretized state) the caller decides what the null prompt keeps, e.g. the state part.
    """
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"prompt_dropout: p must be in [0, 1], got {p}")
    tokens, mask = jnp.asarray(tokens), jnp.asarray(mask, bool)
    if tokens.ndim != 2 or mask.shape != tokens.shape:
        raise ValueError(f"prompt_dropout: tokens and mask must both be (B, S), got {tokens.shape} and {mask.shape}")
    null_tokens = _broadcast_null(null_tokens, tokens, "null_tokens").astype(tokens.dtype)
    null_mask = _broadcast_null(null_mask, mask, "null_mask").astype(bool)
    dropped = jax.random.uniform(rng, (tokens.shape[0],)) < p
    return (
        jnp.where(dropped[:, None], null_tokens, tokens),
        jnp.where(dropped[:, None], null_mask, mask),
        dropped,
    )


def null_observation(obs: Observation, null_tokens, null_mask) -> Observation:
    """The same observation with the prompt replaced by the null prompt ((S,) or (B, S))."""
    tok = _broadcast_null(null_tokens, obs.tokenized_prompt, "null_tokens").astype(obs.tokenized_prompt.dtype)
    msk = _broadcast_null(null_mask, obs.tokenized_prompt_mask, "null_mask").astype(bool)
    return dataclasses.replace(obs, tokenized_prompt=tok, tokenized_prompt_mask=msk)


def _prefix(mdl: Pi05, obs: Observation, images: str):
    p_tok, p_mask, p_ar = mdl.embed_prefix(obs, images=images)
    return mdl.prefix_kv(p_tok, p_mask, p_ar), p_mask


def _velocity(mdl: Pi05, kv, p_mask, x, t, xattn_cond):
    return mdl.denoise_step(kv, p_mask, x, t, xattn_cond=xattn_cond)


def guided_sample_actions(
    model: Pi05,
    params,
    obs: Observation,
    null_obs: Observation,
    noise: Float[Array, "B H A"],
    *,
    gamma: float | Float[Array, ""] = RSS_GAMMA,
    num_steps: int = 10,
    images: str = "full",
    xattn_cond=None,
) -> Float[Array, "B H A"]:
    """Two-pass guided Euler sampling t = 1 -> 0 (RSS): v = gamma v(prompt) + (1 - gamma) v(null prompt).

    `model` is a `Pi05` (or subclass, e.g. `AMCPolicy` used as its backbone with `xattn_cond`), `params` its
    parameter dict; `obs` and `null_obs` differ only in the prompt (`null_observation`). Each prefix runs once (two
    KV caches); every Euler step runs the action expert twice. Same time grid and update as `Pi05.sample_actions`.
    """
    if num_steps < 1:
        raise ValueError(f"guided_sample_actions: num_steps must be >= 1, got {num_steps}")
    c = model.config
    b = obs.tokenized_prompt.shape[0]
    if noise.shape != (b, c.action_horizon, c.action_dim):
        raise ValueError(f"noise must be (B, H, A) = {(b, c.action_horizon, c.action_dim)}, got {noise.shape}")
    if null_obs.tokenized_prompt.shape[0] != b:
        raise ValueError(f"null_obs batch {null_obs.tokenized_prompt.shape[0]} != obs batch {b}")
    variables = {"params": params}
    kv_c, m_c = model.apply(variables, obs, images, method=_prefix)
    kv_u, m_u = model.apply(variables, null_obs, images, method=_prefix)

    def velocity_fn(x, t):
        v_c = model.apply(variables, kv_c, m_c, x, t, xattn_cond, method=_velocity)
        v_u = model.apply(variables, kv_u, m_u, x, t, xattn_cond, method=_velocity)
        return guided_velocity(v_c, v_u, gamma)

    return euler_integrate(velocity_fn, noise, num_steps)

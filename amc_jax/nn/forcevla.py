"""ForceVLA baseline (Yu et al. 2025) on the pi0.5 backbone: a force token fused late with the VLM output.

The original is built on pi0 (13-D state: TCP pose + gripper + a 6-D world-frame wrench); this reproduction uses the
pi0.5 backbone of `amc_jax.nn.pi05` (discrete state in the prompt, AdaRMS time conditioning) so that every baseline
shares the same VLM, data and action interface. Architecture (related-work.md section 1.4):

  force token  Linear(C -> D_0) of the CURRENT wrench (C = 6 one arm, 12 both arms [right, left])
  fusion       concat([prefix_out (B, S, D_0), force_token (B, 1, D_0)]) -> one pre-LN transformer encoder block
               (bidirectional, padding-masked) -> top-1 MoE with 4 experts -> Dense(D_0 -> D_1)
  injection    the LAST H positions of the fusion output are ADDED to the action expert's final hidden state just
               before `action_out_proj`; force never enters the action expert's attention.

The "last H positions" are the last H - 1 prompt slots plus the force token, exactly as the original (its quirk is
kept on purpose for a fair baseline), so S + 1 >= H is required. With right-padded prompts many of those slots are
padding; their backbone outputs are zeroed before the fusion block (they are unspecified otherwise, and differ
between the cached and the joint pass), the block's keys mask them, but they still get outputs as queries.
The fusion depends on the prefix and the wrench only, so it is computed once per chunk in `encode`, with the KV
cache.

Fidelity difference: the original routes with flaxformer's `TokensChooseScatterRouter` (router jitter 0.01, capacity
factor 1.0: tokens over an expert's capacity are dropped and pass through the residual only). Here the router is a
plain top-1 router (softmax gate, the chosen expert's output scaled by its gate probability), capacity unbounded, no
jitter, no load-balancing loss (the original's `compute_loss` shows none either); experts are evaluated densely
and selected with a one-hot mask, which is exact and simple but costs E x the expert FLOPs.

Parameters live under `force/adapter/...` so the stage masks (`amc_jax.training.stages`) claim them
(group force_adapter). Axis legend: B batch, S prefix tokens, H action horizon, A action dim, D_0 VLM width,
D_1 action-expert width, E experts, F expert hidden width, C wrench channels.
"""

from __future__ import annotations

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
from jaxtyping import Array
from jaxtyping import ArrayLike
from jaxtyping import Bool
from jaxtyping import Float

from amc_jax.conventions import WRENCH_DIM
from amc_jax.nn.config import ModelConfig  # also resolves the inherited `config` field at run time
from amc_jax.nn.config import get_variant
from amc_jax.nn.pi05 import ImageMode
from amc_jax.nn.pi05 import Observation
from amc_jax.nn.pi05 import Pi05
from amc_jax.ops.flow import interpolate
from amc_jax.ops.flow import sample_time
from amc_jax.ops.flow import velocity_target

__all__ = ["ForceFusion", "ForceVLA", "ForceVLAPrefix", "TopOneMoE", "current_wrench", "top1_route"]


def current_wrench(wrench_slow: Float[ArrayLike, "B 2 W C"]) -> Float[Array, "B 12"]:
    """The force token's input: the newest 120 Hz sample of the slow window, wrench channels [fx fy fz tx ty tz] of
    both arms flattened [right, left] (the training batch and `InferencePolicy.force_inputs` layout, normalized)."""
    w = jnp.asarray(wrench_slow)
    if w.ndim != 4 or w.shape[1] != 2 or w.shape[-1] < WRENCH_DIM:
        raise ValueError(f"current_wrench: wrench_slow must be (B, 2, W, C >= 6), got {w.shape}")
    return w[:, :, -1, :WRENCH_DIM].reshape(w.shape[0], 2 * WRENCH_DIM).astype(jnp.float32)


def top1_route(logits: Float[Array, "... E"]) -> tuple[Float[Array, "... E"], Float[Array, "..."]]:
    """Plain top-1 routing: one-hot of argmax over experts and the softmax probability of the chosen expert."""
    probs = jax.nn.softmax(logits.astype(jnp.float32), axis=-1)
    choice = jnp.argmax(probs, axis=-1)
    onehot = jax.nn.one_hot(choice, logits.shape[-1], dtype=jnp.float32)
    return onehot, jnp.sum(probs * onehot, axis=-1)


class TopOneMoE(nn.Module):
    """Token-choice top-1 mixture of GELU MLP experts: y = gate(x) * expert_{argmax}(x), capacity unbounded."""

    num_experts: int = 4
    hidden: int = 256

    @nn.compact
    def __call__(self, x: Float[Array, "B S D"]) -> tuple[Float[Array, "B S D"], Float[Array, "B S E"]]:
        d, e, f = x.shape[-1], self.num_experts, self.hidden
        logits = nn.Dense(e, use_bias=False, name="router")(x)
        onehot, gate = top1_route(logits)
        init = nn.initializers.lecun_normal(batch_axis=(0,))
        w_in = self.param("w_in", init, (e, d, f), jnp.float32)
        b_in = self.param("b_in", nn.initializers.zeros, (e, f), jnp.float32)
        w_out = self.param("w_out", init, (e, f, d), jnp.float32)
        b_out = self.param("b_out", nn.initializers.zeros, (e, d), jnp.float32)
        h = nn.gelu(jnp.einsum("bsd,edf->bsef", x, w_in) + b_in)
        y_all = jnp.einsum("bsef,efd->bsed", h, w_out) + b_out  # every expert on every token (dense dispatch)
        y = jnp.einsum("bse,bsed->bsd", onehot * gate[..., None], y_all)
        return y, onehot


class ForceFusion(nn.Module):
    """Force token + one encoder block + top-1 MoE + Dense to the action-expert width (ForceVLA's LIMoE fusion)."""

    out_width: int  # D_1
    num_heads: int = 8
    mlp_dim: int = 256
    num_experts: int = 4
    expert_dim: int = 256

    @nn.compact
    def __call__(
        self, prefix_out: Float[Array, "B S D"], prefix_mask: Bool[Array, "B S"], wrench: Float[Array, "B C"]
    ) -> tuple[Float[Array, "B T E2"], Float[Array, "B T E"]]:
        d = prefix_out.shape[-1]
        # padded prompt slots: their backbone outputs are unspecified (they differ between the cached prefix pass
        # and the joint training pass), yet they fall in the last H positions; zero them so both paths agree
        x = jnp.where(prefix_mask[..., None], prefix_out.astype(jnp.float32), 0.0)
        force_token = nn.Dense(d, name="force_proj")(wrench.astype(jnp.float32))[:, None, :]
        x = jnp.concatenate([x, force_token], axis=1)
        mask = jnp.concatenate([prefix_mask, jnp.ones((x.shape[0], 1), bool)], axis=1)
        attn_mask = nn.make_attention_mask(mask, mask)
        y = nn.LayerNorm(name="ln_attn")(x)
        x = x + nn.MultiHeadDotProductAttention(num_heads=self.num_heads, name="attn")(y, y, mask=attn_mask)
        y = nn.LayerNorm(name="ln_mlp")(x)
        y = nn.Dense(d, name="mlp_out")(nn.gelu(nn.Dense(self.mlp_dim, name="mlp_in")(y)))
        x = x + y
        y = nn.LayerNorm(name="ln_moe")(x)
        y, routes = TopOneMoE(self.num_experts, self.expert_dim, name="moe")(y)
        x = x + y
        return nn.Dense(self.out_width, name="out_proj")(x), routes


@flax.struct.dataclass
class ForceVLAPrefix:
    """What one chunk's denoising needs: the VLM KV cache, its padding mask and the fusion's last H outputs; `hidden`
    (the VLM's prefix output) lets `refuse` recompute the fusion for a newer wrench without another VLM pass."""

    kv: tuple
    mask: Bool[Array, "B S"]
    fusion: Float[Array, "B H D"]
    hidden: Float[Array, "B S D0"] | None = None

    @property
    def prefix_mask(self) -> Bool[Array, "B S"]:
        """The name the other routes' prefixes use (`Pi05.denoise` reads the batch size from it)."""
        return self.mask


class ForceVLA(Pi05):
    """pi0.5 + ForceVLA late force fusion. `force_dim` 6 (one arm) or 12 (both arms, [right, left] flattened)."""

    force_dim: int = 12
    fusion_heads: int = 8
    fusion_mlp_dim: int = 8192
    num_experts: int = 4
    expert_dim: int = 8192

    def setup(self):
        super().setup()
        if self.force_dim not in (6, 12):
            raise ValueError(f"ForceVLA: force_dim must be 6 or 12, got {self.force_dim}")
        c = self.config
        if c.prefix_len + 1 < c.action_horizon:
            raise ValueError(
                f"ForceVLA adds the last H={c.action_horizon} fusion positions to the actions: need prefix length + 1 "
                f">= H, got {c.prefix_len} + 1"
            )
        # the module is named `force` with child `adapter`: parameters at force/adapter/... (group force_adapter)
        self.force = _ForceContainer(
            c.expert.width, self.fusion_heads, self.fusion_mlp_dim, self.num_experts, self.expert_dim
        )

    def _wrench(self, wrench, b: int) -> Float[Array, "B C"]:
        if wrench is None:  # the official "force ablation": zeros for the force token
            return jnp.zeros((b, self.force_dim), jnp.float32)
        wrench = jnp.asarray(wrench, jnp.float32).reshape(b, -1)
        if wrench.shape[-1] != self.force_dim:
            raise ValueError(f"ForceVLA: wrench has {wrench.shape[-1]} channels per example, expected {self.force_dim}")
        return wrench

    def fuse(self, prefix_out, prefix_mask, wrench, *, return_routes: bool = False):
        """Fusion output at the last H positions (B, H, D_1) [, routing one-hots (B, S + 1, E)]."""
        y, routes = self.force.adapter(prefix_out, prefix_mask, self._wrench(wrench, prefix_out.shape[0]))
        y = y[:, -self.config.action_horizon :]
        return (y, routes) if return_routes else y

    def encode(self, obs: Observation, *, images: ImageMode = "full", wrench=None) -> ForceVLAPrefix:
        """The VLM prefix once per chunk: KV cache, mask and the fused force term. wrench None: zero force."""
        p_tok, p_mask, p_ar = self.embed_prefix(obs, images=images)
        kv, hidden = self.prefix_kv(p_tok, p_mask, p_ar, return_hidden=True)
        return ForceVLAPrefix(kv=kv, mask=p_mask, fusion=self.fuse(hidden, p_mask, wrench), hidden=hidden)

    def refuse(self, prefix: ForceVLAPrefix, wrench) -> ForceVLAPrefix:
        """The same prefix with the fusion recomputed for `wrench` (RTC updates with the newest force sample)."""
        if prefix.hidden is None:
            raise ValueError("ForceVLA.refuse needs a prefix from encode (with its hidden states)")
        return prefix.replace(fusion=self.fuse(prefix.hidden, prefix.mask, wrench))

    def velocity(self, prefix: ForceVLAPrefix, x_t, time, z=None, update_mask=None) -> Float[Array, "B H A"]:
        """v_t over the cached prefix. `z` / `update_mask` are accepted for the shared `Pi05.denoise` call signature
        and ignored (no latent route); per-step time (B, H) gives RTC prefix clamping."""
        del z, update_mask
        _, out = self.denoise_step(prefix.kv, prefix.mask, x_t, time, return_hidden=True)
        h = self.config.action_horizon
        return self.action_out_proj(out[:, -h:].astype(jnp.float32) + prefix.fusion)

    def forward_force(self, obs: Observation, x_t, time, *, wrench=None, images: ImageMode = "full"):
        """One uncached joint pass [prefix | suffix] (training) with the force term added before action_out_proj."""
        p_tok, p_mask, _ = self.embed_prefix(obs, images=images)
        _, (p_out, s_out) = self.forward_full(obs, x_t, time, images=images, return_hidden=True)
        h = self.config.action_horizon
        return self.action_out_proj(s_out[:, -h:].astype(jnp.float32) + self.fuse(p_out, p_mask, wrench))

    def __call__(self, obs: Observation, x_t, time, *, wrench=None, xattn_cond=None, xattn_update_mask=None):
        if xattn_cond is not None or self.config.amc_xattn:
            raise ValueError("ForceVLA has no AMC route: build it with amc_xattn=False")
        del xattn_update_mask
        return self.forward_force(obs, x_t, time, wrench=wrench)

    def compute_loss(self, rng, obs: Observation, actions, *, wrench=None, train: bool = False, images="full"):
        """Flow-matching loss per (example, step), as `Pi05.compute_loss`, with the force term."""
        del train
        noise_rng, time_rng = jax.random.split(rng)
        noise = jax.random.normal(noise_rng, actions.shape, jnp.float32)
        t = sample_time(time_rng, actions.shape[:1])
        x_t = interpolate(noise, actions, t)
        v = self.forward_force(obs, x_t, t, wrench=wrench, images=images)
        return jnp.mean(jnp.square(v - velocity_target(noise, actions)), axis=-1)

    def sample_actions(self, rng, obs: Observation, *, wrench=None, num_steps: int = 10, noise=None, images="full"):
        """Euler t = 1 -> 0 over one cached prefix (`Pi05.denoise`, the same integrator as every other sampler)."""
        c = self.config
        b = obs.tokenized_prompt.shape[0]
        if noise is None:
            noise = jax.random.normal(rng, (b, c.action_horizon, c.action_dim), jnp.float32)
        prefix = self.encode(obs, images=images, wrench=wrench)
        return self.denoise(prefix, None, noise, num_steps=num_steps)


class _ForceContainer(nn.Module):
    """Gives the parameter path force/adapter/..."""

    out_width: int
    num_heads: int
    mlp_dim: int
    num_experts: int
    expert_dim: int

    def setup(self):
        self.adapter = ForceFusion(self.out_width, self.num_heads, self.mlp_dim, self.num_experts, self.expert_dim)


def forcevla_from_variant(variant: str = "tiny", *, force_dim: int = 12, **overrides) -> ForceVLA:
    """ForceVLA on a backbone variant: `paper` uses the class defaults (8 heads, fusion MLP and expert width 8192: our
    choice, the original's LIMoE sizes are not pinned in our notes); `small` / `tiny` use 4 / 2 heads and 2 D_0."""
    cfg: ModelConfig = get_variant(variant, **overrides)
    d = cfg.llm.width
    if variant == "paper":
        return ForceVLA(cfg, force_dim=force_dim)
    heads = 2 if variant == "tiny" else 4
    return ForceVLA(cfg, force_dim=force_dim, fusion_heads=heads, fusion_mlp_dim=2 * d, expert_dim=2 * d)

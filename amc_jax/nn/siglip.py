"""SigLIP ViT image encoder in big_vision's parameter layout (as openpi's pi0.5 uses it; openpi.md sections b, c).

Axis legend: B batch, h/w image height/width, P patches (tokens per image), D ViT width, F MLP hidden,
N heads, Hd head dim, E output width (the LLM width; `head` is PaliGemma's multimodal projector).

Parameter tree (layers scanned, stacked on axis 0):
  embedding/{kernel (p,p,3,D), bias}   pos_embedding (1,P,D)
  Transformer/encoderblock/{LayerNorm_0,LayerNorm_1,MlpBlock_0/Dense_{0,1},MultiHeadDotProductAttention_0/...}
  Transformer/encoder_norm/{scale,bias}   head/{kernel (D,E), bias}
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
from jaxtyping import Array
from jaxtyping import Float

from amc_jax.nn.config import SiglipConfig


def remat_policy(name: str):
    """Map a config remat name (`nn.config.REMAT_POLICIES`) to a jax checkpoint policy (None = no remat).

    save_attention keeps the values named "attn_out" (each expert's attention output after its output projection,
    `nn.gemma.Attention`) and recomputes the rest; in SigLIP (no names) it acts as nothing_saveable.
    offload_attention moves those same values to pinned host memory in the forward pass and back in the backward
    (nothing of them stays on the device); offload_dots does that for every matmul without batch dimensions (the
    weight projections: dots_saveable's residuals, minus the attention score products). On a backend without a
    separate host memory (CPU) the transfers are no-ops and both act as their saving counterparts.
    """
    if name == "none":
        return None
    cp = jax.checkpoint_policies
    policies = {
        "nothing_saveable": cp.nothing_saveable,
        "dots_saveable": cp.dots_saveable,
        "save_attention": cp.save_only_these_names("attn_out"),
        "offload_attention": cp.save_and_offload_only_these_names(
            names_which_can_be_saved=[],
            names_which_can_be_offloaded=["attn_out"],
            offload_src="device",
            offload_dst="pinned_host",
        ),
        "offload_dots": cp.offload_dot_with_no_batch_dims(offload_src="device", offload_dst="pinned_host"),
    }
    if name not in policies:
        raise ValueError(f"unknown remat policy {name!r}; expected one of {sorted(policies) + ['none']}")
    return policies[name]


class MlpBlock(nn.Module):
    mlp_dim: int
    dtype: str = "bfloat16"
    param_dtype: str = "float32"

    @nn.compact
    def __call__(self, x):
        init = dict(kernel_init=nn.initializers.xavier_uniform(), bias_init=nn.initializers.normal(stddev=1e-6))
        d = x.shape[-1]
        x = nn.Dense(self.mlp_dim, dtype=self.dtype, param_dtype=self.param_dtype, **init)(x)
        x = nn.gelu(x)  # tanh approximation, as big_vision
        return nn.Dense(d, dtype=self.dtype, param_dtype=self.param_dtype, **init)(x)


class Encoder1DBlock(nn.Module):
    """Pre-LN transformer block; called under nn.scan, so it returns (carry, None)."""

    mlp_dim: int
    num_heads: int
    dtype: str = "bfloat16"
    param_dtype: str = "float32"

    @nn.compact
    def __call__(self, x, _):
        y = nn.LayerNorm(dtype=self.dtype, param_dtype=self.param_dtype)(x)
        y = nn.MultiHeadDotProductAttention(
            num_heads=self.num_heads,
            kernel_init=nn.initializers.xavier_uniform(),
            deterministic=True,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
        )(y, y)
        x = x + y
        y = nn.LayerNorm(dtype=self.dtype, param_dtype=self.param_dtype)(x)
        y = MlpBlock(self.mlp_dim, dtype=self.dtype, param_dtype=self.param_dtype)(y)
        return x + y, None


class Transformer(nn.Module):
    depth: int
    mlp_dim: int
    num_heads: int
    dtype: str = "bfloat16"
    param_dtype: str = "float32"
    remat: str = "nothing_saveable"
    unroll: bool = False

    @nn.compact
    def __call__(self, x):
        block = Encoder1DBlock
        policy = remat_policy(self.remat)
        if policy is not None:
            block = nn.remat(block, policy=policy, prevent_cse=False)
        x, _ = nn.scan(
            block,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=nn.broadcast,
            length=self.depth,
            unroll=self.depth if self.unroll else 1,
        )(self.mlp_dim, self.num_heads, dtype=self.dtype, param_dtype=self.param_dtype, name="encoderblock")(x, None)
        return nn.LayerNorm(name="encoder_norm", dtype=self.dtype, param_dtype=self.param_dtype)(x)


class SigLIP(nn.Module):
    """ViT, pool type none: (B, h, w, 3) in [-1, 1] -> (B, P, out_dim) tokens in `dtype`."""

    config: SiglipConfig
    out_dim: int
    dtype: str = "bfloat16"
    param_dtype: str = "float32"
    remat: str = "nothing_saveable"
    unroll: bool = False

    @nn.compact
    def __call__(self, image: Float[Array, "B h w 3"]) -> Float[Array, "B P E"]:
        c = self.config
        if image.shape[1:] != (c.image_size, c.image_size, 3):
            raise ValueError(f"SigLIP expects images (B, {c.image_size}, {c.image_size}, 3), got {image.shape}")
        # Patch conv and position embedding in float32, then cast: keeps the input quantization out of bf16.
        x = nn.Conv(
            c.width,
            (c.patch_size, c.patch_size),
            strides=(c.patch_size, c.patch_size),
            padding="VALID",
            name="embedding",
            dtype=jnp.float32,
            param_dtype=self.param_dtype,
        )(image.astype(jnp.float32))
        b, gh, gw, d = x.shape
        x = x.reshape(b, gh * gw, d)
        pos = self.param(
            "pos_embedding", nn.initializers.normal(stddev=1 / c.width**0.5), (1, gh * gw, d), self.param_dtype
        )
        x = (x + pos.astype(jnp.float32)).astype(self.dtype)
        x = Transformer(
            c.depth,
            c.mlp_dim,
            c.num_heads,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
            remat=self.remat,
            unroll=self.unroll,
            name="Transformer",
        )(x)
        x = nn.Dense(
            self.out_dim, kernel_init=nn.initializers.zeros, name="head", dtype=self.dtype, param_dtype=self.param_dtype
        )(x)
        return x

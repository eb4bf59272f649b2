"""The pi0.5 backbone as a linen module, parameter-compatible with openpi's pi0.5 (openpi.md a-c, SPEC section 1).

Axis legend: B batch, S prefix tokens, T suffix tokens (= H), H action horizon, A action dim (32), D width
(D_0 of the PaliGemma expert, D_1 of the action expert), P patches per image, L layers, K kv heads, Hd head dim,
Z AMC latent width.

Top-level parameters: PaliGemma/img (SigLIP), PaliGemma/llm (the Gemma mixture), action_in_proj,
action_out_proj, time_mlp_in, time_mlp_out. Built with `setup()` so that the AMC model can subclass `Pi05` and
add its own submodules (`amc`, `force`) in an extended `setup()`.

Sequence layout: prefix = [3 cameras x P image tokens | max_token_len text tokens (prompt with discrete state)],
one bidirectional block; suffix = H action tokens, a second block that sees the valid prefix and itself.
Flow time (openpi): t = 1 noise, t = 0 data; the AdaRMS condition is per token (B, H, D_1), so RTC prefix actions
can carry t = 0 while the rest of the chunk carries the sampled t.
"""

from __future__ import annotations

from typing import Literal

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array
from jaxtyping import ArrayLike
from jaxtyping import Bool
from jaxtyping import Float
from jaxtyping import Int

from amc_jax.nn.config import ModelConfig
from amc_jax.nn.gemma import Gemma
from amc_jax.nn.masks import make_attn_mask
from amc_jax.nn.masks import suffix_attn_mask
from amc_jax.nn.posemb import posemb_sincos
from amc_jax.nn.siglip import SigLIP
from amc_jax.ops.flow import euler_integrate
from amc_jax.ops.flow import interpolate
from amc_jax.ops.flow import rtc_clamp_mask
from amc_jax.ops.flow import sample_time
from amc_jax.ops.flow import velocity_target

ImageMode = Literal["full", "drop", "mask"]


@flax.struct.dataclass
class Observation:
    """Model inputs. images: {camera: float (B, h, w, 3) in [-1, 1]}; image_masks: {camera: bool (B,)}."""

    # ArrayLike: outside jit an Observation also holds host (numpy) batches
    images: dict[str, Float[ArrayLike, "B h w 3"]]
    image_masks: dict[str, Bool[ArrayLike, " B"]]
    state: Float[ArrayLike, "B A"]
    tokenized_prompt: Int[ArrayLike, "B S"]
    tokenized_prompt_mask: Bool[ArrayLike, "B S"]

    @classmethod
    def from_batch(cls, batch: dict) -> Observation:
        """From the training-batch layout (WORKSPACE.md): `image`, `image_mask`, `state`, `tokenized_prompt*`.

        uint8 images become float32 in [-1, 1]; float images are taken as already in [-1, 1].
        """
        missing = [
            k for k in ("image", "image_mask", "state", "tokenized_prompt", "tokenized_prompt_mask") if k not in batch
        ]
        if missing:
            raise KeyError(f"Observation.from_batch: batch lacks {missing}; has {sorted(batch)}")
        images = {}
        for name, img in batch["image"].items():
            img = jnp.asarray(img)
            if img.dtype == jnp.uint8:
                img = img.astype(jnp.float32) / 127.5 - 1.0
            images[name] = img
        return cls(
            images=images,
            image_masks={k: jnp.asarray(v, bool) for k, v in batch["image_mask"].items()},
            state=jnp.asarray(batch["state"]),
            tokenized_prompt=jnp.asarray(batch["tokenized_prompt"], jnp.int32),
            tokenized_prompt_mask=jnp.asarray(batch["tokenized_prompt_mask"], bool),
        )


def fake_observation(config: ModelConfig, batch_size: int = 1) -> Observation:
    """All-zero inputs of the right shapes and dtypes (for init / eval_shape / benchmarks)."""
    s = config.image_size
    return Observation(
        images={k: jnp.zeros((batch_size, s, s, 3), jnp.float32) for k in config.camera_names},
        image_masks={k: jnp.ones((batch_size,), bool) for k in config.camera_names},
        state=jnp.zeros((batch_size, config.action_dim), jnp.float32),
        tokenized_prompt=jnp.zeros((batch_size, config.max_token_len), jnp.int32),
        tokenized_prompt_mask=jnp.ones((batch_size, config.max_token_len), bool),
    )


class PaliGemma(nn.Module):
    """Container giving the openpi names `PaliGemma/img` and `PaliGemma/llm`."""

    config: ModelConfig

    def setup(self):
        c = self.config
        self.img = SigLIP(
            c.siglip, c.llm.width, dtype=c.dtype, param_dtype=c.param_dtype, remat=c.remat_policy, unroll=not c.scan
        )
        self.llm = Gemma(
            configs=(c.llm, c.expert),
            vocab_size=c.vocab_size,
            dtype=c.dtype,
            param_dtype=c.param_dtype,
            remat=c.remat_policy,
            unroll=not c.scan,
            amc_xattn=c.amc_xattn,
            amc_xattn_heads=c.amc_xattn_heads,
            amc_xattn_head_dim=c.amc_xattn_head_dim,
        )


class Pi05(nn.Module):
    config: ModelConfig

    def setup(self):
        c = self.config
        d1 = c.expert.width
        kw = dict(dtype=jnp.float32, param_dtype=c.param_dtype)  # tiny projections: keep them in float32
        self.PaliGemma = PaliGemma(c)
        self.action_in_proj = nn.Dense(d1, **kw)
        self.action_out_proj = nn.Dense(c.action_dim, **kw)
        self.time_mlp_in = nn.Dense(d1, **kw)
        self.time_mlp_out = nn.Dense(d1, **kw)
        if c.state_token:
            self.state_proj = nn.Dense(c.llm.width, **kw)

    # ------------------------------------------------------------------ embeddings
    def embed_prefix(
        self, obs: Observation, *, images: ImageMode = "full"
    ) -> tuple[Float[Array, "B S D"], Bool[Array, "B S"], Bool[Array, " S"]]:
        """Image tokens of every camera (in `camera_names` order) then text tokens; ar_mask all False.

        images="drop": no image tokens at all (vision-free z_T grounding: text + discrete state only).
        images="mask": image slots kept with padding mask False. Their tokens are zeros rather than SigLIP
        outputs: fully masked keys get exactly zero attention weight, so every valid output is identical and the
        vision tower is not run.
        """
        c = self.config
        b = obs.tokenized_prompt.shape[0]
        tokens, masks = [], []
        if images not in ("full", "drop", "mask"):
            raise ValueError(f"embed_prefix: images must be 'full', 'drop' or 'mask', got {images!r}")
        if images != "drop":
            missing = [k for k in c.camera_names if k not in obs.images or k not in obs.image_masks]
            if missing:
                raise KeyError(f"embed_prefix: observation lacks cameras {missing}; has {sorted(obs.images)}")
            p = c.tokens_per_image
            if images == "full":
                stacked = jnp.concatenate([obs.images[k] for k in c.camera_names], axis=0)  # one SigLIP call
                img_tokens = self.PaliGemma.img(stacked)
                img_tokens = (
                    img_tokens.reshape(c.num_cameras, b, p, -1).transpose(1, 0, 2, 3).reshape(b, -1, c.llm.width)
                )
                img_mask = jnp.stack([jnp.asarray(obs.image_masks[k], bool) for k in c.camera_names], axis=1)
                img_mask = jnp.repeat(img_mask, p, axis=1)
            else:
                img_tokens = jnp.zeros((b, c.num_cameras * p, c.llm.width), c.dtype)
                img_mask = jnp.zeros((b, c.num_cameras * p), bool)
            tokens.append(img_tokens.astype(c.dtype))
            masks.append(img_mask)
        tokens.append(self.PaliGemma.llm.embed(obs.tokenized_prompt))
        masks.append(jnp.asarray(obs.tokenized_prompt_mask, bool))
        if c.state_token:  # after the text, so the text keeps its positions and cache layout
            tokens.append(self.state_proj(jnp.asarray(obs.state, jnp.float32))[:, None].astype(c.dtype))
            masks.append(jnp.ones((b, 1), bool))
        tokens = jnp.concatenate(tokens, axis=1)
        input_mask = jnp.concatenate(masks, axis=1)
        return tokens, input_mask, jnp.zeros((tokens.shape[1],), bool)

    def embed_suffix(
        self, noisy_actions: Float[Array, "B H A"], time: Float[Array, " B"] | Float[Array, "B H"]
    ) -> tuple[Float[Array, "B H D"], Bool[Array, "B H"], Bool[Array, " H"], Float[Array, "B H D"]]:
        """Action tokens and the per-token AdaRMS condition swish(W_out swish(W_in sincos(t)))."""
        b, h, a = noisy_actions.shape
        if a != self.config.action_dim:
            raise ValueError(f"embed_suffix: actions have {a} dims, model expects {self.config.action_dim}")
        time = jnp.asarray(time, jnp.float32)
        if time.shape == (b,):
            time = jnp.broadcast_to(time[:, None], (b, h))
        if time.shape != (b, h):
            raise ValueError(f"embed_suffix: time must be (B,) or (B, H) = {(b, h)}, got {time.shape}")
        tokens = self.action_in_proj(noisy_actions.astype(jnp.float32))
        emb = posemb_sincos(time, self.config.expert.width, min_period=4e-3, max_period=4.0)
        cond = nn.swish(self.time_mlp_out(nn.swish(self.time_mlp_in(emb))))
        ar_mask = jnp.zeros((h,), bool).at[0].set(True)
        return tokens, jnp.ones((b, h), bool), ar_mask, cond

    # ------------------------------------------------------------------ passes
    def prefix_kv(
        self,
        prefix_tokens: Float[Array, "B S D"],
        prefix_mask: Bool[Array, "B S"],
        prefix_ar_mask: Bool[Array, " S"],
        *,
        return_hidden: bool = False,
    ):
        """Run the prefix through expert 0 only -> kv_cache (K, V) each (L, B, S, K, Hd) [, hidden (B, S, D_0)]."""
        attn = make_attn_mask(prefix_mask, prefix_ar_mask)
        positions = jnp.cumsum(prefix_mask.astype(jnp.int32), axis=1) - 1
        (hidden, _), kv = self.PaliGemma.llm([prefix_tokens, None], positions, attn, [None, None])
        return (kv, hidden) if return_hidden else kv

    def denoise_step(
        self,
        kv_cache,
        prefix_mask: Bool[Array, "B S"],
        x_t: Float[Array, "B H A"],
        time: Float[Array, " B"] | Float[Array, "B H"],
        *,
        xattn_cond: Float[Array, "B 2 Z"] | None = None,
        xattn_update_mask: Float[Array, "B H"] | None = None,
        return_hidden: bool = False,
    ):
        """v_t (B, H, A) from the action expert alone over the cached prefix [, its final hidden (B, H, D_1)]."""
        tokens, smask, sar, cond = self.embed_suffix(x_t, time)
        mask = suffix_attn_mask(prefix_mask, smask, sar)
        positions = jnp.sum(prefix_mask, axis=1, dtype=jnp.int32)[:, None] + jnp.cumsum(smask, axis=1) - 1
        (_, out), _ = self.PaliGemma.llm(
            [None, tokens],
            positions,
            mask,
            [None, cond],
            kv_cache,
            xattn_cond=xattn_cond,
            xattn_update_mask=xattn_update_mask,
        )
        h = self.config.action_horizon
        v = self.action_out_proj(out[:, -h:].astype(jnp.float32))
        return (v, out) if return_hidden else v

    def forward_full(
        self,
        obs: Observation,
        x_t: Float[Array, "B H A"],
        time: Float[Array, " B"] | Float[Array, "B H"],
        *,
        images: ImageMode = "full",
        xattn_cond: Float[Array, "B 2 Z"] | None = None,
        xattn_update_mask: Float[Array, "B H"] | None = None,
        return_hidden: bool = False,
    ):
        """One joint pass over [prefix | suffix] without a cache (training). -> v_t [, (prefix_out, suffix_out)]."""
        p_tok, p_mask, p_ar = self.embed_prefix(obs, images=images)
        s_tok, s_mask, s_ar, cond = self.embed_suffix(x_t, time)
        input_mask = jnp.concatenate([p_mask, s_mask], axis=1)
        ar_mask = jnp.concatenate([p_ar, s_ar], axis=0)
        attn = make_attn_mask(input_mask, ar_mask)
        positions = jnp.cumsum(input_mask.astype(jnp.int32), axis=1) - 1
        (p_out, s_out), _ = self.PaliGemma.llm(
            [p_tok, s_tok],
            positions,
            attn,
            [None, cond],
            xattn_cond=xattn_cond,
            xattn_update_mask=xattn_update_mask,
        )
        h = self.config.action_horizon
        v = self.action_out_proj(s_out[:, -h:].astype(jnp.float32))
        return (v, (p_out, s_out)) if return_hidden else v

    def __call__(self, obs: Observation, x_t, time, *, xattn_cond=None, xattn_update_mask=None):
        """Init entry point: a full forward pass (creates every parameter, incl. amc_xattn when enabled)."""
        if self.config.amc_xattn and xattn_cond is None:
            xattn_cond = jnp.zeros((x_t.shape[0], 2, self.config.amc_latent_dim), jnp.float32)
        return self.forward_full(obs, x_t, time, xattn_cond=xattn_cond, xattn_update_mask=xattn_update_mask)

    # ------------------------------------------------------------------ objectives and sampling
    def compute_loss(
        self,
        rng,
        obs: Observation,
        actions: Float[Array, "B H A"],
        *,
        train: bool = False,
        images: ImageMode = "full",
        xattn_cond=None,
        xattn_update_mask=None,
    ) -> Float[Array, "B H"]:
        """Flow-matching loss per (example, step): mean over A of (v_t - (noise - actions))^2.

        No image augmentation here (that belongs to the data pipeline); `train` is accepted for openpi parity.
        """
        del train
        noise_rng, time_rng = jax.random.split(rng)
        noise = jax.random.normal(noise_rng, actions.shape, jnp.float32)
        t = sample_time(time_rng, actions.shape[:1])
        x_t = interpolate(noise, actions, t)
        u = velocity_target(noise, actions)
        v = self.forward_full(obs, x_t, t, images=images, xattn_cond=xattn_cond, xattn_update_mask=xattn_update_mask)
        return jnp.mean(jnp.square(v - u), axis=-1)

    def sample_actions(
        self,
        rng,
        obs: Observation,
        *,
        num_steps: int = 10,
        noise: Float[ArrayLike, "B H A"] | None = None,
        images: ImageMode = "full",
        xattn_cond=None,
    ) -> Float[Array, "B H A"]:
        """Euler integration of the flow from t = 1 (noise) to t = 0 (`ops.flow.euler_integrate`), prefix computed
        once as a KV cache."""
        c = self.config
        b = obs.tokenized_prompt.shape[0]
        if noise is None:
            noise = jax.random.normal(rng, (b, c.action_horizon, c.action_dim), jnp.float32)
        p_tok, p_mask, p_ar = self.embed_prefix(obs, images=images)
        kv = self.prefix_kv(p_tok, p_mask, p_ar)
        return self.integrate(
            lambda mdl, x, t: mdl.denoise_step(kv, p_mask, x, t, xattn_cond=xattn_cond), noise, num_steps
        )

    def denoise(
        self,
        prefix,
        z: Float[ArrayLike, "B 2 Z"] | None,
        noise: Float[ArrayLike, "B H A"],
        *,
        num_steps: int | Int[ArrayLike, ""] = 10,
        rtc_prefix: Float[ArrayLike, "B H A"] | None = None,
        rtc_offset: Int[ArrayLike, " B"] | Int[ArrayLike, ""] | None = None,
    ) -> Float[Array, "B H A"]:
        """The Euler / RTC loop on a cached prefix: `integrate` over `self.velocity(prefix, x_t, t, z, update_mask)`.

        For the models with that cached-prefix surface (AMCPolicy, PlainPolicy, ForceVLA; the plain `Pi05` samples
        with `sample_actions`). With a latent z the update mask is 1 - the RTC clamp (0 on the committed prefix),
        so the cross-attention residual leaves the executed steps alone; z None: no latent. RTC serving calls it
        once per offset i in {0, 10, 20, 30, 40} with the same prefix (the VLM runs once per horizon), the same
        noise, z = z_exec recomputed from the fixed z_M, and the executed actions as rtc_prefix; the offset is a
        traced value, so one compile serves every offset.
        """
        if not hasattr(self, "velocity"):
            raise TypeError(f"{type(self).__name__} has no cached-prefix velocity(); sample with sample_actions")
        b, h, a = noise.shape
        c = self.config
        if (b, h, a) != (prefix.prefix_mask.shape[0], c.action_horizon, c.action_dim):
            raise ValueError(f"noise {noise.shape} does not match (B, H, A) of the prefix and model")
        if rtc_prefix is not None and rtc_offset is None:
            raise ValueError("denoise: rtc_prefix needs rtc_offset")
        if rtc_prefix is None:
            rtc_offset = None  # an offset alone (the force route's phase) holds nothing
        hold = jnp.zeros((b, h), bool) if rtc_prefix is None else rtc_clamp_mask(rtc_offset, b, h)
        upd = None if z is None else 1.0 - hold.astype(jnp.float32)
        return self.integrate(
            lambda mdl, x, t: mdl.velocity(prefix, x, t, z, upd),
            noise,
            num_steps,
            rtc_prefix=rtc_prefix,
            rtc_offset=rtc_offset,
        )

    def integrate(
        self,
        velocity,
        noise: Float[ArrayLike, "B H A"],
        num_steps: int | Int[ArrayLike, ""],
        *,
        rtc_prefix: Float[ArrayLike, "B H A"] | None = None,
        rtc_offset: Int[ArrayLike, " B"] | Int[ArrayLike, ""] | None = None,
    ) -> Float[Array, "B H A"]:
        """`ops.flow.euler_integrate` over `velocity(module, x_t, t)`, a function of this (bound) module.

        The Euler loop is a plain jax loop over a pure velocity_fn: the module is unbound (`Module.unbind`) and
        re-applied per step, so every sampler of the backbone, AMCPolicy, PlainPolicy and ForceVLA runs the one
        integrator of `amc_jax.ops.flow`.
        """
        if self.is_initializing():  # unbind() needs the parameters: one velocity call creates them
            b, h, _ = noise.shape
            velocity(self, jnp.asarray(noise, jnp.float32), jnp.ones((b, h), jnp.float32))
        module, variables = self.unbind()

        def velocity_fn(x, t):
            return module.apply(variables, x, t, method=velocity)

        return euler_integrate(velocity_fn, noise, num_steps, rtc_prefix=rtc_prefix, rtc_offset=rtc_offset)


def _fast_init_key(rng):
    """An RBG key derived from `rng`: threefry, drawn once per parameter shape, makes XLA:CPU compile the init
    for minutes (measured: 57 s vs 13 s for the tiny variant on a loaded 2-core CPU); RBG is one op."""
    if jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key) and jax.random.key_impl(rng) in ("rbg", "unsafe_rbg"):
        return rng
    if not jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key):
        rng = jax.random.wrap_key_data(rng)
    return jax.random.key(jax.random.bits(rng, (), jnp.uint32), impl="rbg")


def init_params(model: Pi05, rng, batch_size: int = 1) -> dict:
    """Real initialization of every parameter (a pure dict), jitted; deterministic in `rng`."""
    c = model.config
    obs = fake_observation(c, batch_size)
    x = jnp.zeros((batch_size, c.action_horizon, c.action_dim), jnp.float32)
    t = jnp.ones((batch_size,), jnp.float32)
    return jax.jit(lambda r: model.init(_fast_init_key(r), obs, x, t)["params"])(rng)


def param_shapes(model: Pi05) -> dict:
    """`jax.eval_shape` of `init_params`: the tree of ShapeDtypeStructs, nothing allocated."""
    return jax.eval_shape(lambda r: init_params(model, r), jax.random.key(0))


def num_params(tree) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))

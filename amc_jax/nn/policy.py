"""AMCPolicy: the pi0.5 backbone with the atomic route (`amc`) and the force route (`force`).

Paper Fig. overview (b)-(d): one expert-0 pass over [prefix; Q1..Q4] gives the plain prefix KV cache (the action
expert never sees the query tokens) and the query hidden states; the heads give z_M = S(d, r; theta_max) per arm; the
force route may revise it to z_exec = S(z_M, z_F; theta_max) (paper pi/4 both; a run sets them through
`amc_jax.nn.config.ModelOptions`); the ordered pair conditions every action-expert block through the per-block
cross-attention residual (eq. latent-conditioning), multiplied by an RTC update mask.

Parameter tree: {PaliGemma, action_in_proj, action_out_proj, time_mlp_in, time_mlp_out, amc, force}, with the
cross-attention residual at PaliGemma/llm/layers/amc_xattn/... (scanned with the expert layers).

Methods and shapes (used by training, evaluation and the torch port; keep the names):
  encode(obs, images)                     -> Prefix(kv_cache (K, V) each (L, B, S, Kh, Hd), prefix_mask (B, S),
                                             query_hidden (B, 4, D_0))
  coordinates(prefix, d_override)         -> Coords(d, c, basis, r, z_M)  (B, 2, Z) etc.
  force_correct(z_M, slow, fast, valid, i) -> (z_F, z_exec) each (B, 2, Z)
  force_predict(slow)                     -> (B, 2, steps, 6) future wrench increments (B1, training only)
  velocity(prefix, x_t, time, z, upd)     -> v (B, H, A) [, final action-expert hidden (B, H, D_1)]
  sample_actions(rng, obs, ...)           -> actions (B, H, A) [, z used (B, 2, Z)]
  denoise(prefix, z, noise, ...)          -> actions (B, H, A): the Euler / RTC loop on a cached prefix
                                             (`Pi05.denoise`: `amc_jax.ops.flow.euler_integrate` over velocity)

`PlainPolicy` is the plain pi0.5 backbone (baselines, `TrainConfig.route = "plain"`) with the same encode / velocity
/ denoise surface (no latent: z must be None), so the training objectives and the evaluation's sampler drive it
unchanged;
`masked_image_observation` fills the camera slots that "mask"-mode encodes need when the batch carries no images.

Axis legend: B batch, S prefix tokens, H action horizon, A action dim (32), D_0 / D_1 expert widths, Z latent
width, L layers, Kh kv heads, Hd head dim, W 120 Hz samples, C force channels.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
from jaxtyping import Array
from jaxtyping import ArrayLike
from jaxtyping import Bool
from jaxtyping import Float
from jaxtyping import Int

from amc_jax.nn.amc import AMC
from amc_jax.nn.amc import NUM_QUERIES
from amc_jax.nn.amc import AMCConfig
from amc_jax.nn.amc import Coords
from amc_jax.nn.amc import get_amc_variant
from amc_jax.nn.amc import query_attention_mask
from amc_jax.nn.config import ModelConfig
from amc_jax.nn.config import ModelOptions
from amc_jax.nn.force import ForceConfig
from amc_jax.nn.force import ForceRoute
from amc_jax.nn.force import fast_valid_mask
from amc_jax.nn.force import get_force_variant
from amc_jax.nn.masks import suffix_attn_mask
from amc_jax.nn.pi05 import ImageMode
from amc_jax.nn.pi05 import Observation
from amc_jax.nn.pi05 import Pi05
from amc_jax.nn.pi05 import fake_observation

__all__ = [
    "AMCPolicy",
    "ForceInputs",
    "PlainPolicy",
    "PlainPrefix",
    "Prefix",
    "init_policy_params",
    "masked_image_observation",
    "model_from_config",
    "policy_param_shapes",
]


@flax.struct.dataclass
class Prefix:
    """What one expert-0 pass leaves for the action expert and the heads.

    kv_cache: (K, V) each (L, B, S, Kh, Hd), equal to the plain backbone's `prefix_kv` (queries sliced off);
    prefix_mask: (B, S); query_hidden: (B, 4, D_0) final-norm hidden states of Q1..Q4.
    """

    kv_cache: tuple[Array, Array]
    prefix_mask: Bool[Array, "B S"]
    query_hidden: Float[Array, "B 4 D"]


@flax.struct.dataclass
class ForceInputs:
    """The force histories of one RTC update (training-batch layout, WORKSPACE.md)."""

    wrench_slow: Float[ArrayLike, "B 2 Ws C"]  # host arrays too: the serving path builds them from numpy windows
    wrench_fast: Float[ArrayLike, "B 2 Wf C"]
    fast_valid: Bool[ArrayLike, "B 2 Wf"]

    @classmethod
    def from_batch(cls, batch: dict) -> ForceInputs:
        missing = [k for k in ("wrench_slow", "wrench_fast", "fast_valid") if k not in batch]
        if missing:
            raise KeyError(f"ForceInputs.from_batch: batch lacks {missing}")
        return cls(
            jnp.asarray(batch["wrench_slow"]), jnp.asarray(batch["wrench_fast"]), jnp.asarray(batch["fast_valid"], bool)
        )

    @classmethod
    def zeros(cls, config: ForceConfig, batch_size: int, rtc_offset=None) -> ForceInputs:
        """Zero histories; fast validity from `fast_valid_mask(rtc_offset)` (all valid when no offset is given)."""
        c = config.channels
        if rtc_offset is None:
            valid = jnp.ones((batch_size, 2, config.fast_samples), bool)
        else:
            m = fast_valid_mask(jnp.broadcast_to(jnp.asarray(rtc_offset), (batch_size,)), config.fast_samples)
            valid = jnp.broadcast_to(m[:, None], (batch_size, 2, config.fast_samples))
        return cls(
            jnp.zeros((batch_size, 2, config.slow_samples, c), jnp.float32),
            jnp.zeros((batch_size, 2, config.fast_samples, c), jnp.float32),
            valid,
        )


class AMCPolicy(Pi05):
    """pi0.5 + atomic route + force route. `config.amc_xattn` must be True (the factory sets it)."""

    amc_config: AMCConfig = AMCConfig()
    force_config: ForceConfig = ForceConfig()

    def setup(self):
        c, a, f = self.config, self.amc_config, self.force_config
        if not c.amc_xattn:
            raise ValueError("AMCPolicy needs ModelConfig.amc_xattn=True (use model_from_config)")
        if not (a.latent_dim == f.latent_dim == c.amc_latent_dim):
            raise ValueError(
                f"latent widths disagree: AMCConfig {a.latent_dim}, ForceConfig {f.latent_dim}, "
                f"ModelConfig.amc_latent_dim {c.amc_latent_dim}"
            )
        super().setup()
        self.amc = AMC(a, c.llm.width, dtype=c.dtype)
        self.force = ForceRoute(f)

    @property
    def theta_max(self) -> float:
        """Bound of z_M = S(d, r; theta_max) in radians (`AMCConfig.theta_max`); also the z_M hinge's cap."""
        return self.amc_config.theta_max

    @property
    def force_theta_max(self) -> float:
        """Bound of z_exec = S(z_M, z_F; theta_max) in radians (`ForceConfig.theta_max`); also the B2 hinge's cap."""
        return self.force_config.theta_max

    # ------------------------------------------------------------------ the expert-0 pass
    def encode(self, obs: Observation, *, images: ImageMode = "full") -> Prefix:
        """ONE expert-0 pass over [prefix; Q1..Q4] under `query_attention_mask`; KV cache sliced to the prefix.

        images: "full" (z_M), "drop" (vision-free z_T: image tokens absent), "mask" (LA4VLA-style: slots kept,
        masked out).
        """
        p_tok, p_mask, _ = self.embed_prefix(obs, images=images)
        b, s = p_mask.shape
        q_tok = self.amc.query_tokens(b, p_tok.dtype)
        tokens = jnp.concatenate([p_tok, q_tok], axis=1)
        attn = query_attention_mask(p_mask, self.amc_config.query_mask)
        input_mask = jnp.concatenate([p_mask, jnp.ones((b, NUM_QUERIES), bool)], axis=1)
        positions = jnp.cumsum(input_mask.astype(jnp.int32), axis=1) - 1
        (hidden, _), (k, v) = self.PaliGemma.llm([tokens, None], positions, attn, [None, None])
        return Prefix(kv_cache=(k[:, :, :s], v[:, :, :s]), prefix_mask=p_mask, query_hidden=hidden[:, s:])

    def coordinates(self, prefix: Prefix, *, d_override: Float[Array, "B 2 Z"] | None = None) -> Coords:
        """Heads on Q1..Q4 -> Coords; `d_override` replaces d (final stabilization's teacher, interventions)."""
        return self.amc.coordinates(prefix.query_hidden, d_override)

    def codebook(self) -> Float[Array, "2 M Z"]:
        """The two arms' codebooks on the unit sphere, rows in `amc_jax.atoms.ATOM_NAMES` order."""
        return self.amc.codebook()

    # ------------------------------------------------------------------ force route
    def force_correct(
        self,
        z_m: Float[ArrayLike, "B 2 Z"],
        wrench_slow: Float[ArrayLike, "B 2 Ws C"],
        wrench_fast: Float[ArrayLike, "B 2 Wf C"],
        fast_valid: Bool[ArrayLike, "B 2 Wf"],
        rtc_offset: Int[ArrayLike, " B"],
    ) -> tuple[Float[Array, "B 2 Z"], Float[Array, "B 2 Z"]]:
        """(z_F, z_exec), z_exec = S(z_M, z_F; theta_max) from the nominal z_M (no input for a previous z_exec)."""
        return self.force.correct(z_m, wrench_slow, wrench_fast, fast_valid, rtc_offset)

    def force_predict(self, wrench_slow: Float[Array, "B 2 Ws C"]) -> Float[Array, "B 2 Hf 6"]:
        """B1: future 120 Hz wrench increments from the slow history (training only)."""
        return self.force.predict(wrench_slow)

    # ------------------------------------------------------------------ action expert
    def velocity(
        self,
        prefix: Prefix,
        x_t: Float[Array, "B H A"],
        time: Float[Array, " B"] | Float[Array, "B H"],
        z: Float[ArrayLike, "B 2 Z"] | None = None,
        update_mask: Float[ArrayLike, "B H"] | Bool[ArrayLike, "B H"] | None = None,
        *,
        return_hidden: bool = False,
    ):
        """v_t (B, H, A) of the action expert over the cached prefix, conditioned on z = [z^R, z^L] (None: plain).

        update_mask scales the cross-attention residual per action token (RTC: 0 on the committed prefix).
        return_hidden also returns the final action-expert hidden state (B, H, D_1) for the latent analysis.
        """
        cond = None if z is None else self.amc.arm_tokens(z)
        if update_mask is not None:
            update_mask = jnp.asarray(update_mask, jnp.float32)
        return self.denoise_step(
            prefix.kv_cache,
            prefix.prefix_mask,
            x_t,
            time,
            xattn_cond=cond,
            xattn_update_mask=update_mask,
            return_hidden=return_hidden,
        )

    # ------------------------------------------------------------------ sampling
    def sample_actions(
        self,
        rng,
        obs: Observation,
        *,
        num_steps: int = 10,
        noise: Float[ArrayLike, "B H A"] | None = None,
        images: ImageMode = "full",
        z_override: Float[ArrayLike, "B 2 Z"] | None = None,
        force: ForceInputs | None = None,
        rtc_prefix: Float[ArrayLike, "B H A"] | None = None,
        rtc_offset: Int[ArrayLike, " B"] | None = None,
        return_latent: bool = False,
    ):
        """Euler from t = 1 to 0 with the prefix KV cache computed once (`denoise`: `ops.flow.euler_integrate`).

        z = z_override if given, else z_M of the heads; with `force`, z = z_exec = S(z_M, z_F) at `rtc_offset`
        (0 if not given). With `rtc_prefix` and offset i, the first i actions are hard-clamped to the prefix before
        every Euler step and at the end, carry flow time 0, and get update mask 0: only the suffix is regenerated.
        """
        c = self.config
        b = obs.tokenized_prompt.shape[0]
        h, a = c.action_horizon, c.action_dim
        if rtc_prefix is not None and rtc_offset is None:
            raise ValueError("sample_actions: rtc_prefix needs rtc_offset")
        if noise is None:
            noise = jax.random.normal(rng, (b, h, a), jnp.float32)
        if noise.shape != (b, h, a):
            raise ValueError(f"noise must be {(b, h, a)}, got {noise.shape}")
        prefix = self.encode(obs, images=images)
        if z_override is not None:
            z = jnp.asarray(z_override, jnp.float32)
        else:
            z = self.coordinates(prefix).z_M
        offset = None if rtc_offset is None else jnp.broadcast_to(jnp.asarray(rtc_offset, jnp.int32), (b,))
        if force is not None:
            f_off = jnp.zeros((b,), jnp.int32) if offset is None else offset
            _, z = self.force_correct(z, force.wrench_slow, force.wrench_fast, force.fast_valid, f_off)
        x = self.denoise(prefix, z, noise, num_steps=num_steps, rtc_prefix=rtc_prefix, rtc_offset=offset)
        return (x, z) if return_latent else x

    # ------------------------------------------------------------------ init
    def __call__(self, obs: Observation, x_t, time, force: ForceInputs | None = None, rtc_offset=None):
        """Init entry point touching every parameter with ONE LLM pass (cheap to compile).

        Expert 0 reads [prefix; Q1..Q4] under the query mask, expert 1 reads the action tokens (which see the valid
        prefix, never the queries) with a zero arm-token condition; then the heads, the force route (correction and
        predictor) and the arm tokens of z_exec run on the query states. Returns (v, z_exec).
        """
        b = x_t.shape[0]
        p_tok, p_mask, _ = self.embed_prefix(obs)
        s = p_mask.shape[1]
        q_tok = self.amc.query_tokens(b, p_tok.dtype)
        s_tok, s_mask, s_ar, cond = self.embed_suffix(x_t, time)
        h = s_tok.shape[1]
        top = query_attention_mask(p_mask, self.amc_config.query_mask)  # (B, S+4, S+4)
        top = jnp.concatenate([top, jnp.zeros((b, s + NUM_QUERIES, h), bool)], axis=-1)
        bottom = suffix_attn_mask(p_mask, s_mask, s_ar)  # (B, H, S+H)
        bottom = jnp.concatenate([bottom[:, :, :s], jnp.zeros((b, h, NUM_QUERIES), bool), bottom[:, :, s:]], -1)
        mask = jnp.concatenate([top, bottom], axis=1)
        pq_mask = jnp.concatenate([p_mask, jnp.ones((b, NUM_QUERIES), bool)], axis=1)
        positions = jnp.concatenate(
            [
                jnp.cumsum(pq_mask.astype(jnp.int32), axis=1) - 1,
                jnp.sum(p_mask, axis=1, dtype=jnp.int32)[:, None] + jnp.cumsum(s_mask, axis=1) - 1,
            ],
            axis=1,
        )
        z0 = jnp.zeros((b, 2, self.config.amc_latent_dim), jnp.float32)
        (h0, h1), _ = self.PaliGemma.llm(
            [jnp.concatenate([p_tok, q_tok], axis=1), s_tok],
            positions,
            mask,
            [None, cond],
            xattn_cond=self.amc.arm_tokens(z0),
        )
        coords, _ = self.amc(h0[:, s:])
        if force is None:
            force = ForceInputs.zeros(self.force_config, b)
        if rtc_offset is None:
            rtc_offset = jnp.zeros((b,), jnp.int32)
        _, z_exec, _ = self.force(coords.z_M, force.wrench_slow, force.wrench_fast, force.fast_valid, rtc_offset)
        v = self.action_out_proj(h1[:, -self.config.action_horizon :].astype(jnp.float32))
        return v, self.amc.arm_tokens(z_exec)


def model_from_config(
    model_config: ModelConfig,
    amc_config: AMCConfig | None = None,
    force_config: ForceConfig | None = None,
    *,
    options: ModelOptions | None = None,
) -> AMCPolicy:
    """AMCPolicy with amc_xattn switched on and the latent width checked across the three configs.

    Missing AMC / force configs are taken from the same named variant as the model (paper, small, tiny). `options`
    (a run's `TrainConfig.model`) sets the theta_max of both spherical updates; it replaces the given or variant
    configs' `theta_max`, so the one value in the train config is the one the model applies.
    """
    variant = model_config.variant if model_config.variant in ("paper", "small", "tiny") else "paper"
    amc_config = amc_config or get_amc_variant(variant, latent_dim=model_config.amc_latent_dim)
    force_config = force_config or get_force_variant(variant, latent_dim=model_config.amc_latent_dim)
    if options is not None:
        amc_config = amc_config.replace(theta_max=options.theta_max)
        force_config = force_config.replace(theta_max=options.force_theta_max)
        if options.force_channels is not None:
            force_config = force_config.replace(channels=options.force_channels)
    if not (amc_config.latent_dim == force_config.latent_dim == model_config.amc_latent_dim):
        raise ValueError(
            f"latent widths disagree: AMCConfig {amc_config.latent_dim}, ForceConfig {force_config.latent_dim}, "
            f"ModelConfig.amc_latent_dim {model_config.amc_latent_dim}"
        )
    if not model_config.amc_xattn:
        model_config = model_config.replace(amc_xattn=True)
    return AMCPolicy(model_config, amc_config=amc_config, force_config=force_config)


def _init_inputs(model: AMCPolicy, batch_size: int):
    c = model.config
    obs = fake_observation(c, batch_size)
    x = jnp.zeros((batch_size, c.action_horizon, c.action_dim), jnp.float32)
    return obs, x, jnp.ones((batch_size,), jnp.float32)


def init_policy_params(model: AMCPolicy, rng, batch_size: int = 1) -> dict:
    """Real initialization of every AMCPolicy parameter (pure dict)."""
    return model.init(rng, *_init_inputs(model, batch_size))["params"]


def policy_param_shapes(model: AMCPolicy) -> dict:
    """`jax.eval_shape` of `init_policy_params`: ShapeDtypeStructs only, nothing allocated."""
    return jax.eval_shape(lambda r: init_policy_params(model, r), jax.random.key(0))


# ------------------------------------------------------------------------------------------- plain backbone
@flax.struct.dataclass
class PlainPrefix:
    """The plain backbone's cached prefix: kv_cache (K, V) each (L, B, S, Kh, Hd) and prefix_mask (B, S)."""

    kv_cache: tuple[Array, Array]
    prefix_mask: Bool[Array, "B S"]


class PlainPolicy(Pi05):
    """pi0.5 without the AMC and force routes, with `AMCPolicy`'s encode / velocity call surface.

    Parameters are exactly `Pi05`'s (no amc/, force/ or amc_xattn leaves; build with amc_xattn=False).
    """

    def setup(self):
        if self.config.amc_xattn:
            raise ValueError("PlainPolicy is the plain backbone: build it with ModelConfig.amc_xattn=False")
        super().setup()

    def encode(self, obs: Observation, *, images: ImageMode = "full") -> PlainPrefix:
        """The VLM prefix once: KV cache and padding mask (images as `Pi05.embed_prefix`)."""
        p_tok, p_mask, p_ar = self.embed_prefix(obs, images=images)
        return PlainPrefix(self.prefix_kv(p_tok, p_mask, p_ar), p_mask)

    def velocity(
        self,
        prefix: PlainPrefix,
        x_t: Float[Array, "B H A"],
        time: Float[Array, " B"] | Float[Array, "B H"],
        z: Float[ArrayLike, "B 2 Z"] | None = None,
        update_mask: Float[ArrayLike, "B H"] | Bool[ArrayLike, "B H"] | None = None,
        *,
        return_hidden: bool = False,
    ):
        """v_t (B, H, A) over the cached prefix. There is no latent route: z must be None; `update_mask` only gates
        the AMC residual and is ignored (RTC prefix clamping acts through the per-token time)."""
        if z is not None:
            raise ValueError("PlainPolicy (route plain) has no latent route: z must be None")
        del update_mask
        return self.denoise_step(prefix.kv_cache, prefix.prefix_mask, x_t, time, return_hidden=return_hidden)


def masked_image_observation(obs: Observation, config: ModelConfig) -> Observation:
    """`obs` with every missing camera slot filled by zeros and a False mask (for images="mask" encodes).

    A "mask" encode never reads pixels (the slots become zero tokens with padding mask 0, `Pi05.embed_prefix`), so a
    vision-free batch need not carry images: the slots are made here, inside the jitted step, at no transfer cost.
    """
    b = obs.tokenized_prompt.shape[0]
    s = config.image_size
    images, masks = dict(obs.images), dict(obs.image_masks)
    for k in config.camera_names:
        if k not in images or k not in masks:
            images[k] = jnp.zeros((b, s, s, 3), jnp.float32)
            masks[k] = jnp.zeros((b,), bool)
    return obs.replace(images=images, image_masks=masks)

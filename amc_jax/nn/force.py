"""The force route: per-arm force-state encoder, RTC-phase force adapter, and B1's training-only GRU predictor.

Paper, Sec. "Force-Responsive Latent Modulation", eq. (force):
    q^{a,(i)}      = LN(W_q z_M^a + phi_i)
    z_F^{a,(i)}    = W_o swish(W_h CA_2(q^{a,(i)}, [F_slow^a; F_fast^{a,(i)}]))     (W_o zero-initialized)
    z_exec^{a,(i)} = S(z_M^a, z_F^{a,(i)}; theta_max)    (paper pi/4; `ForceConfig.theta_max`)
Per arm, non-overlapping groups of 4 consecutive 120 Hz force-state samples (wrench 6 + state 16 = C channels) are
projected into tokens (120 Hz -> 30 Hz), passed through a shared two-layer temporal transformer and an arm-specific
projection. The newest 120 samples before the anchor give 30 slow tokens; at RTC offset i, at most 40 post-anchor
samples give 10 fast tokens. The two streams share the encoder but meet only in the adapter's cross-attention.

Decisions (documented, tested in tests/nn/test_force.py):
  * Windows are end-aligned: index -1 of a window is the newest sample, and the lag embedding is indexed by the token
    lag from the window's end (lag 0 = newest token), as in the authors' code.
  * Fast window validity: at offset i the executed prefix is i actions = 4 i post-anchor samples, of which the newest
    min(4 i, 40) fill the END of the 40-sample window; the first 40 - min(4 i, 40) entries are not yet available.
    `fast_valid_mask(i)` builds that mask; a token is valid iff all 4 of its samples are. At i = 0 no fast token
    exists and the adapter reads the 30 slow tokens only.
  * Temporal attention is causal (a token sees itself and older tokens): the encoding of a token never depends on
    samples newer than itself, so a growing fast window leaves older tokens' encodings unchanged. Invalid tokens
    are masked as keys; each token always sees itself, so no softmax row is empty.
  * Widths: the paper gives only the 512-D tokens and the 12.40M budget. Encoder width 512, 8 heads, MLP 3072,
    adapter shared by the arms (the arm enters through z_M^a and the arm-specific projection), adapter MLP 2048:
    12.41M deployed (tests/nn/test_policy_budget.py).
  * Robustness: the force route runs in float32; the encoder is pre-LN with a final LN, so the memory is bounded
    for any finite input; a non-finite z_F (e.g. a NaN sensor sample) is replaced by 0, so z_exec = z_M.
  * Non-accumulation: z_exec is always S(z_M, z_F) from the fixed nominal z_M; the API takes no previous z_exec.

Axis legend: B batch, 2 arms [right, left], W 120 Hz samples, C channels, T tokens (W / 4), D encoder width,
Z latent width (512), H predictor horizon (future 120 Hz samples), N heads.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import flax.linen as nn
import jax
import jax.numpy as jnp
from jaxtyping import Array
from jaxtyping import ArrayLike
from jaxtyping import Bool
from jaxtyping import Float
from jaxtyping import Int
from jaxtyping import Real

from amc_jax.conventions import FAST_SAMPLES
from amc_jax.conventions import FUTURE_SAMPLES
from amc_jax.conventions import SAMPLES_PER_FRAME
from amc_jax.conventions import SLOW_SAMPLES
from amc_jax.conventions import STATE_DIM
from amc_jax.conventions import THETA_MAX_DEG
from amc_jax.conventions import WRENCH_DIM
from amc_jax.conventions import fast_window_valid
from amc_jax.ops.sphere import spherical_update

_HI = jax.lax.Precision.HIGHEST


@dataclasses.dataclass(frozen=True)
class ForceConfig:
    """Force route sizes (paper variant by default; `tiny()` for CPU tests)."""

    channels: int = WRENCH_DIM + STATE_DIM  # C: wrench 6 + robot state 16 per 120 Hz sample
    group: int = SAMPLES_PER_FRAME  # samples per token (120 Hz -> 30 Hz)
    slow_samples: int = SLOW_SAMPLES  # newest pre-anchor samples -> 30 slow tokens
    fast_samples: int = FAST_SAMPLES  # at most 40 post-anchor samples -> 10 fast tokens
    width: int = 512  # temporal transformer width
    depth: int = 2
    num_heads: int = 8
    mlp_dim: int = 3072
    attention: Literal["causal", "bidirectional"] = "causal"
    latent_dim: int = 512  # Z (must equal AMCConfig.latent_dim)
    adapter_heads: int = 2  # CA_2
    adapter_hidden: int = 2048  # W_h width
    # Hard cap of z_exec = S(z_M, z_F; theta_max), radians; set through TrainConfig.model (nn.config.ModelOptions).
    theta_max: float = math.radians(THETA_MAX_DEG)
    max_offset: int = 50  # largest RTC offset the phase embedding is meant for (= horizon)
    # B1 predictor (training only)
    predictor_steps: int = FUTURE_SAMPLES  # future 120 Hz samples
    predictor_channels: int = WRENCH_DIM  # wrench increments
    predictor_hidden: int = 512
    predictor_phase_dim: int = 64

    def __post_init__(self):
        for name in ("slow_samples", "fast_samples"):
            if getattr(self, name) % self.group:
                raise ValueError(f"ForceConfig.{name}={getattr(self, name)} is not a multiple of group={self.group}")
        if self.width % self.num_heads or self.latent_dim % self.adapter_heads:
            raise ValueError("ForceConfig: width / latent_dim must be divisible by num_heads / adapter_heads")
        if self.latent_dim % 2:
            raise ValueError(f"ForceConfig.latent_dim must be even (sinusoidal phase), got {self.latent_dim}")
        if self.attention not in ("causal", "bidirectional"):
            raise ValueError(f"ForceConfig.attention must be 'causal' or 'bidirectional', got {self.attention!r}")
        if not 0.0 < self.theta_max <= math.pi:
            raise ValueError(f"ForceConfig.theta_max must be in (0, pi], got {self.theta_max}")

    @property
    def slow_tokens(self) -> int:
        return self.slow_samples // self.group

    @property
    def fast_tokens(self) -> int:
        return self.fast_samples // self.group

    @classmethod
    def paper(cls, **kw) -> ForceConfig:
        return cls(**kw)

    @classmethod
    def small(cls, **kw) -> ForceConfig:
        return cls(**{"width": 128, "num_heads": 4, "mlp_dim": 512, "latent_dim": 512, "adapter_hidden": 256,
                      "predictor_hidden": 128, **kw})  # fmt: skip

    @classmethod
    def tiny(cls, **kw) -> ForceConfig:
        return cls(**{"width": 16, "num_heads": 2, "mlp_dim": 32, "latent_dim": 32, "adapter_hidden": 16,
                      "predictor_steps": 8, "predictor_hidden": 16, "predictor_phase_dim": 8, **kw})  # fmt: skip

    def replace(self, **kw) -> ForceConfig:
        return dataclasses.replace(self, **kw)


def get_force_variant(name: str, **kw) -> ForceConfig:
    try:
        return {"paper": ForceConfig.paper, "small": ForceConfig.small, "tiny": ForceConfig.tiny}[name](**kw)
    except KeyError:
        raise KeyError(f"unknown force variant {name!r}; known: paper, small, tiny") from None


def fast_valid_mask(
    rtc_offset: Int[ArrayLike, " B"], fast_samples: int = FAST_SAMPLES, samples_per_action: int = SAMPLES_PER_FRAME
) -> Bool[Array, "B W"]:
    """Which entries of the end-aligned fast window exist at RTC offset i: the last min(4 i, fast_samples)."""
    return fast_window_valid(rtc_offset, fast_samples, samples_per_action, xp=jnp)


def phase_embedding(offset: Real[ArrayLike, " B"], dim: int, max_offset: int = 50) -> Float[Array, "B Z"]:
    """phi_i: sinusoidal embedding of the RTC offset i (in actions), periods from 1 to 4 * max_offset, sin first.

    Real-valued offsets are fine: the force predictor embeds its future steps k as floats."""
    fraction = jnp.linspace(0.0, 1.0, dim // 2, dtype=jnp.float32)
    period = 1.0 * (4.0 * max_offset) ** fraction
    angle = jnp.asarray(offset, jnp.float32)[..., None] * (2 * jnp.pi / period)
    return jnp.concatenate([jnp.sin(angle), jnp.cos(angle)], axis=-1)


def _attend(q, k, v, mask):
    """Multi-head attention: q (..., T, N, Hd), k/v (..., S, N, Hd), mask (..., T, S) -> (..., T, N, Hd)."""
    logits = jnp.einsum("...tnh,...snh->...nts", q, k, precision=_HI) / math.sqrt(q.shape[-1])
    logits = jnp.where(mask[..., None, :, :], logits, -1e30)
    probs = jax.nn.softmax(logits, axis=-1)
    return jnp.einsum("...nts,...snh->...tnh", probs, v, precision=_HI)


class _MHA(nn.Module):
    num_heads: int
    out_features: int
    out_init: nn.initializers.Initializer = nn.initializers.lecun_normal()

    @nn.compact
    def __call__(self, x_q, x_kv, mask):
        width = self.out_features
        hd = width // self.num_heads
        dense = lambda name: nn.DenseGeneral((self.num_heads, hd), name=name, precision=_HI)  # noqa: E731
        q, k, v = dense("q")(x_q), dense("k")(x_kv), dense("v")(x_kv)
        out = _attend(q, k, v, mask)
        return nn.DenseGeneral(width, axis=(-2, -1), name="out", kernel_init=self.out_init, precision=_HI)(out)


class _Block(nn.Module):
    """Pre-LN transformer block (self-attention + GELU MLP) of the temporal encoder."""

    num_heads: int
    mlp_dim: int

    @nn.compact
    def __call__(self, x, mask):
        width = x.shape[-1]
        h = nn.LayerNorm(name="ln_attn")(x)
        x = x + _MHA(self.num_heads, width, name="attn")(h, h, mask)
        h = nn.LayerNorm(name="ln_mlp")(x)
        h = nn.Dense(width, name="mlp_out", precision=_HI)(
            nn.gelu(nn.Dense(self.mlp_dim, name="mlp_in", precision=_HI)(h))
        )
        return x + h


class ForceEncoder(nn.Module):
    """Force-state samples of both arms -> per-arm tokens: (B, 2, W, C) -> (B, 2, W/4, Z) (params force/encoder)."""

    config: ForceConfig

    @nn.compact
    def __call__(
        self, samples: Float[ArrayLike, "B 2 W C"], valid: Bool[ArrayLike, "B 2 W"] | None = None
    ) -> tuple[Float[Array, "B 2 T Z"], Bool[Array, "B 2 T"]]:
        cfg = self.config
        if samples.ndim != 4 or samples.shape[1] != 2 or samples.shape[-1] != cfg.channels:
            raise ValueError(f"force samples must be (B, 2, W, C={cfg.channels}) [right, left], got {samples.shape}")
        b, _, w, c = samples.shape
        if w % cfg.group:
            raise ValueError(f"force window of {w} samples is not a multiple of group={cfg.group}")
        t = w // cfg.group
        if t > cfg.slow_tokens:
            raise ValueError(f"force window of {t} tokens exceeds the lag table ({cfg.slow_tokens} tokens)")
        if valid is None:
            valid = jnp.ones(samples.shape[:3], bool)
        tok_valid = jnp.all(valid.reshape(b, 2, t, cfg.group), axis=-1)
        x = samples.astype(jnp.float32).reshape(b, 2, t, cfg.group * c)
        x = jnp.where(tok_valid[..., None], x, 0.0)  # padding content never reaches a valid token
        x = nn.Dense(cfg.width, name="tokenize", precision=_HI)(x)
        lag_table = self.param("lag_embed", nn.initializers.normal(0.02), (cfg.slow_tokens, cfg.width))
        x = x + lag_table[::-1][cfg.slow_tokens - t :]  # end-aligned: the last token gets lag 0
        mask = tok_valid[..., None, :] | jnp.eye(t, dtype=bool)
        if cfg.attention == "causal":
            mask &= jnp.tril(jnp.ones((t, t), bool))
        for i in range(cfg.depth):
            x = _Block(cfg.num_heads, cfg.mlp_dim, name=f"block_{i}")(x, mask)
        x = nn.LayerNorm(name="ln_final")(x)
        proj = self.param(
            "arm_proj", nn.initializers.lecun_normal(in_axis=-2, out_axis=-1, batch_axis=(0,)),
            (2, cfg.width, cfg.latent_dim),
        )  # fmt: skip
        proj_b = self.param("arm_proj_bias", nn.initializers.zeros, (2, cfg.latent_dim))
        x = jnp.einsum("bawd,adz->bawz", x, proj, precision=_HI) + proj_b[None, :, None]
        return x, tok_valid


class ForceAdapter(nn.Module):
    """Eq. (force): z_F = W_o swish(W_h CA_2(LN(W_q z_M + phi_i), memory)), W_o zero-init (params force/adapter)."""

    config: ForceConfig

    @nn.compact
    def __call__(
        self,
        z_m: Float[ArrayLike, "B 2 Z"],
        memory: Float[Array, "B 2 S Z"],
        memory_valid: Bool[Array, "B 2 S"],
        rtc_offset: Int[ArrayLike, " B"],
    ) -> Float[Array, "B 2 Z"]:
        cfg = self.config
        z = cfg.latent_dim
        phi = phase_embedding(rtc_offset, z, cfg.max_offset)  # (B, Z)
        q = nn.Dense(z, name="w_q", precision=_HI)(z_m.astype(jnp.float32)) + phi[:, None, :]
        q = nn.LayerNorm(name="ln_q")(q)[:, :, None, :]  # (B, 2, 1, Z)
        mask = memory_valid[:, :, None, :]  # (B, 2, 1, S)
        h = _MHA(cfg.adapter_heads, z, name="cross_attn")(q, memory, mask)[:, :, 0]
        h = nn.swish(nn.Dense(cfg.adapter_hidden, name="w_h", precision=_HI)(h))
        return nn.Dense(z, name="w_o", kernel_init=nn.initializers.zeros, precision=_HI)(h)


class ForcePredictor(nn.Module):
    """B1's training-only future-force decoder (params force/predictor, excluded from the deployed budget).

    The slow tokens of an arm are pooled (mean and newest token) into the initial state of a one-layer GRU; its
    input at future step k is a phase MLP of k / H; a linear readout gives the wrench increment w_{t+k} - w_t of
    every future 120 Hz sample k = 1..H. Arms share weights (the tokens are already arm-specific).
    """

    config: ForceConfig

    @nn.compact
    def __call__(self, slow_tokens: Float[Array, "B 2 T Z"]) -> Float[Array, "B 2 H 6"]:
        cfg = self.config
        pooled = jnp.concatenate([slow_tokens.mean(axis=2), slow_tokens[:, :, -1]], axis=-1)
        h0 = jnp.tanh(nn.Dense(cfg.predictor_hidden, name="init")(pooled))  # (B, 2, Hp)
        steps = (jnp.arange(1, cfg.predictor_steps + 1, dtype=jnp.float32) / cfg.predictor_steps)[:, None]
        phase = phase_embedding(steps[:, 0] * cfg.predictor_steps, cfg.predictor_phase_dim, cfg.predictor_steps)
        phase = nn.Dense(cfg.predictor_hidden, name="phase_out")(
            nn.swish(nn.Dense(cfg.predictor_hidden, name="phase_in")(phase))
        )  # (H, Hp)
        carry = h0.reshape(-1, cfg.predictor_hidden)
        xs = jnp.broadcast_to(phase[None], (carry.shape[0], cfg.predictor_steps, cfg.predictor_hidden))
        ys = nn.RNN(nn.GRUCell(cfg.predictor_hidden, name="gru"))(xs, initial_carry=carry)  # (B*2, H, Hp)
        out = nn.Dense(cfg.predictor_channels, name="readout")(ys)
        return out.reshape(*slow_tokens.shape[:2], cfg.predictor_steps, cfg.predictor_channels)


class ForceRoute(nn.Module):
    """Encoder + adapter (+ predictor) of both arms: params `force/{encoder,adapter,predictor}` in the policy."""

    config: ForceConfig

    def setup(self):
        self.encoder = ForceEncoder(self.config)
        self.adapter = ForceAdapter(self.config)
        self.predictor = ForcePredictor(self.config)

    def _check(self, name, x, w):
        cfg = self.config
        if x.ndim != 4 or x.shape[1] != 2 or x.shape[2] != w or x.shape[3] != cfg.channels:
            raise ValueError(f"{name} must be (B, 2, {w}, {cfg.channels}) ordered [right, left], got {x.shape}")

    def correct(
        self,
        z_m: Float[ArrayLike, "B 2 Z"],
        wrench_slow: Float[ArrayLike, "B 2 Ws C"],
        wrench_fast: Float[ArrayLike, "B 2 Wf C"],
        fast_valid: Bool[ArrayLike, "B 2 Wf"],
        rtc_offset: Int[ArrayLike, " B"],
    ) -> tuple[Float[Array, "B 2 Z"], Float[Array, "B 2 Z"]]:
        """(z_F, z_exec) for the current histories; z_exec = S(z_M, z_F; theta_max), always from the nominal z_M."""
        cfg = self.config
        self._check("wrench_slow", wrench_slow, cfg.slow_samples)
        self._check("wrench_fast", wrench_fast, cfg.fast_samples)
        b = z_m.shape[0]
        if z_m.shape != (b, 2, cfg.latent_dim):
            raise ValueError(f"z_M must be (B, 2, {cfg.latent_dim}), got {z_m.shape}")
        if fast_valid.shape != wrench_fast.shape[:3]:
            raise ValueError(f"fast_valid must be {wrench_fast.shape[:3]}, got {fast_valid.shape}")
        rtc_offset = jnp.broadcast_to(jnp.asarray(rtc_offset, jnp.int32), (b,))
        slow, slow_ok = self.encoder(wrench_slow)
        fast, fast_ok = self.encoder(wrench_fast, jnp.asarray(fast_valid, bool))
        memory = jnp.concatenate([slow, fast], axis=2)
        memory_ok = jnp.concatenate([slow_ok, fast_ok], axis=2)
        z_f = self.adapter(z_m, memory, memory_ok, rtc_offset)
        z_f = jnp.where(jnp.all(jnp.isfinite(z_f), axis=-1, keepdims=True), z_f, 0.0)
        z_exec = spherical_update(z_m.astype(jnp.float32), z_f, cfg.theta_max)
        return z_f, z_exec

    def predict(self, wrench_slow: Float[Array, "B 2 Ws C"]) -> Float[Array, "B 2 H 6"]:
        """B1: future wrench increments from the slow history (training only)."""
        self._check("wrench_slow", wrench_slow, self.config.slow_samples)
        slow, _ = self.encoder(wrench_slow)
        return self.predictor(slow)

    def __call__(self, z_m, wrench_slow, wrench_fast, fast_valid, rtc_offset):
        """Touch every parameter (init): correction and prediction."""
        z_f, z_exec = self.correct(z_m, wrench_slow, wrench_fast, fast_valid, rtc_offset)
        return z_f, z_exec, self.predict(wrench_slow)

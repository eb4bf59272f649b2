"""Mixture of Gemma experts sharing one attention per layer (pi0.5's PaliGemma + action expert; openpi.md a-c).

Axis legend (einsum letters): B batch, T query tokens, S key tokens, D width (per expert), F MLP hidden,
N query heads, K kv heads, G = N / K query heads per kv head, H head dim, L layers, Z AMC latent width.

Per layer, each expert i with input tokens has its own norms, Q/K/V and FFN; the Q/K/V of all present experts
are concatenated along the sequence, RoPE'd with the shared positions, attended jointly under one mask, split
back and projected by each expert's own output einsum. Parameters of expert 0 carry no suffix, expert 1 gets
`_1`, so PaliGemma and openpi pi0.5 weights load unchanged. Layers are `nn.scan`-ned: every layer parameter is
stacked on axis 0 under `layers/...`.

Action expert (expert 1) specifics:
  * AdaRMS with a per-token condition c (B, S, D): Dense_0 (zero init) -> scale | shift | gate per token;
    normed * (1 + scale) + shift; the gate multiplies the residual branch (adaLN-Zero: off at init).
  * AMC cross-attention residual (paper eq. latent-conditioning), when the model is built with amc_xattn and
    `xattn_cond` (B, 2, Z) = [z^R, z^L] is given: placed after expert 1's self-attention residual and before its
    FFN, x <- x + update_mask * W_o softmax(q k^T / sqrt(Hd)) v with q = W_q LN(x), k, v = W_k, W_v xattn_cond,
    2 heads, zero-initialized W_o. Parameters: `layers/amc_xattn/{ln,q,k,v,out}`.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

from amc_jax.nn.config import GemmaConfig
from amc_jax.nn.posemb import apply_rope
from amc_jax.nn.siglip import remat_policy

# openpi's mask fill value: large negative but finite in bfloat16 and float32.
MASK_FILL = -2.3819763e38


def _name(name: str, i: int) -> str:
    return name if i == 0 else f"{name}_{i}"


def _fan_in_init(in_axis, out_axis, batch_axis=()):
    return nn.initializers.variance_scaling(
        1.0, "fan_in", "truncated_normal", in_axis=in_axis, out_axis=out_axis, batch_axis=batch_axis
    )


class Einsum(nn.Module):
    """A single weight `w` applied with an einsum; weights cast to the activation dtype (mixed precision)."""

    shape: tuple[int, ...]
    init_fn: nn.initializers.Initializer = nn.initializers.zeros
    param_dtype: str = "float32"

    @nn.compact
    def __call__(self, eqn: str | None = None, x=None):
        w = self.param("w", self.init_fn, self.shape, self.param_dtype)
        if eqn is None:  # the weight itself (a fused projection reads several before one matmul)
            return w
        return jnp.einsum(eqn, x, w.astype(x.dtype))


@flax.struct.dataclass
class XattnFold:
    """The AMC cross-attention of one layer folded through its two fixed arm tokens (the inference fast path: z is
    fixed over a chunk, so this is computed once per chunk, `nn.fast_infer.fold_xattn`).

    With h = LN(x), q = h W_q + b_q, k_j, v_j the arm tokens' keys / values (j = R, L) and s = Hd ** -0.5:
      logits[n, j] = s q_n . k_jn = h . (s W_q[:, n] k_jn) + s b_qn . k_jn       -> qk (B, D, N, 2), qk_bias (B, N, 2)
      out = sum_n (sum_j p[n, j] v_jn) W_o[n] + b_o = sum_{n, j} p[n, j] (v_jn W_o[n]) + b_o  -> vo (B, N, 2, D)
    the same function with two small matmuls per step instead of five projections and two attention products."""

    qk: jax.Array
    qk_bias: jax.Array
    vo: jax.Array


@flax.struct.dataclass
class Modulation:
    """Precomputed AdaRMS modulations (the inference fast path, `nn.fast_infer`): tables {norm name: (B, K, 3 D)},
    the outputs of each norm's `Dense_0` for K distinct conditions, and index (B, S): the row of each token. An
    `RMSNorm` given one gathers its own table (by its name) instead of running its Dense."""

    tables: dict
    index: jax.Array


def _rows(table, index):
    """table (B, K, F), index (B, S) int -> (B, S, F) = table[b, index[b, s]]. For a few rows (the fast path's K = 2)
    a chain of selects, which fuses into the norm's elementwise math (a gather would be a kernel of its own)."""
    k = table.shape[1]
    if k > 4:
        return jnp.take_along_axis(table, index[..., None].astype(jnp.int32), axis=1)
    out = table[:, :1]
    for j in range(1, k):
        out = jnp.where((index == j)[..., None], table[:, j : j + 1], out)
    return jnp.broadcast_to(out, (*index.shape, table.shape[-1]))


class RMSNorm(nn.Module):
    """RMSNorm (1 + scale), eps 1e-6, variance in float32; AdaRMS when `cond` is given (then returns a gate).

    cond: (B, S, D) per token, (B, D) per example, or a tuple (table (B, K, D), index (B, S) int): K distinct
    conditions (e.g. the two flow times of an RTC chunk, t and 0), modulated K times and gathered per token; the
    modulation is row-wise, so this equals the per-token condition `table[b, index[b, s]]` (`nn.fast_infer`).
    """

    param_dtype: str = "float32"

    @nn.compact
    def __call__(self, x, cond=None):
        dtype = x.dtype
        var = jnp.mean(jnp.square(x.astype(jnp.float32)), axis=-1, keepdims=True)
        normed = x.astype(jnp.float32) * jax.lax.rsqrt(var + 1e-6)
        if cond is None:
            scale = self.param("scale", nn.initializers.zeros, (x.shape[-1],), self.param_dtype)
            return (normed * (1 + scale.astype(jnp.float32))).astype(dtype), None
        if isinstance(cond, Modulation):  # precomputed: no Dense here (its parameters stay unread)
            modulation = _rows(cond.tables[self.name], cond.index)
            scale, shift, gate = jnp.split(modulation.astype(jnp.float32), 3, axis=-1)
            return (normed * (1 + scale) + shift).astype(dtype), gate.astype(dtype)
        index = None
        if isinstance(cond, tuple):  # (table (B, K, D), index (B, S)): K distinct conditions, one per token
            cond, index = cond
            if cond.ndim != 3 or index.shape != x.shape[:2]:
                raise ValueError(f"AdaRMS table {cond.shape} / index {index.shape} do not match tokens {x.shape}")
        elif cond.ndim == 2:  # one condition per example -> broadcast over tokens
            cond = cond[:, None, :]
        if cond.ndim != 3 or cond.shape[0] != x.shape[0] or (index is None and cond.shape[1] not in (1, x.shape[1])):
            raise ValueError(f"AdaRMS condition {cond.shape} does not match tokens {x.shape} (want (B, S, D))")
        modulation = nn.Dense(
            3 * x.shape[-1], kernel_init=nn.initializers.zeros, dtype=dtype, param_dtype=self.param_dtype
        )(cond.astype(dtype))
        if index is not None:  # K modulations (not one per token), gathered per token
            modulation = _rows(modulation, index)
        scale, shift, gate = jnp.split(modulation.astype(jnp.float32), 3, axis=-1)
        out = normed * (1 + scale) + shift
        return out.astype(dtype), gate.astype(dtype)


def _gated_residual(x, y, gate):
    return x + y if gate is None else x + y * gate


ATTN_IMPLS = ("einsum", "xla", "cudnn")


def _prepared_only(key, shape, dtype=jnp.float32):
    """Init of a fused weight: never drawn (flax evaluates it only for its shape); a parameter tree without it is
    refused by flax by name ("Could not find parameter named qkv_fused_1"): `nn.fast_infer.prepare_params` adds it."""
    return jnp.zeros(shape, dtype)


class Attention(nn.Module):
    """Joint attention over the concatenated tokens of all present experts (MQA when K = 1).

    Inference fast-path switches (`nn.fast_infer`; the defaults are the reference):
      fused_qkv: the action expert's Q and K/V projections as ONE matmul on `qkv_fused_1` (D, (N + 2 K) H), the
        two weights laid side by side once by `nn.fast_infer.prepare_params` (a layout made in the graph would
        be rebuilt in every Euler step).
      split_kv: with a KV cache, the logits over [cache | present] as two matmuls and one softmax over both, so
        the cache is never copied into a concatenation (the same function).
      impl: "einsum" (fp32 logits, openpi's mask fill), or `jax.nn.dot_product_attention` with implementation
        "xla" / "cudnn" (cuDNN: bf16 only; slower than the einsum for the 50-token steps on an H100).
    """

    configs: Sequence[GemmaConfig]
    param_dtype: str = "float32"
    fused_qkv: bool = False
    impl: str = "einsum"
    split_kv: bool = False

    @nn.compact
    def __call__(self, xs, positions, mask, kv_cache):
        c0 = self.configs[0]
        n, k_heads, hd = c0.num_heads, c0.num_kv_heads, c0.head_dim
        if self.impl not in ATTN_IMPLS:
            raise ValueError(f"Attention.impl must be one of {ATTN_IMPLS}, got {self.impl!r}")
        qs, ks, vs = [], [], []
        for i, (x, cfg) in enumerate(zip(xs, self.configs)):
            if x is None:
                continue
            if self.fused_qkv and i > 0:  # the action expert: weights laid out once (prepare_params)
                w = self.param(_name("qkv_fused", i), _prepared_only, (cfg.width, (n + 2 * k_heads) * hd))
                y = jnp.dot(x, w.astype(x.dtype))
                qs.append(y[..., : n * hd].reshape(*x.shape[:2], n, hd))
                kv = y[..., n * hd :].reshape(*x.shape[:2], 2, k_heads, hd)
                ks.append(kv[:, :, 0])
                vs.append(kv[:, :, 1])
                continue
            q = Einsum((n, cfg.width, hd), _fan_in_init(-2, -1, (0,)), self.param_dtype, name=_name("q_einsum", i))(
                "BTD,NDH->BTNH", x
            )
            kv = Einsum(
                (2, k_heads, cfg.width, hd), _fan_in_init(-2, -1, (0, 1)), self.param_dtype, name=_name("kv_einsum", i)
            )("BSD,CKDH->CBSKH", x)
            qs.append(q)
            ks.append(kv[0])
            vs.append(kv[1])
        q, k, v = (jnp.concatenate(t, axis=1) for t in (qs, ks, vs))
        if positions.shape != q.shape[:2]:
            raise ValueError(f"positions {positions.shape} do not match the present tokens {q.shape[:2]}")
        q = apply_rope(q, positions)
        q = q * jnp.asarray(hd**-0.5, q.dtype)
        k = apply_rope(k, positions)
        b, t = q.shape[:2]
        if kv_cache is not None and self.split_kv and self.impl == "einsum":
            k_cache, v_cache = (c.astype(k.dtype) for c in kv_cache)
            sc = k_cache.shape[1]
            if mask.shape != (b, t, sc + k.shape[1]):
                raise ValueError(f"attention mask {mask.shape} does not match (B, T, S) = {(b, t, sc + k.shape[1])}")
            qg = q.reshape(b, t, k_heads, n // k_heads, hd)
            parts = []
            for kk, m in ((k_cache, mask[:, :, :sc]), (k, mask[:, :, sc:])):
                lg = jnp.einsum("BTKGH,BSKH->BKGTS", qg, kk, preferred_element_type=jnp.float32)
                parts.append(jnp.where(m[:, None, None, :, :], lg, MASK_FILL))
            top = jnp.maximum(jnp.max(parts[0], axis=-1, keepdims=True), jnp.max(parts[1], axis=-1, keepdims=True))
            ex = [jnp.exp(lg - top) for lg in parts]
            denom = jnp.sum(ex[0], axis=-1, keepdims=True) + jnp.sum(ex[1], axis=-1, keepdims=True)
            enc = sum(
                jnp.einsum("BKGTS,BSKH->BTKGH", (e / denom).astype(k.dtype), vv) for e, vv in zip(ex, (v_cache, v))
            ).reshape(b, t, n, hd)
            # the [cache | present] keys / values, as the reference returns them (dropped by a caller that
            # does not keep them: the steps' callers do not)
            k = jnp.concatenate([k_cache, k], axis=1)
            v = jnp.concatenate([v_cache, v], axis=1)
        else:
            if kv_cache is not None:
                k_cache, v_cache = kv_cache
                k = jnp.concatenate([k_cache.astype(k.dtype), k], axis=1)
                v = jnp.concatenate([v_cache.astype(v.dtype), v], axis=1)
            s = k.shape[1]
            if mask.shape != (b, t, s):
                raise ValueError(f"attention mask {mask.shape} does not match (B, T, S) = {(b, t, s)}")
            if self.impl == "einsum":
                qg = q.reshape(b, t, k_heads, n // k_heads, hd)
                logits = jnp.einsum("BTKGH,BSKH->BKGTS", qg, k, preferred_element_type=jnp.float32)
                logits = jnp.where(mask[:, None, None, :, :], logits, MASK_FILL)
                probs = jax.nn.softmax(logits, axis=-1).astype(k.dtype)
                enc = jnp.einsum("BKGTS,BSKH->BTKGH", probs, v).reshape(b, t, n, hd)
            else:  # q is already scaled by hd ** -0.5
                enc = jax.nn.dot_product_attention(q, k, v, mask=mask[:, None], scale=1.0, implementation=self.impl)
        outs, start = [], 0
        for i, (x, cfg) in enumerate(zip(xs, self.configs)):
            if x is None:
                outs.append(None)
                continue
            end = start + x.shape[1]
            proj = Einsum(
                (n, hd, cfg.width), _fan_in_init((-3, -2), -1), self.param_dtype, name=_name("attn_vec_einsum", i)
            )
            # named for the save_attention remat policy (nn.siglip.remat_policy)
            outs.append(checkpoint_name(proj("BTNH,NHD->BTD", enc[:, start:end]), "attn_out"))
            start = end
        return outs, (k, v)


class FeedForward(nn.Module):
    """GeGLU: gelu_tanh(x W_gate) * (x W_up) W_down; params gating_einsum (2, D, F) and linear (F, D)."""

    features: int
    hidden_dim: int
    param_dtype: str = "float32"
    # gate and up as one matmul on `gating_fused` (D, 2 F), laid out once by nn.fast_infer.prepare_params
    fused: bool = False

    @nn.compact
    def __call__(self, x):
        if self.fused:  # parameters declared in the reference's order (initialization draws follow it)
            w = self.param("gating_fused", _prepared_only, (self.features, 2 * self.hidden_dim)).astype(x.dtype)
        else:
            w_gating = self.param(
                "gating_einsum", _fan_in_init(-2, -1, (0,)), (2, self.features, self.hidden_dim), self.param_dtype
            ).astype(x.dtype)
        w_linear = self.param(
            "linear", _fan_in_init(-2, -1), (self.hidden_dim, self.features), self.param_dtype
        ).astype(x.dtype)
        if self.fused:
            both = jnp.dot(x, w)
            gate, up = nn.gelu(both[..., : self.hidden_dim], approximate=True), both[..., self.hidden_dim :]
        else:
            gate = nn.gelu(jnp.dot(x, w_gating[0]), approximate=True)
            up = jnp.dot(x, w_gating[1])
        return jnp.dot(gate * up, w_linear)


class LatentCrossAttention(nn.Module):
    """AMC residual cross-attention from expert-1 tokens to the two arm latents (paper eq. latent-conditioning)."""

    width: int
    num_heads: int
    head_dim: int
    param_dtype: str = "float32"

    @nn.compact
    def __call__(self, x, cond, update_mask):
        dtype = x.dtype
        kw = dict(dtype=dtype, param_dtype=self.param_dtype)
        h = nn.LayerNorm(epsilon=1e-6, name="ln", **kw)(x)
        out_proj = nn.DenseGeneral(self.width, axis=(-2, -1), kernel_init=nn.initializers.zeros, name="out", **kw)
        if isinstance(cond, XattnFold):  # folded once per chunk (nn.fast_infer): q / k / v stay unread here
            logits = jnp.einsum("BTD,BDNS->BNTS", h, cond.qk.astype(dtype), preferred_element_type=jnp.float32)
            logits = logits + cond.qk_bias.astype(jnp.float32)[:, :, None, :]
            probs = jax.nn.softmax(logits, axis=-1).astype(dtype)
            bias = self.variables["params"]["out"]["bias"].astype(dtype)
            out = jnp.einsum("BNTS,BNSD->BTD", probs, cond.vo.astype(dtype)) + bias
            return x + out * update_mask[..., None].astype(dtype)
        q = nn.DenseGeneral((self.num_heads, self.head_dim), name="q", **kw)(h)
        k = nn.DenseGeneral((self.num_heads, self.head_dim), name="k", **kw)(cond.astype(dtype))
        v = nn.DenseGeneral((self.num_heads, self.head_dim), name="v", **kw)(cond.astype(dtype))
        logits = jnp.einsum("BTNH,BSNH->BNTS", q, k, preferred_element_type=jnp.float32) * self.head_dim**-0.5
        probs = jax.nn.softmax(logits, axis=-1).astype(dtype)
        enc = jnp.einsum("BNTS,BSNH->BTNH", probs, v)
        out = out_proj(enc)
        return x + out * update_mask[..., None].astype(dtype)


class Block(nn.Module):
    """One transformer layer for all experts; scanned: (carry = xs, kv_cache slice) -> (xs, (k, v))."""

    configs: Sequence[GemmaConfig]
    param_dtype: str = "float32"
    amc_xattn: bool = False
    amc_xattn_heads: int = 2
    amc_xattn_head_dim: int = 256
    # inference fast-path switches (nn.fast_infer.FastOptions); the defaults are the reference computation
    fused_qkv: bool = False
    fused_mlp: bool = False
    attn_impl: str = "einsum"
    split_kv: bool = False

    @nn.compact
    def __call__(self, xs, kv_cache, positions, mask, adarms_cond, xattn_cond, xattn_update_mask):
        normed, gates = [], []
        for i, x in enumerate(xs):
            if x is None:
                normed.append(None)
                gates.append(None)
                continue
            y, g = RMSNorm(self.param_dtype, name=_name("pre_attention_norm", i))(x, adarms_cond[i])
            normed.append(y)
            gates.append(g)
        attn = Attention(self.configs, self.param_dtype, self.fused_qkv, self.attn_impl, self.split_kv, name="attn")
        attn_out, kv = attn(normed, positions, mask, kv_cache)
        xs = [None if x is None else _gated_residual(x, y, g) for x, y, g in zip(xs, attn_out, gates)]

        # AMC cross-attention: after expert 1's self-attention residual, before its FFN (module docstring).
        if self.amc_xattn and len(xs) > 1 and xs[1] is not None and xattn_cond is not None:
            upd = xattn_update_mask
            if upd is None:
                upd = jnp.ones(xs[1].shape[:2], xs[1].dtype)
            xattn = LatentCrossAttention(
                self.configs[1].width, self.amc_xattn_heads, self.amc_xattn_head_dim, self.param_dtype, name="amc_xattn"
            )
            xs[1] = xattn(xs[1], xattn_cond, upd)

        out = []
        for i, (x, cfg) in enumerate(zip(xs, self.configs)):
            if x is None:
                out.append(None)
                continue
            y, g = RMSNorm(self.param_dtype, name=_name("pre_ffw_norm", i))(x, adarms_cond[i])
            fused = self.fused_mlp and i > 0  # the action expert only (prepare_params)
            y = FeedForward(cfg.width, cfg.mlp_dim, self.param_dtype, fused, name=_name("mlp", i))(y)
            out.append(_gated_residual(x, y, g))
        return out, kv


class Embedder(nn.Module):
    vocab_size: int
    width: int
    param_dtype: str = "float32"

    def setup(self):
        self.input_embedding = self.param(
            "input_embedding",
            nn.initializers.variance_scaling(1.0, "fan_in", "normal", in_axis=1, out_axis=0),
            (self.vocab_size, self.width),
            self.param_dtype,
        )

    def encode(self, tokens, dtype):
        x = jnp.take(self.input_embedding, tokens, axis=0).astype(jnp.float32)
        return (x * jnp.sqrt(jnp.float32(self.width))).astype(dtype)


class Gemma(nn.Module):
    """The expert mixture. `__call__(embedded, positions, mask, adarms_cond, kv_cache)` -> (outs, kv_cache).

    embedded: list over experts of (B, S_i, D_i) or None; positions (B, sum S_i); mask (B, sum S_i, S_cache +
    sum S_i); adarms_cond: list of (B, S_i, D_i) / (B, D_i) / None; kv_cache: (K, V) each (L, B, S_cache, K, Hd).
    Outputs are after each expert's final norm; the returned kv_cache holds [cache | present] keys and values.
    """

    configs: Sequence[GemmaConfig]
    vocab_size: int
    dtype: str = "bfloat16"
    param_dtype: str = "float32"
    remat: str = "nothing_saveable"
    unroll: bool = False
    amc_xattn: bool = False
    amc_xattn_heads: int = 2
    amc_xattn_head_dim: int = 256

    def setup(self):
        self.embedder = Embedder(self.vocab_size, self.configs[0].width, self.param_dtype)
        block = Block
        policy = remat_policy(self.remat)
        if policy is not None:
            block = nn.remat(block, policy=policy, prevent_cse=False)
        depth = self.configs[0].depth
        self.layers = nn.scan(
            block,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            # carry xs; scanned kv_cache; everything else broadcast to every layer
            in_axes=(0, nn.broadcast, nn.broadcast, nn.broadcast, nn.broadcast, nn.broadcast),
            length=depth,
            unroll=depth if self.unroll else 1,
        )(
            self.configs,
            self.param_dtype,
            self.amc_xattn,
            self.amc_xattn_heads,
            self.amc_xattn_head_dim,
        )
        self.final_norms = [RMSNorm(self.param_dtype, name=_name("final_norm", i)) for i in range(len(self.configs))]

    def embed(self, tokens):
        """Token embedding of expert 0, scaled by sqrt(width) (image tokens are not scaled)."""
        return self.embedder.encode(tokens, self.dtype)

    def __call__(
        self,
        embedded,
        positions,
        mask,
        adarms_cond=None,
        kv_cache=None,
        *,
        xattn_cond=None,
        xattn_update_mask=None,
    ):
        if len(embedded) != len(self.configs):
            raise ValueError(f"Gemma: {len(embedded)} inputs for {len(self.configs)} experts")
        if all(e is None for e in embedded):
            raise ValueError("Gemma: every expert input is None")
        if adarms_cond is None:
            adarms_cond = [None] * len(self.configs)
        xs = [None if e is None else e.astype(self.dtype) for e in embedded]
        for x, cfg in zip(xs, self.configs):
            if x is not None and x.shape[-1] != cfg.width:
                raise ValueError(f"Gemma: input width {x.shape[-1]} for an expert of width {cfg.width}")
        if xattn_cond is not None and not self.amc_xattn:
            raise ValueError("Gemma: xattn_cond given, but the model was built with amc_xattn=False")
        if xattn_cond is not None and xattn_update_mask is not None and xs[1] is not None:
            if xattn_update_mask.shape != xs[1].shape[:2]:
                raise ValueError(
                    f"xattn_update_mask {xattn_update_mask.shape} does not match expert-1 tokens {xs[1].shape[:2]}"
                )
        mask = jnp.asarray(mask, bool)
        xs, kv = self.layers(xs, kv_cache, positions, mask, adarms_cond, xattn_cond, xattn_update_mask)
        outs = [None if x is None else norm(x, c)[0] for x, norm, c in zip(xs, self.final_norms, adarms_cond)]
        return outs, kv

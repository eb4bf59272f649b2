"""The deployed AMC inference graph in PyTorch: SigLIP, the Gemma prefix with its KV cache, the action expert with
per-token AdaRMS and the per-block AMC cross-attention residual, the AMC heads, the force adapter, and the Euler
sampler with RTC suffix regeneration. Port of amc_jax.nn.{siglip,gemma,pi05,amc,force,policy}; no JAX import.

Paper: eq. (spherical-update) for z_M, eq. (latent-conditioning) for the cross-attention residual, eq. (force) for
z_exec = S(z_M, z_F; pi/4). Flow time as openpi: t = 1 noise, t = 0 data, Euler x <- x - dt v.

Axis legend: B batch, S prefix tokens, T query / suffix tokens, H action horizon, A action dim, D width (D0 LLM,
D1 action expert), F MLP hidden, N heads, K kv heads, G = N / K, Hd head dim, L layers, Z latent width, P patches,
W 120 Hz samples, C force channels, 2 arms [right, left].
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from amc_torch.ops import apply_rope
from amc_torch.ops import euler_integrate
from amc_torch.ops import phase_embedding
from amc_torch.ops import posemb_sincos
from amc_torch.ops import rtc_clamp_mask
from amc_torch.ops import safe_normalize
from amc_torch.ops import spherical_update
from amc_torch.ops import tangent_basis

MASK_FILL = -2.3819763e38  # openpi / amc_jax.nn.gemma fill value
NUM_QUERIES = 4


def inference(fn):
    """No autograd, and tensors created inside (masks, positions, aranges) land on the parameters' device."""

    @functools.wraps(fn)
    def wrapper(self, *args, **kwargs):
        with torch.no_grad(), torch.device(next(self.parameters()).device):
            return fn(self, *args, **kwargs)

    return wrapper


def gelu(x):
    return F.gelu(x, approximate="tanh")  # flax nn.gelu default


def layer_norm(x, ln: nn.LayerNorm):
    """flax LayerNorm (eps 1e-6, variance E[x^2] - E[x]^2 as flax's fast variance), in float32."""
    x = x.to(torch.float32)
    mean = x.mean(-1, keepdim=True)
    var = torch.clamp((x * x).mean(-1, keepdim=True) - mean * mean, min=0.0)
    return (x - mean) * torch.rsqrt(var + ln.eps) * ln.weight + ln.bias


def attention(mod: nn.Module, xq, xkv, mask=None, *, fill=-1e30, scale_query=False):
    """flax-style multi-head attention through `mod`'s q, k, v (N*Hd, D_in) and o (D_out, N*Hd) Linear layers.

    scale_query: divide q by sqrt(Hd) before the dot product (flax MultiHeadDotProductAttention) instead of the
    logits after it (amc_jax.nn.force / gemma cross-attention); same math, different float32 rounding.
    """
    n, hd = mod.heads, mod.head_dim
    q = mod.q(xq).unflatten(-1, (n, hd))
    k = mod.k(xkv).unflatten(-1, (n, hd))
    v = mod.v(xkv).unflatten(-1, (n, hd))
    if scale_query:
        logits = torch.einsum("...tnh,...snh->...nts", q / math.sqrt(hd), k)
    else:
        logits = torch.einsum("...tnh,...snh->...nts", q, k) / math.sqrt(hd)
    if mask is not None:
        logits = logits.masked_fill(~mask[..., None, :, :], fill)
    probs = torch.softmax(logits, dim=-1)
    return mod.o(torch.einsum("...nts,...snh->...tnh", probs, v).flatten(-2))


class MHA(nn.Module):
    """Weights of a flax-style attention with biases: q, k, v (N*Hd, D_in), o (D_out, N*Hd)."""

    def __init__(self, q_in: int, kv_in: int, heads: int, head_dim: int, out: int):
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        self.q = nn.Linear(q_in, heads * head_dim)
        self.k = nn.Linear(kv_in, heads * head_dim)
        self.v = nn.Linear(kv_in, heads * head_dim)
        self.o = nn.Linear(heads * head_dim, out)

    def forward(self, xq, xkv, mask=None, scale_query=False):
        return attention(self, xq, xkv, mask, scale_query=scale_query)


# ----------------------------------------------------------------------------------------------------- SigLIP


class ViTBlock(nn.Module):
    def __init__(self, width, mlp_dim, heads):
        super().__init__()
        self.ln1 = nn.LayerNorm(width, eps=1e-6)
        self.attn = MHA(width, width, heads, width // heads, width)
        self.ln2 = nn.LayerNorm(width, eps=1e-6)
        self.mlp = nn.Module()
        self.mlp.fc1 = nn.Linear(width, mlp_dim)
        self.mlp.fc2 = nn.Linear(mlp_dim, width)

    def forward(self, x):
        y = layer_norm(x, self.ln1)
        x = x + self.attn(y, y, scale_query=True)
        y = layer_norm(x, self.ln2)
        return x + self.mlp.fc2(gelu(self.mlp.fc1(y)))


class SigLIP(nn.Module):
    """(B, h, w, 3) in [-1, 1] -> (B, P, D0) image tokens (pool none, with PaliGemma's projector `head`)."""

    def __init__(self, c: dict, out_dim: int):
        super().__init__()
        self.c = c
        w, p = c["width"], c["patch_size"]
        self.patch_embed = nn.Conv2d(3, w, p, stride=p)
        self.pos_embed = nn.Parameter(torch.empty((c["image_size"] // p) ** 2, w))
        self.layers = nn.ModuleList([ViTBlock(w, c["mlp_dim"], c["num_heads"]) for _ in range(c["depth"])])
        self.norm = nn.LayerNorm(w, eps=1e-6)
        self.head = nn.Linear(w, out_dim)

    def forward(self, image):
        s = self.c["image_size"]
        if tuple(image.shape[1:]) != (s, s, 3):
            raise ValueError(f"SigLIP expects images (B, {s}, {s}, 3), got {tuple(image.shape)}")
        x = self.patch_embed(image.to(torch.float32).permute(0, 3, 1, 2))  # (B, D, gh, gw)
        x = x.permute(0, 2, 3, 1).flatten(1, 2) + self.pos_embed
        for blk in self.layers:
            x = blk(x)
        return self.head(layer_norm(x, self.norm))


# ----------------------------------------------------------------------------------------------------- Gemma


class RMSNorm(nn.Module):
    """(1 + scale) RMSNorm, eps 1e-6; with `adaptive`, scale/shift/gate come per token from mod(cond) (AdaRMS)."""

    def __init__(self, width, adaptive: bool):
        super().__init__()
        self.adaptive = adaptive
        if adaptive:
            self.mod = nn.Linear(width, 3 * width)
        else:
            self.scale = nn.Parameter(torch.empty(width))

    def forward(self, x, cond=None):
        x = x.to(torch.float32)
        normed = x * torch.rsqrt(torch.mean(x * x, dim=-1, keepdim=True) + 1e-6)
        if not self.adaptive:
            return normed * (1 + self.scale), None
        scale, shift, gate = torch.chunk(self.mod(cond), 3, dim=-1)
        return normed * (1 + scale) + shift, gate


class GemmaAttnWeights(nn.Module):
    def __init__(self, width, heads, kv_heads, head_dim):
        super().__init__()
        self.q = nn.Linear(width, heads * head_dim, bias=False)
        self.k = nn.Linear(width, kv_heads * head_dim, bias=False)
        self.v = nn.Linear(width, kv_heads * head_dim, bias=False)
        self.o = nn.Linear(heads * head_dim, width, bias=False)


class GeGLU(nn.Module):
    def __init__(self, width, hidden):
        super().__init__()
        self.gate = nn.Linear(width, hidden, bias=False)
        self.up = nn.Linear(width, hidden, bias=False)
        self.down = nn.Linear(hidden, width, bias=False)

    def forward(self, x):
        return self.down(gelu(self.gate(x)) * self.up(x))


class LatentXAttn(MHA):
    """AMC residual cross-attention to the two arm tokens (eq. latent-conditioning): x + upd * W_o attn(LN x, z)."""

    def __init__(self, width, latent, heads, head_dim):
        super().__init__(width, latent, heads, head_dim, width)
        self.ln = nn.LayerNorm(width, eps=1e-6)

    def forward(self, x, cond, upd):
        return x + attention(self, layer_norm(x, self.ln), cond) * upd[..., None]


class GemmaLayer(nn.Module):
    def __init__(self, g: dict, adaptive: bool, xattn: dict | None = None):
        super().__init__()
        self.g = g
        self.ln_attn = RMSNorm(g["width"], adaptive)
        self.attn = GemmaAttnWeights(g["width"], g["num_heads"], g["num_kv_heads"], g["head_dim"])
        self.ln_ffw = RMSNorm(g["width"], adaptive)
        self.mlp = GeGLU(g["width"], g["mlp_dim"])
        self.xattn = (
            None if xattn is None else LatentXAttn(g["width"], xattn["latent"], xattn["heads"], xattn["head_dim"])
        )

    def attend(self, x, positions, mask, cache=None):
        """Self-attention over [cache | x] -> (attn output (B, T, D), (k, v) of [cache | x], each (B, S, K, Hd))."""
        g = self.g
        n, kh, hd = g["num_heads"], g["num_kv_heads"], g["head_dim"]
        b, t, _ = x.shape
        q = apply_rope(self.attn.q(x).unflatten(-1, (n, hd)), positions) * hd**-0.5
        k = apply_rope(self.attn.k(x).unflatten(-1, (kh, hd)), positions)
        v = self.attn.v(x).unflatten(-1, (kh, hd))
        if cache is not None:
            k = torch.cat([cache[0], k], dim=1)
            v = torch.cat([cache[1], v], dim=1)
        logits = torch.einsum("btkgh,bskh->bkgts", q.reshape(b, t, kh, n // kh, hd), k)
        logits = logits.masked_fill(~mask[:, None, None], MASK_FILL)
        probs = torch.softmax(logits, dim=-1)
        enc = torch.einsum("bkgts,bskh->btkgh", probs, v).reshape(b, t, n * hd)
        return self.attn.o(enc), (k, v)

    def forward(self, x, positions, mask, cond=None, cache=None, xcond=None, upd=None):
        y, gate = self.ln_attn(x, cond)
        y, kv = self.attend(y, positions, mask, cache)
        x = x + (y if gate is None else y * gate)
        if self.xattn is not None and xcond is not None:
            x = self.xattn(x, xcond, upd if upd is not None else torch.ones(x.shape[:2]))
        y, gate = self.ln_ffw(x, cond)
        y = self.mlp(y)
        return x + (y if gate is None else y * gate), kv


class GemmaExpert(nn.Module):
    def __init__(self, g: dict, adaptive: bool, vocab: int | None = None, xattn: dict | None = None):
        super().__init__()
        if vocab is not None:
            self.embed = nn.Embedding(vocab, g["width"])
        self.layers = nn.ModuleList([GemmaLayer(g, adaptive, xattn) for _ in range(g["depth"])])
        self.final_norm = RMSNorm(g["width"], adaptive)


# ----------------------------------------------------------------------------------------------------- AMC route


class ArmDense(nn.Module):
    """Per-arm dense: weight (2, in, out), bias (2, out) kept in the JAX layout; x (..., 2, in)."""

    def __init__(self, d_in, d_out):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(2, d_in, d_out))
        self.bias = nn.Parameter(torch.empty(2, d_out))

    def forward(self, x):
        return torch.einsum("...ai,aio->...ao", x, self.weight) + self.bias


class AMCHeads(nn.Module):
    def __init__(self, a: dict, llm_width: int):
        super().__init__()
        self.a = a
        z, k = a["latent_dim"], a["detail_dim"]
        self.codebook = nn.Parameter(torch.empty(2, a["num_atoms"], z))
        self.queries = nn.Parameter(torch.empty(NUM_QUERIES, llm_width))
        self.dir_fc1 = ArmDense(llm_width, a["direction_hidden"])
        self.dir_fc2 = ArmDense(a["direction_hidden"], z)
        self.detail = ArmDense(llm_width, k)
        self.tangent_seeds = nn.Parameter(torch.empty(2, k, z))
        self.arm_mlp_fc1 = nn.Linear(z, a["arm_mlp_hidden"])
        self.arm_mlp_fc2 = nn.Linear(a["arm_mlp_hidden"], z)
        self.arm_embed = nn.Parameter(torch.empty(2, z))
        self.arm_ln = nn.LayerNorm(z, eps=1e-6)

    @inference
    def coordinates(self, qh, d_override=None) -> dict:
        b, _, dw = qh.shape
        h = qh.to(torch.float32).reshape(b, 2, 2, dw)
        d = safe_normalize(self.dir_fc2(self.dir_fc1(h[:, :, 0])))
        if d_override is not None:
            d = safe_normalize(d_override.to(torch.float32))
        c = torch.tanh(self.detail(h[:, :, 1]))
        basis = tangent_basis(d, self.tangent_seeds[None])
        r = self.a["detail_scale"] * torch.einsum("bak,bakz->baz", c, basis)
        return {"d": d, "c": c, "basis": basis, "r": r, "z_M": spherical_update(d, r, self.a["theta_max"])}

    @inference
    def arm_tokens(self, z):
        x = self.arm_mlp_fc2(gelu(self.arm_mlp_fc1(z.to(torch.float32)))) + self.arm_embed[None]
        return layer_norm(x, self.arm_ln)


def query_attention_mask(prefix_mask, mode: str = "causal"):
    """[prefix; Q1..Q4] mask: prefix bidirectional over valid tokens; queries read the prefix and their own arm."""
    b, s = prefix_mask.shape
    pp = prefix_mask[:, None, :] & prefix_mask[:, :, None]
    pq = torch.zeros(b, s, NUM_QUERIES, dtype=torch.bool)
    qp = prefix_mask[:, None, :].expand(b, NUM_QUERIES, s)
    idx = torch.arange(NUM_QUERIES)
    same = (idx // 2)[:, None] == (idx // 2)[None, :]
    if mode == "causal":
        same = same & (idx[None, :] <= idx[:, None])
    qq = same.expand(b, NUM_QUERIES, NUM_QUERIES)
    return torch.cat([torch.cat([pp, pq], -1), torch.cat([qp, qq], -1)], dim=1)


# ----------------------------------------------------------------------------------------------------- force route


class ForceBlock(nn.Module):
    def __init__(self, width, heads, mlp_dim):
        super().__init__()
        self.ln_attn = nn.LayerNorm(width, eps=1e-6)
        self.attn = MHA(width, width, heads, width // heads, width)
        self.ln_mlp = nn.LayerNorm(width, eps=1e-6)
        self.mlp_in = nn.Linear(width, mlp_dim)
        self.mlp_out = nn.Linear(mlp_dim, width)

    def forward(self, x, mask):
        h = layer_norm(x, self.ln_attn)
        x = x + self.attn(h, h, mask)
        return x + self.mlp_out(gelu(self.mlp_in(layer_norm(x, self.ln_mlp))))


class ForceEncoder(nn.Module):
    def __init__(self, f: dict):
        super().__init__()
        self.f = f
        w = f["width"]
        self.tokenize = nn.Linear(f["group"] * f["channels"], w)
        self.lag_embed = nn.Parameter(torch.empty(f["slow_samples"] // f["group"], w))
        self.blocks = nn.ModuleList([ForceBlock(w, f["num_heads"], f["mlp_dim"]) for _ in range(f["depth"])])
        self.ln_final = nn.LayerNorm(w, eps=1e-6)
        self.arm_proj = nn.Parameter(torch.empty(2, w, f["latent_dim"]))
        self.arm_proj_bias = nn.Parameter(torch.empty(2, f["latent_dim"]))

    def forward(self, samples, valid=None):
        f = self.f
        b, _, w, c = samples.shape
        if samples.ndim != 4 or samples.shape[1] != 2 or c != f["channels"] or w % f["group"]:
            raise ValueError(f"force samples must be (B, 2, W, {f['channels']}), W % {f['group']} == 0")
        t = w // f["group"]
        if valid is None:
            valid = torch.ones(samples.shape[:3], dtype=torch.bool)
        tok_valid = valid.reshape(b, 2, t, f["group"]).all(-1)
        x = samples.to(torch.float32).reshape(b, 2, t, f["group"] * c)
        x = torch.where(tok_valid[..., None], x, torch.zeros_like(x))
        x = self.tokenize(x) + self.lag_embed.flip(0)[self.lag_embed.shape[0] - t :]
        mask = tok_valid[..., None, :] | torch.eye(t, dtype=torch.bool)
        if f["attention"] == "causal":
            mask = mask & torch.tril(torch.ones(t, t, dtype=torch.bool))
        for blk in self.blocks:
            x = blk(x, mask)
        x = layer_norm(x, self.ln_final)
        x = torch.einsum("bawd,adz->bawz", x, self.arm_proj) + self.arm_proj_bias[None, :, None]
        return x, tok_valid


class ForceAdapter(nn.Module):
    def __init__(self, f: dict):
        super().__init__()
        self.f = f
        z = f["latent_dim"]
        self.w_q = nn.Linear(z, z)
        self.ln_q = nn.LayerNorm(z, eps=1e-6)
        self.cross_attn = MHA(z, z, f["adapter_heads"], z // f["adapter_heads"], z)
        self.w_h = nn.Linear(z, f["adapter_hidden"])
        self.w_o = nn.Linear(f["adapter_hidden"], z)

    def forward(self, z_m, memory, memory_valid, rtc_offset):
        f = self.f
        phi = phase_embedding(rtc_offset, f["latent_dim"], f["max_offset"])
        q = layer_norm(self.w_q(z_m.to(torch.float32)) + phi[:, None, :], self.ln_q)[:, :, None, :]
        h = self.cross_attn(q, memory, memory_valid[:, :, None, :])[:, :, 0]
        return self.w_o(F.silu(self.w_h(h)))


class ForceRoute(nn.Module):
    def __init__(self, f: dict):
        super().__init__()
        self.f = f
        self.encoder = ForceEncoder(f)
        self.adapter = ForceAdapter(f)

    @inference
    def correct(self, z_m, wrench_slow, wrench_fast, fast_valid, rtc_offset):
        """(z_F, z_exec), eq. (force): z_exec = S(z_M, z_F; theta_max) from the nominal z_M."""
        f = self.f
        for name, x, w in (
            ("wrench_slow", wrench_slow, f["slow_samples"]),
            ("wrench_fast", wrench_fast, f["fast_samples"]),
        ):
            if x.ndim != 4 or tuple(x.shape[1:]) != (2, w, f["channels"]):
                raise ValueError(f"{name} must be (B, 2, {w}, {f['channels']}) [right, left], got {tuple(x.shape)}")
        b = z_m.shape[0]
        rtc_offset = torch.as_tensor(rtc_offset, dtype=torch.int32).expand(b)
        slow, slow_ok = self.encoder(wrench_slow)
        fast, fast_ok = self.encoder(wrench_fast, fast_valid.to(torch.bool))
        z_f = self.adapter(z_m, torch.cat([slow, fast], 2), torch.cat([slow_ok, fast_ok], 2), rtc_offset)
        z_f = torch.where(torch.isfinite(z_f).all(-1, keepdim=True), z_f, torch.zeros_like(z_f))
        return z_f, spherical_update(z_m.to(torch.float32), z_f, f["theta_max"])


# ----------------------------------------------------------------------------------------------------- policy


@dataclass
class Prefix:
    kv_cache: list  # per layer (k, v), each (B, S, K, Hd)
    prefix_mask: torch.Tensor  # (B, S)
    query_hidden: torch.Tensor | None  # (B, 4, D0)


class AMCPolicy(nn.Module):
    """Inference graph of amc_jax.nn.policy.AMCPolicy, built from the exported config.json dict."""

    def __init__(self, config: dict):
        super().__init__()
        self.config = config
        m, a, f = config["model"], config.get("amc"), config.get("force")
        self.m = m
        xattn = None
        if m["amc_xattn"]:
            xattn = {"latent": m["amc_latent_dim"], "heads": m["amc_xattn_heads"], "head_dim": m["amc_xattn_head_dim"]}
        self.vision = SigLIP(m["siglip"], m["llm"]["width"])
        self.llm = GemmaExpert(m["llm"], adaptive=False, vocab=m["vocab_size"])
        self.expert = GemmaExpert(m["expert"], adaptive=True, xattn=xattn)
        d1 = m["expert"]["width"]
        self.action_in_proj = nn.Linear(m["action_dim"], d1)
        self.action_out_proj = nn.Linear(d1, m["action_dim"])
        self.time_mlp_in = nn.Linear(d1, d1)
        self.time_mlp_out = nn.Linear(d1, d1)
        self.amc = AMCHeads(a, m["llm"]["width"]) if a is not None else None
        self.force = ForceRoute(f) if f is not None else None

    # -------------------------------------------------------------- prefix
    def embed_prefix(self, images: dict, image_masks: dict, tokens, token_mask):
        m = self.m
        names = m["camera_names"]
        missing = [k for k in names if k not in images or k not in image_masks]
        if missing:
            raise KeyError(f"embed_prefix: observation lacks cameras {missing}; has {sorted(images)}")
        b = tokens.shape[0]
        img = self.vision(torch.cat([images[k] for k in names], dim=0))
        p = img.shape[1]
        img = img.reshape(len(names), b, p, -1).permute(1, 0, 2, 3).reshape(b, len(names) * p, -1)
        img_mask = torch.stack([image_masks[k].to(torch.bool) for k in names], dim=1).repeat_interleave(p, dim=1)
        width = m["llm"]["width"]
        txt = self.llm.embed.weight[tokens.long()].to(torch.float32) * torch.sqrt(
            torch.tensor(width, dtype=torch.float32)
        )
        return torch.cat([img, txt], dim=1), torch.cat([img_mask, token_mask.to(torch.bool)], dim=1)

    def _llm_pass(self, x, positions, mask):
        kvs = []
        for layer in self.llm.layers:
            x, kv = layer(x, positions, mask)
            kvs.append(kv)
        return self.llm.final_norm(x)[0], kvs

    @inference
    def encode(self, images, image_masks, tokens, token_mask) -> Prefix:
        """ONE expert-0 pass over [prefix; Q1..Q4] (queries when the AMC route exists); KV cache of the prefix."""
        x, p_mask = self.embed_prefix(images, image_masks, tokens, token_mask)
        b, s = p_mask.shape
        if self.amc is None:
            mask = p_mask[:, None, :] & p_mask[:, :, None]
            positions = torch.cumsum(p_mask.to(torch.int32), 1) - 1
            _, kvs = self._llm_pass(x, positions, mask)
            return Prefix(kvs, p_mask, None)
        x = torch.cat([x, self.amc.queries[None].expand(b, -1, -1).to(torch.float32)], dim=1)
        mask = query_attention_mask(p_mask, self.config["amc"]["query_mask"])
        im = torch.cat([p_mask, torch.ones(b, NUM_QUERIES, dtype=torch.bool)], dim=1)
        positions = torch.cumsum(im.to(torch.int32), 1) - 1
        hidden, kvs = self._llm_pass(x, positions, mask)
        return Prefix([(k[:, :s], v[:, :s]) for k, v in kvs], p_mask, hidden[:, s:])

    # -------------------------------------------------------------- action expert
    def embed_suffix(self, x_t, time):
        b, h, _ = x_t.shape
        if time.ndim == 1:
            time = time[:, None].expand(b, h)
        emb = posemb_sincos(time, self.m["expert"]["width"])
        cond = F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(emb))))
        return self.action_in_proj(x_t.to(torch.float32)), cond

    @inference
    def velocity(self, prefix: Prefix, x_t, time, z=None, update_mask=None, return_hidden=False):
        """v_t (B, H, A) over the cached prefix; z = [z^R, z^L] feeds the per-block cross-attention residual."""
        x, cond = self.embed_suffix(x_t, time)
        b, h = x.shape[:2]
        pm = prefix.prefix_mask
        mask = torch.cat([pm[:, None, :].expand(b, h, pm.shape[1]), torch.ones(b, h, h, dtype=torch.bool)], dim=-1)
        positions = pm.sum(1, dtype=torch.int32)[:, None] + torch.arange(h, dtype=torch.int32)[None]
        xcond = None if z is None else self.amc.arm_tokens(z)
        upd = None if update_mask is None else update_mask.to(torch.float32)
        for layer, cache in zip(self.expert.layers, prefix.kv_cache):
            x, _ = layer(x, positions, mask, cond, cache, xcond, upd)
        out, _ = self.expert.final_norm(x, cond)
        v = self.action_out_proj(out[:, -self.m["action_horizon"] :])
        return (v, out) if return_hidden else v

    # -------------------------------------------------------------- sampling
    @inference
    def denoise(self, prefix: Prefix, z, noise, *, num_steps: int = 10, rtc_prefix=None, rtc_offset=None):
        """The Euler / RTC loop on a cached prefix (AMCPolicy.denoise): RTC serving encodes once per horizon and
        calls this per offset i with z = z_exec(i); the first i actions are clamped to rtc_prefix, carry t = 0 and
        cross-attention update mask 0. z None: the plain pi0.5 action expert."""
        b, h, a = noise.shape
        if (b, h, a) != (prefix.prefix_mask.shape[0], self.m["action_horizon"], self.m["action_dim"]):
            raise ValueError(f"noise {tuple(noise.shape)} does not match (B, H, A) of the prefix and model")
        if rtc_prefix is not None and rtc_offset is None:
            raise ValueError("denoise: rtc_prefix needs rtc_offset")
        if rtc_prefix is None:
            rtc_offset = None  # an offset alone (the force route's phase) holds nothing
        hold = torch.zeros(b, h, dtype=torch.bool) if rtc_prefix is None else rtc_clamp_mask(rtc_offset, b, h)
        upd = None if z is None else 1.0 - hold.to(torch.float32)
        return euler_integrate(lambda x, t: self.velocity(prefix, x, t, z, upd), noise, num_steps,
                               rtc_prefix=rtc_prefix, rtc_offset=rtc_offset)  # fmt: skip

    @inference
    def sample_actions(
        self,
        images,
        image_masks,
        tokens,
        token_mask,
        noise,
        *,
        num_steps: int = 10,
        z_override=None,
        force: dict | None = None,
        rtc_prefix=None,
        rtc_offset=None,
        return_intermediates: bool = False,
    ):
        """Euler from t = 1 to 0 (AMCPolicy.sample_actions): z = z_override or z_M; with `force` (dict of
        wrench_slow, wrench_fast, fast_valid) z = z_exec at rtc_offset; with rtc_prefix the first i actions are
        clamped, carry t = 0 and update mask 0, so only the suffix is regenerated."""
        m = self.m
        b = tokens.shape[0]
        h, a = m["action_horizon"], m["action_dim"]
        if rtc_prefix is not None and rtc_offset is None:
            raise ValueError("sample_actions: rtc_prefix needs rtc_offset")
        if tuple(noise.shape) != (b, h, a):
            raise ValueError(f"noise must be {(b, h, a)}, got {tuple(noise.shape)}")
        prefix = self.encode(images, image_masks, tokens, token_mask)
        inter = {"prefix": prefix}
        z = None
        if self.amc is not None:
            coords = self.amc.coordinates(prefix.query_hidden)
            inter["coords"] = coords
            z = z_override.to(torch.float32) if z_override is not None else coords["z_M"]
        offset = None if rtc_offset is None else torch.as_tensor(rtc_offset, dtype=torch.int32).expand(b)
        if force is not None:
            f_off = torch.zeros(b, dtype=torch.int32) if offset is None else offset
            z_f, z = self.force.correct(z, force["wrench_slow"], force["wrench_fast"], force["fast_valid"], f_off)
            inter["z_F"], inter["z_exec"] = z_f, z
        x = self.denoise(prefix, z, noise, num_steps=num_steps, rtc_prefix=rtc_prefix, rtc_offset=offset)
        inter["z"] = z
        return (x, inter) if return_intermediates else x

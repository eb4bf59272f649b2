"""Float64 numpy references for the backbone, written from openpi.md's description (not from our modules).

Axis legend: B batch, T/S tokens, D width, N heads, K kv heads, H head dim, F MLP hidden, L layers, Z latent.
"""

from __future__ import annotations

import math

import numpy as np


def f64(x):
    return np.asarray(x, np.float64)


def gelu_tanh(x):
    return 0.5 * x * (1 + np.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x**3)))


def softmax(x, axis=-1):
    x = x - x.max(axis=axis, keepdims=True)
    e = np.exp(x)
    return e / e.sum(axis=axis, keepdims=True)


def swish(x):
    return x / (1 + np.exp(-x))


def layer_norm(x, scale, bias, eps=1e-6):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * scale + bias


def rope(x, pos, wavelength=10_000.0):
    """x (B, S, N, H); rotate pair (x[k], x[k + H/2]) by angle pos / wavelength^(2k/H)."""
    h = x.shape[-1]
    out = np.empty_like(x)
    for k in range(h // 2):
        ang = pos[:, :, None] / wavelength ** (2 * k / h)
        c, s = np.cos(ang), np.sin(ang)
        a, b = x[..., k], x[..., k + h // 2]
        out[..., k] = a * c - b * s
        out[..., k + h // 2] = b * c + a * s
    return out


def sincos(t, dim, min_period=4e-3, max_period=4.0):
    t = f64(t)
    k = np.arange(dim // 2) / (dim // 2 - 1)
    period = min_period * (max_period / min_period) ** k
    ang = t[..., None] * 2 * np.pi / period
    return np.concatenate([np.sin(ang), np.cos(ang)], -1)


def rms(x, scale=None, dense=None, cond=None):
    n = x / np.sqrt((x**2).mean(-1, keepdims=True) + 1e-6)
    if cond is None:
        return n * (1 + scale), None
    mod = cond @ dense["kernel"] + dense["bias"]
    d = x.shape[-1]
    sc, sh, g = mod[..., :d], mod[..., d : 2 * d], mod[..., 2 * d :]
    return n * (1 + sc) + sh, g


def gemma_forward(p, xs, positions, mask, conds, kv_cache=None, xattn_cond=None, update_mask=None):
    """The expert mixture over flat '/'-keyed params of PaliGemma/llm (layer axis 0). Returns (outs, (K, V))."""
    p = {k: f64(v) for k, v in p.items()}
    xs = [None if x is None else f64(x) for x in xs]
    conds = [None if c is None else f64(c) for c in conds]
    n_layers = p["layers/attn/q_einsum/w"].shape[0]
    ks_all, vs_all = [], []

    def sfx(name, i):
        return name if i == 0 else f"{name}_{i}"

    def norm(name, i, layer, x):
        key = sfx(name, i)
        if conds[i] is None:
            s = p[f"{key}/scale"] if layer is None else p[f"layers/{key}/scale"][layer]
            return rms(x, scale=s)
        pre = f"{key}/Dense_0" if layer is None else f"layers/{key}/Dense_0"
        d = {"kernel": p[f"{pre}/kernel"], "bias": p[f"{pre}/bias"]}
        if layer is not None:
            d = {k: v[layer] for k, v in d.items()}
        return rms(x, dense=d, cond=conds[i])

    for layer in range(n_layers):
        qs, ks, vs, gates, present = [], [], [], [], []
        for i, x in enumerate(xs):
            if x is None:
                gates.append(None)
                continue
            y, g = norm("pre_attention_norm", i, layer, x)
            gates.append(g)
            wq = p[f"layers/attn/{sfx('q_einsum', i)}/w"][layer]  # N D H
            wkv = p[f"layers/attn/{sfx('kv_einsum', i)}/w"][layer]  # 2 K D H
            qs.append(np.einsum("btd,ndh->btnh", y, wq))
            ks.append(np.einsum("bsd,kdh->bskh", y, wkv[0]))
            vs.append(np.einsum("bsd,kdh->bskh", y, wkv[1]))
            present.append((i, x.shape[1]))
        q, k, v = (np.concatenate(a, 1) for a in (qs, ks, vs))
        pos = f64(positions)
        q, k = rope(q, pos), rope(k, pos)
        hd = q.shape[-1]
        q = q / math.sqrt(hd)
        if kv_cache is not None:
            k = np.concatenate([f64(kv_cache[0][layer]), k], 1)
            v = np.concatenate([f64(kv_cache[1][layer]), v], 1)
        ks_all.append(k)
        vs_all.append(v)
        n, kh = q.shape[2], k.shape[2]
        kk = np.repeat(k, n // kh, axis=2)  # query head j uses kv head j // (N/K)
        vv = np.repeat(v, n // kh, axis=2)
        logits = np.einsum("btnh,bsnh->bnts", q, kk)
        logits = np.where(np.asarray(mask)[:, None], logits, -1e300)
        enc = np.einsum("bnts,bsnh->btnh", softmax(logits), vv)
        start = 0
        new = list(xs)
        for i, length in present:
            w = p[f"layers/attn/{sfx('attn_vec_einsum', i)}/w"][layer]
            out = np.einsum("btnh,nhd->btd", enc[:, start : start + length], w)
            start += length
            g = gates[i]
            new[i] = xs[i] + (out if g is None else out * g)
        if xattn_cond is not None and new[1] is not None:
            xp = {key[len("layers/amc_xattn/") :]: val[layer] for key, val in p.items() if "amc_xattn" in key}
            h = layer_norm(new[1], xp["ln/scale"], xp["ln/bias"])
            zq = np.einsum("btd,dnh->btnh", h, xp["q/kernel"]) + xp["q/bias"]
            zk = np.einsum("bsz,znh->bsnh", f64(xattn_cond), xp["k/kernel"]) + xp["k/bias"]
            zv = np.einsum("bsz,znh->bsnh", f64(xattn_cond), xp["v/kernel"]) + xp["v/bias"]
            a = softmax(np.einsum("btnh,bsnh->bnts", zq, zk) / math.sqrt(zq.shape[-1]))
            o = np.einsum("btnh,nhd->btd", np.einsum("bnts,bsnh->btnh", a, zv), xp["out/kernel"]) + xp["out/bias"]
            um = np.ones(new[1].shape[:2]) if update_mask is None else f64(update_mask)
            new[1] = new[1] + o * um[..., None]
        for i, x in enumerate(new):
            if x is None:
                continue
            y, g = norm("pre_ffw_norm", i, layer, x)
            wg = p[f"layers/{sfx('mlp', i)}/gating_einsum"][layer]
            wl = p[f"layers/{sfx('mlp', i)}/linear"][layer]
            y = (gelu_tanh(y @ wg[0]) * (y @ wg[1])) @ wl
            new[i] = x + (y if g is None else y * g)
        xs = new
    outs = [None if x is None else norm("final_norm", i, None, x)[0] for i, x in enumerate(xs)]
    return outs, (np.stack(ks_all), np.stack(vs_all))


def siglip_forward(p, image, num_heads):
    """ViT over flat params of PaliGemma/img: image (B, h, w, 3) -> (B, P, E)."""
    p = {k: f64(v) for k, v in p.items()}
    x = f64(image)
    kern = p["embedding/kernel"]  # (ph, pw, 3, D)
    ph = kern.shape[0]
    b, hh, ww, _ = x.shape
    gh, gw = hh // ph, ww // ph
    patches = x.reshape(b, gh, ph, gw, ph, 3).transpose(0, 1, 3, 2, 4, 5).reshape(b, gh * gw, ph * ph * 3)
    x = patches @ kern.reshape(-1, kern.shape[-1]) + p["embedding/bias"] + p["pos_embedding"]
    pre = "Transformer/encoderblock/"
    for layer in range(p[pre + "LayerNorm_0/scale"].shape[0]):

        def g(name, layer=layer):
            return p[pre + name][layer]

        y = layer_norm(x, g("LayerNorm_0/scale"), g("LayerNorm_0/bias"))
        a = "MultiHeadDotProductAttention_0/"
        q = np.einsum("bsd,dnh->bsnh", y, g(a + "query/kernel")) + g(a + "query/bias")
        k = np.einsum("bsd,dnh->bsnh", y, g(a + "key/kernel")) + g(a + "key/bias")
        v = np.einsum("bsd,dnh->bsnh", y, g(a + "value/kernel")) + g(a + "value/bias")
        att = softmax(np.einsum("btnh,bsnh->bnts", q, k) / math.sqrt(q.shape[-1]))
        o = np.einsum("btnh,nhd->btd", np.einsum("bnts,bsnh->btnh", att, v), g(a + "out/kernel")) + g(a + "out/bias")
        x = x + o
        y = layer_norm(x, g("LayerNorm_1/scale"), g("LayerNorm_1/bias"))
        y = gelu_tanh(y @ g("MlpBlock_0/Dense_0/kernel") + g("MlpBlock_0/Dense_0/bias"))
        x = x + y @ g("MlpBlock_0/Dense_1/kernel") + g("MlpBlock_0/Dense_1/bias")
    x = layer_norm(x, p["Transformer/encoder_norm/scale"], p["Transformer/encoder_norm/bias"])
    del num_heads  # implied by the kernel shapes
    return x @ p["head/kernel"] + p["head/bias"]


def brute_force_attn_mask(input_mask, ar_mask):
    input_mask = np.asarray(input_mask, bool)
    b, s = input_mask.shape
    ar = np.broadcast_to(np.asarray(ar_mask, bool), (b, s))
    out = np.zeros((b, s, s), bool)
    for bi in range(b):
        block = np.cumsum(ar[bi])
        for i in range(s):
            for j in range(s):
                out[bi, i, j] = input_mask[bi, i] and input_mask[bi, j] and block[j] <= block[i]
    return out

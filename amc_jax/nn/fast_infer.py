"""Inference fast paths of PlainPolicy / AMCPolicy on the SAME parameters (issue 29); the module methods stay the
reference (`encode`, `velocity`, `denoise`), and `tests/nn/test_fast_infer.py` holds these paths to them.

What differs from the reference, each a switch of `FastOptions`:
  * layers: "scan" runs the stacked layer axis with `jax.lax.scan`, "loop" is a Python loop over the slices
    `params[...][l]` (XLA sees every layer unrolled, the parameter layout is unchanged: checkpoints load as they are).
  * kv_dtype: the prefix KV cache is stored in this dtype (bfloat16 by default; None keeps the compute dtype).
  * shared_time: the AdaRMS condition is modulated once per distinct flow time instead of once per token. Every
    suffix token shares the step's time t, except the RTC-held prefix steps, which carry t = 0; so each step
    modulates a table of two conditions [c(t), c(0)] and gathers a row per token (`nn.gemma.RMSNorm`'s tuple
    condition). The modulation is row-wise, so the values equal the per-token reference.
  * hoist_adarms (with shared_time and a static step count): the step times t_i = 1 - i / n are known before the
    loop, so every norm's modulations of every step are computed up front in one batched matmul per norm kind
    (`nn.gemma.Modulation`), and a step only gathers them: the AdaRMS weights are read once per chunk, not per step,
    and a step launches no modulation matmul.
  * the arm tokens of z (AMC cross-attention keys) are computed once per chunk, not once per Euler step; with
    hoist_xattn every layer's cross-attention is folded through them once per chunk (`nn.gemma.XattnFold`: the
    query projection times the two keys, the values times the output projection), so a step runs two small
    matmuls there instead of five projections and two attention products.
  * the suffix attention mask and positions depend on the prefix only: built once per chunk, not per step.
  * layers="loop" also unrolls the vision tower's layers (the config's scan=False: same parameters).
  * fused_qkv / fused_mlp: the action expert's Q and K/V projections as one matmul, its GeGLU gate and up as
    one, on weights laid side by side once by `prepare_params` (held by `eval.fast.FastPolicy`; a chunk given
    raw parameters lays them out once per call, outside the step loop: a layout made inside a step would be
    rebuilt every step, which on an H100 cost 12 us per layer and step).
  * unstack_layers (layers="loop"): every layer's parameters as arrays of their own, sliced once per policy by
    `prepare_params` (a slice of the stacked (L, ...) parameters taken inside the step loop is copied before
    each matmul that cannot read it in place: four weight copies per layer and step on an H100), and the KV
    cache split per layer once per call, before the loop. Costs a second copy of the layer weights in memory.
  * split_kv: a step's attention reads the prefix KV cache as two logits matmuls and one softmax instead of a
    [cache | present] concatenation (the same function; slower on an H200: more reduction kernels, off).
  * step_attention: the denoise steps' attention as the einsum reference, or `jax.nn.dot_product_attention`
    ("xla", "cudnn"); the VLM pass keeps the einsum (its padded rows see no key, which cuDNN does not define).
  * unroll_steps: the Euler loop unrolled in the program (no while loop: on a GPU every kernel of the ten steps
    sits in one command buffer instead of being launched per iteration), at the price of a longer compile.

`prefix_pass` is the VLM pass (vision + prefix + AMC queries), `denoise` the RTC-clamped Euler loop on a cached
prefix (the one integrator, `ops.flow.euler_integrate`); the eval floor's `amc_jax.eval.fast` composes them with the
force correction and the un-normalization into one compiled call per chunk and per RTC offset. ForceVLA (its fusion
token) is not covered: it keeps the reference path.

Axis legend: B batch, S prefix tokens, H action horizon, A action dim, D width, L layers, K kv heads, Hd head dim,
Z latent width.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp

from amc_jax.nn.amc import NUM_QUERIES
from amc_jax.nn.amc import query_attention_mask
from amc_jax.nn.gemma import ATTN_IMPLS
from amc_jax.nn.gemma import Block
from amc_jax.nn.gemma import Modulation
from amc_jax.nn.gemma import RMSNorm
from amc_jax.nn.gemma import XattnFold
from amc_jax.nn.masks import make_attn_mask
from amc_jax.nn.masks import suffix_attn_mask
from amc_jax.nn.pi05 import Pi05
from amc_jax.nn.policy import AMCPolicy
from amc_jax.nn.policy import PlainPolicy
from amc_jax.nn.policy import PlainPrefix
from amc_jax.nn.policy import Prefix
from amc_jax.nn.posemb import posemb_sincos
from amc_jax.ops.flow import euler_integrate
from amc_jax.ops.flow import rtc_clamp_mask

__all__ = [
    "FastOptions", "Unnorm", "check_supported", "chunk", "denoise", "fold_xattn", "prefix_pass", "prepare_params",
    "rtc_update", "run_layers", "split_cache", "suffix_geometry",
]  # fmt: skip

LayerMode = Literal["scan", "loop"]


@dataclasses.dataclass(frozen=True)
class FastOptions:
    """The fast path's switches (module docstring); `FastOptions.reference()` is the reference computation through
    the functional code."""

    layers: LayerMode = "loop"
    kv_dtype: str | None = "bfloat16"
    shared_time: bool = True
    hoist_adarms: bool = True  # with shared_time and a Python-int step count: every step's modulations up front
    hoist_xattn: bool = True  # the AMC cross-attention folded through the arm tokens once per chunk
    fused_qkv: bool = True
    fused_mlp: bool = True
    split_kv: bool = False  # the steps' attention without the [cache | present] concatenation
    unstack_layers: bool = True  # layers="loop": per-layer parameter arrays (prepare_params), KV split per layer
    step_attention: str = "einsum"  # "einsum" | "xla" | "cudnn" (the denoise steps only)
    unroll_steps: bool = False  # the Euler loop unrolled (Python-int step count; compiles for minutes at paper size)

    def __post_init__(self):
        if self.layers not in ("scan", "loop"):
            raise ValueError(f"FastOptions.layers must be 'scan' or 'loop', got {self.layers!r}")
        if self.kv_dtype not in (None, "bfloat16", "float32", "float16"):
            raise ValueError(f"FastOptions.kv_dtype must be None, bfloat16, float32 or float16, got {self.kv_dtype!r}")
        if self.step_attention not in ATTN_IMPLS:
            raise ValueError(f"FastOptions.step_attention must be one of {ATTN_IMPLS}, got {self.step_attention!r}")

    @classmethod
    def reference(cls) -> FastOptions:
        """Every switch off: the reference computation through the functional code (one call, scanned layers)."""
        return cls(layers="scan", kv_dtype=None, shared_time=False, hoist_adarms=False, hoist_xattn=False,
                   fused_qkv=False, fused_mlp=False, split_kv=False, unstack_layers=False)  # fmt: skip


def check_supported(model) -> None:
    """The fast path covers the plain backbone and AMCPolicy (not ForceVLA's fused prefix)."""
    if not isinstance(model, AMCPolicy | PlainPolicy):
        raise TypeError(f"the fast inference path covers AMCPolicy and PlainPolicy, not {type(model).__name__}")


def _block(model: Pi05, opts: FastOptions | None = None, *, step: bool = False) -> Block:
    c = model.config
    o = opts or FastOptions.reference()
    impl = o.step_attention if step else "einsum"
    return Block((c.llm, c.expert), c.param_dtype, c.amc_xattn, c.amc_xattn_heads, c.amc_xattn_head_dim,
                 fused_qkv=o.fused_qkv and step, fused_mlp=o.fused_mlp and step, attn_impl=impl,
                 split_kv=o.split_kv and step)  # fmt: skip


UNSTACKED = "layers_unstacked"  # prepare_params: {"0": layer 0's parameter tree, ...} beside the stacked layers


def prepare_params(model: Pi05, params, opts: FastOptions | None = None):
    """`params` with the fast path's layouts added (idempotent; the other leaves are shared): the action expert's
    fused weights layers/attn/qkv_fused_1 (L, D, (N + 2 K) Hd) = [q_einsum_1 | kv_einsum_1] and
    layers/mlp_1/gating_fused (L, D, 2 F) = [gate | up] in the parameters' dtype, and with unstack_layers every
    layer's slice as arrays of their own under llm/layers_unstacked. Once per loaded policy (`eval.fast.FastPolicy`)."""
    o = opts or FastOptions()
    layers = params["PaliGemma"]["llm"]["layers"]
    attn, mlp = dict(layers["attn"]), dict(layers["mlp_1"])
    if o.fused_qkv and "qkv_fused_1" not in attn:
        wq, wkv = attn["q_einsum_1"]["w"], attn["kv_einsum_1"]["w"]  # (L, N, D, Hd), (L, 2, K, D, Hd)
        n_l, d = wq.shape[0], wq.shape[2]
        attn["qkv_fused_1"] = jnp.concatenate(
            [wq.transpose(0, 2, 1, 3).reshape(n_l, d, -1), wkv.transpose(0, 3, 1, 2, 4).reshape(n_l, d, -1)], axis=-1
        )
    if o.fused_mlp and "gating_fused" not in mlp:
        g = mlp["gating_einsum"]  # (L, 2, D, F)
        mlp["gating_fused"] = g.transpose(0, 2, 1, 3).reshape(g.shape[0], g.shape[2], -1)
    llm = params["PaliGemma"]["llm"]
    unstack = o.unstack_layers and o.layers == "loop" and UNSTACKED not in llm
    if attn.keys() == layers["attn"].keys() and mlp.keys() == layers["mlp_1"].keys() and not unstack:
        return params
    llm = {**llm, "layers": {**layers, "attn": attn, "mlp_1": mlp}}
    if unstack:
        depth = model.config.llm.depth
        llm[UNSTACKED] = {str(i): jax.tree.map(lambda a, i=i: a[i], llm["layers"]) for i in range(depth)}
    return {**params, "PaliGemma": {**params["PaliGemma"], "llm": llm}}


def run_layers(model: Pi05, params, xs, kv_cache, positions, mask, adarms, xattn_cond=None, upd=None, *, layers="loop",
               layer_tables=None, layer_xattn=None, block=None):  # fmt: skip
    """The Gemma mixture's layer stack on `params` (the full tree), without the final norms.

    xs: [expert-0 tokens or None, expert-1 tokens or None]; kv_cache None or (K, V) each (L, B, S, K, Hd), or
    (layers="loop") a list of one (k, v) per layer (`split_cache`). Per-layer parameters under
    llm/layers_unstacked (`prepare_params`) are read instead of slices of the stacked ones.
    layer_tables: precomputed expert-1 modulations {norm name: (L, B, K, 3 D)} (with adarms[1] = the token index
    (B, S)): each layer gets its slice as a `Modulation`.
    layer_xattn: the folded cross-attention, an `XattnFold` stacked on L (`fold_xattn`): each layer gets its
    slice instead of `xattn_cond`. block: the `Block` to run (`_block(model, opts)`; default the reference).
    Returns (xs, (K, V) each (L, B, S_cache + S_present, K, Hd)).
    """
    block = block or _block(model)
    stacked = params["PaliGemma"]["llm"]["layers"]
    unstacked = params["PaliGemma"]["llm"].get(UNSTACKED)
    depth = model.config.llm.depth

    def one(p, xs, kv, tables, fold):
        ada = adarms if tables is None else [adarms[0], Modulation(tables, adarms[1])]
        cond = xattn_cond if fold is None else fold
        return block.apply({"params": p}, xs, kv, positions, mask, ada, cond, upd)

    if layers == "scan":

        def body(xs, inp):
            return one(*inp[:1], xs, *inp[1:])

        return jax.lax.scan(body, xs, (stacked, kv_cache, layer_tables, layer_xattn))
    if layers != "loop":
        raise ValueError(f"layers must be 'scan' or 'loop', got {layers!r}")
    ks, vs = [], []
    for i in range(depth):
        sl = lambda t, i=i: None if t is None else jax.tree.map(lambda a: a[i], t)  # noqa: E731
        if kv_cache is None or isinstance(kv_cache, list):  # a list: one (k, v) per layer (split_cache)
            kv = None if kv_cache is None else kv_cache[i]
        else:
            kv = (kv_cache[0][i], kv_cache[1][i])
        p = sl(stacked) if unstacked is None else unstacked[str(i)]
        xs, (k, v) = one(p, xs, kv, sl(layer_tables), sl(layer_xattn))
        ks.append(k)
        vs.append(v)
    return xs, (jnp.stack(ks), jnp.stack(vs))


def _final_norm(model: Pi05, params, x, cond, expert: int):
    name = "final_norm" if expert == 0 else f"final_norm_{expert}"
    norm = RMSNorm(model.config.param_dtype, name=name)
    return norm.apply({"params": params["PaliGemma"]["llm"][name]}, x, cond)[0]


ADA_NORMS = ("pre_attention_norm_1", "pre_ffw_norm_1")  # the action expert's AdaRMS norms in each layer


def _time_cond(m: Pi05, times):
    emb = posemb_sincos(times, m.config.expert.width, min_period=4e-3, max_period=4.0)
    return nn.swish(m.time_mlp_out(nn.swish(m.time_mlp_in(emb))))


def step_modulations(model: Pi05, params, num_steps: int, batch: int):
    """Every Euler step's AdaRMS modulations for the two times a step's tokens carry, [t_i, 0], t_i = 1 - i / n
    (as `euler_integrate` computes them): ({norm: (L, n, B, 2, 3 D)}, final (n, B, 2, 3 D)); one batched matmul
    per norm kind instead of one per norm per step."""
    c = model.config
    t = 1.0 - jnp.arange(num_steps, dtype=jnp.float32) * (1.0 / num_steps)
    times = jnp.stack([t, jnp.zeros_like(t)], axis=-1)[:, None, :].repeat(batch, axis=1)  # (n, B, 2)
    cond = model.apply({"params": params}, times, method=_time_cond).astype(c.dtype)  # (n, B, 2, D)
    dense = nn.Dense(3 * c.expert.width, dtype=c.dtype, param_dtype=c.param_dtype)

    def mod(p, x):
        return dense.apply({"params": p}, x)

    stacked = params["PaliGemma"]["llm"]["layers"]
    tables = {k: jax.vmap(mod, in_axes=(0, None))(stacked[k]["Dense_0"], cond) for k in ADA_NORMS}
    final = mod(params["PaliGemma"]["llm"]["final_norm_1"]["Dense_0"], cond)
    return tables, final


def fold_xattn(model: Pi05, params, arm_tokens) -> XattnFold:
    """Every layer's AMC cross-attention folded through the arm tokens (B, 2, Z') (`nn.gemma.XattnFold`), stacked
    on the layer axis: once per chunk instead of the q / k / v / out projections in every Euler step. Computed in
    float32 from the parameters, then cast to the compute dtype."""
    c = model.config
    xa = params["PaliGemma"]["llm"]["layers"]["amc_xattn"]
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    x = f32(arm_tokens)
    k = jnp.einsum("BSZ,LZNH->LBSNH", x, f32(xa["k"]["kernel"])) + f32(xa["k"]["bias"])[:, None, None]
    v = jnp.einsum("BSZ,LZNH->LBSNH", x, f32(xa["v"]["kernel"])) + f32(xa["v"]["bias"])[:, None, None]
    scale = c.amc_xattn_head_dim**-0.5
    qk = jnp.einsum("LDNH,LBSNH->LBDNS", f32(xa["q"]["kernel"]), k) * scale
    qk_bias = jnp.einsum("LNH,LBSNH->LBNS", f32(xa["q"]["bias"]), k) * scale
    vo = jnp.einsum("LBSNH,LNHD->LBNSD", v, f32(xa["out"]["kernel"]))
    dt = c.dtype
    return XattnFold(qk.astype(dt), qk_bias.astype(jnp.float32), vo.astype(dt))


def prefix_pass(model: Pi05, params, obs, *, images: str = "full", opts: FastOptions = FastOptions()):
    """The VLM pass of `model.encode` (AMCPolicy: prefix + the four queries; PlainPolicy: prefix), the KV cache in
    `opts.kv_dtype`. Returns the model's own prefix type (`Prefix` / `PlainPrefix`)."""
    check_supported(model)
    v = {"params": params}
    if opts.layers == "loop" and model.config.scan:  # the vision tower's layers unrolled too (same parameters)
        model = model.clone(config=model.config.replace(scan=False))
    p_tok, p_mask, p_ar = model.apply(v, obs, images=images, method="embed_prefix")
    b, s = p_mask.shape
    if isinstance(model, AMCPolicy):
        q_tok = model.apply(v, method=lambda m: m.amc.query_tokens(b, p_tok.dtype))
        tokens = jnp.concatenate([p_tok, q_tok], axis=1)
        attn = query_attention_mask(p_mask, model.amc_config.query_mask)
        input_mask = jnp.concatenate([p_mask, jnp.ones((b, NUM_QUERIES), bool)], axis=1)
    else:
        tokens, input_mask = p_tok, p_mask
        attn = make_attn_mask(p_mask, p_ar)
    positions = jnp.cumsum(input_mask.astype(jnp.int32), axis=1) - 1
    xs, (k, v_) = run_layers(
        model, params, [tokens.astype(model.config.dtype), None], None, positions, attn, [None, None],
        layers=opts.layers, block=_block(model, opts),
    )  # fmt: skip
    k, v_ = k[:, :, :s], v_[:, :, :s]
    if opts.kv_dtype is not None:
        k, v_ = k.astype(opts.kv_dtype), v_.astype(opts.kv_dtype)
    if isinstance(model, AMCPolicy):
        hidden = _final_norm(model, params, xs[0][:, s:], None, 0)
        return Prefix(kv_cache=(k, v_), prefix_mask=p_mask, query_hidden=hidden)
    return PlainPrefix(kv_cache=(k, v_), prefix_mask=p_mask)


def velocity(model: Pi05, params, prefix, x, t, arm_tokens, upd, *, opts: FastOptions = FastOptions(), mods=None,
             xattn=None, geometry=None, kv_layers=None):  # fmt: skip
    """v_t (B, H, A) of the action expert over the cached prefix (`AMCPolicy.velocity` / `PlainPolicy.velocity`).

    t: per-token flow time (B, H); with `opts.shared_time` the tokens are taken to carry at most two times, the
    step's (their row maximum) and 0 (RTC-held), which is what `euler_integrate` feeds.
    arm_tokens: the AMC cross-attention condition (B, 2, Z') or None; upd: its update mask (B, H) or None.
    mods: (`step_modulations(...)`, num_steps): the hoisted modulations, looked up by the step i = (1 - t) n.
    xattn: `fold_xattn(...)`, every layer's folded cross-attention (replaces arm_tokens there).
    geometry: `suffix_geometry(...)`, the suffix attention mask and positions (built here when None).
    kv_layers: `split_cache(...)`, the prefix KV cache per layer (read instead of prefix.kv_cache).
    """
    c = model.config
    b, h, _ = x.shape
    v = {"params": params}
    tokens = model.apply(v, x.astype(jnp.float32), method=lambda m, y: m.action_in_proj(y))
    tables = None
    if opts.shared_time:
        t_now = jnp.max(t, axis=1)
        index = (t != t_now[:, None]).astype(jnp.int32)
        if mods is not None:
            (layer_tables, final), n = mods
            i = jnp.clip(jnp.round((1.0 - t_now[0]) * n).astype(jnp.int32), 0, n - 1)
            tables = jax.tree.map(lambda a: jax.lax.dynamic_index_in_dim(a, i, axis=1, keepdims=False), layer_tables)
            cond = index
            final_cond = Modulation({"final_norm_1": jax.lax.dynamic_index_in_dim(final, i, 0, False)}, index)
        else:
            table = model.apply(v, jnp.stack([t_now, jnp.zeros_like(t_now)], axis=1), method=_time_cond)
            cond = final_cond = (table.astype(c.dtype), index)
    else:
        cond = final_cond = model.apply(v, t, method=_time_cond)
    mask, positions = geometry or suffix_geometry(prefix, h)
    kv = kv_layers or prefix.kv_cache
    xs, _ = run_layers(
        model, params, [None, tokens.astype(c.dtype)], kv, positions, mask, [None, cond], arm_tokens, upd,
        layers=opts.layers, layer_tables=tables, layer_xattn=xattn, block=_block(model, opts, step=True),
    )  # fmt: skip
    out = _final_norm(model, params, xs[1], final_cond, 1)
    return model.apply(v, out[:, -h:].astype(jnp.float32), method=lambda m, y: m.action_out_proj(y))


def split_cache(prefix, depth: int) -> list:
    """The prefix's KV cache as a list of one (k, v) per layer, split once before the step loop (a slice taken
    inside the loop would be copied in every step)."""
    k, v = prefix.kv_cache
    return [(k[i], v[i]) for i in range(depth)]


def suffix_geometry(prefix, h: int):
    """The action tokens' attention mask (B, H, S + H) over [prefix | suffix] and their positions (B, H)."""
    b = prefix.prefix_mask.shape[0]
    smask = jnp.ones((b, h), bool)
    sar = jnp.zeros((h,), bool).at[0].set(True)
    mask = suffix_attn_mask(prefix.prefix_mask, smask, sar)
    positions = jnp.sum(prefix.prefix_mask, axis=1, dtype=jnp.int32)[:, None] + jnp.cumsum(smask, axis=1) - 1
    return mask, positions


def denoise(model: Pi05, params, prefix, z, noise, *, num_steps: int = 10, rtc_prefix=None, rtc_offset=None,
            opts: FastOptions = FastOptions()):  # fmt: skip
    """`Pi05.denoise` on the fast velocity: Euler from t = 1 to 0, steps h < rtc_offset clamped to rtc_prefix.

    With a latent z the cross-attention update mask is 1 - the RTC clamp, as the reference; its arm tokens are
    computed once here instead of once per step.
    """
    check_supported(model)
    params = prepare_params(model, params, opts)  # a no-op on prepared parameters
    b, h, _ = noise.shape
    if rtc_prefix is not None and rtc_offset is None:
        raise ValueError("denoise: rtc_prefix needs rtc_offset")
    if rtc_prefix is None:
        rtc_offset = None
    hold = jnp.zeros((b, h), bool) if rtc_prefix is None else rtc_clamp_mask(rtc_offset, b, h)
    if z is None:
        arm, upd = None, None
    else:
        if not isinstance(model, AMCPolicy):
            raise ValueError(f"{type(model).__name__} has no latent route: z must be None")
        arm = model.apply({"params": params}, jnp.asarray(z, jnp.float32), method=lambda m, z: m.amc.arm_tokens(z))
        upd = 1.0 - hold.astype(jnp.float32)

    mods = None
    if opts.shared_time and opts.hoist_adarms and isinstance(num_steps, int):
        mods = (step_modulations(model, params, num_steps, b), num_steps)
    fold = None
    if arm is not None and opts.hoist_xattn and model.config.amc_xattn:
        fold = fold_xattn(model, params, arm)
    geometry = suffix_geometry(prefix, h)
    kv_layers = None
    if opts.unstack_layers and opts.layers == "loop":
        kv_layers = split_cache(prefix, model.config.llm.depth)

    def velocity_fn(x, t):
        return velocity(model, params, prefix, x, t, arm, upd, opts=opts, mods=mods, xattn=fold, geometry=geometry,
                        kv_layers=kv_layers)  # fmt: skip

    unroll = opts.unroll_steps and isinstance(num_steps, int)
    return euler_integrate(velocity_fn, noise, num_steps, rtc_prefix=rtc_prefix, rtc_offset=rtc_offset,
                           unroll=unroll)  # fmt: skip


# ------------------------------------------------------------------------------------------- whole calls
@flax.struct.dataclass
class Unnorm:
    """The affine inverse of the quantile normalization plus the delta inverse, as device arrays (one compiled call
    ends in robot space): out[..., :d] = (x + 1) / 2 * scale + q01 + delta * state, d = state width.

    q01, scale (d,) float32 with scale = q99 - q01 + eps (`amc_jax.data.norm.unnormalize`); delta (d,) float32 0/1
    (1 on the delta-encoded arm joints; zeros: absolute actions). `amc_jax.eval.fast` builds it from norm stats.
    """

    q01: jax.Array
    scale: jax.Array
    delta: jax.Array

    @classmethod
    def identity(cls, d: int, delta: bool = False) -> Unnorm:
        """scale 2, q01 -1: out = x (+ state on every dim with delta); for benchmarks on random weights."""
        f = jnp.full((d,), 1.0 if delta else 0.0, jnp.float32)
        return cls(-jnp.ones((d,), jnp.float32), jnp.full((d,), 2.0, jnp.float32), f)

    def apply(self, x, raw_state):
        """(B, H, A) model space, raw padded states (B, >= d) -> (B, H, d) absolute targets."""
        d = self.q01.shape[0]
        head = (x[..., :d].astype(jnp.float32) + 1.0) / 2.0 * self.scale + self.q01
        return head + (self.delta * raw_state[..., :d].astype(jnp.float32))[:, None, :]


def _z_exec(model, params, z_m, force, offset):
    """z used by the action expert: None (plain), z_M (no force inputs), or z_exec = S(z_M, z_F) at `offset`."""
    if z_m is None or force is None:
        return z_m
    return model.apply(
        {"params": params}, z_m, force.wrench_slow, force.wrench_fast, force.fast_valid, offset, method="force_correct"
    )[1]


def chunk(model: Pi05, params, obs, noise, raw_state, unnorm: Unnorm, force=None, *, num_steps: int = 10,
          images: str = "full", opts: FastOptions = FastOptions()):  # fmt: skip
    """One whole action chunk at RTC offset 0: vision + prefix (KV cache in `opts.kv_dtype`) + z_M (AMC) + the
    force correction (when `force`, a `ForceInputs`, is given) + `num_steps` Euler steps + un-normalization.

    Jit it as one call (`amc_jax.eval.fast`, `tools/bench_backbone.py --mode chunk`). Returns (targets (B, H, d),
    model-space chunk (B, H, A), prefix, z_M or None): the RTC fast loop reuses prefix and z_M.
    """
    prefix = prefix_pass(model, params, obs, images=images, opts=opts)
    z_m = None
    if isinstance(model, AMCPolicy):
        z_m = model.apply({"params": params}, prefix, method="coordinates").z_M
    b = noise.shape[0]
    off = jnp.zeros((b,), jnp.int32)
    z = _z_exec(model, params, z_m, force, off)
    x = denoise(model, params, prefix, z, noise, num_steps=num_steps, opts=opts)
    return unnorm.apply(x, raw_state), x, prefix, z_m


def rtc_update(model: Pi05, params, prefix, z_m, force, offset, noise, committed, raw_state, unnorm: Unnorm, *,
               num_steps: int = 10, opts: FastOptions = FastOptions()):  # fmt: skip
    """The force fast loop at RTC offset i: z_exec = S(z_M, z_F) from the FIXED nominal z_M and the newest wrench
    windows (`force`; None: z_M), then the suffix h >= i regenerated on the cached prefix from the cycle's noise,
    h < i held bit-identical to `committed`, then un-normalization. One compiled call per update (the offset is
    traced: one compile serves every offset). Returns (targets (B, H, d), model-space chunk (B, H, A), z used)."""
    offset = jnp.broadcast_to(jnp.asarray(offset, jnp.int32), (noise.shape[0],))
    z = _z_exec(model, params, z_m, force, offset)
    x = denoise(model, params, prefix, z, noise, num_steps=num_steps, rtc_prefix=committed, rtc_offset=offset,
                opts=opts)  # fmt: skip
    return unnorm.apply(x, raw_state), x, z

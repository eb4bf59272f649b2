"""Declarative key map from amc_jax "/"-paths to the PyTorch port's state-dict keys (issue 10).

The map is DATA: `RULES` is a list of plain dicts (JSON-serializable, written next to every export) and the code
below only interprets it. A rule

    {"pattern": regex, "target": template, "stacked": bool, "split": [names] | None, "ops": [op, ...], "drop": str}

matches a JAX path with `re.fullmatch` (first matching rule wins; each leaf must match one). The template expands
regex groups `\\1`, then `{i}` (layer index, when `stacked`: axis 0 is the scanned layer axis and every slice
becomes its own torch key) and `{part}` (when `split`: the next axis is cut into the named parts, e.g. kv_einsum ->
k, v). `ops` then run on each piece, in order:

    {"op": "transpose", "axes": [...]}   numpy transpose (e.g. flax Dense kernel (in, out) -> torch (out, in))
    {"op": "merge", "start": a, "stop": b}  reshape: merge axes a..b-1 into one (attention heads (N, Hd) -> N*Hd)
    {"op": "squeeze", "axis": a}          drop a size-1 axis

A rule with `"drop": reason` maps nothing (a training-only parameter, e.g. B1's force predictor): the export and
the coverage check list it explicitly, so no leaf is ever silently unmapped. Every op has an exact inverse given
the input shape, which `invert` uses to rebuild the JAX tree from a torch state dict (round-trip test).

This module imports numpy only (shapes are handled without allocating, for the paper-variant coverage check).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

import numpy as np

Rule = dict[str, Any]
T = [{"op": "transpose", "axes": [1, 0]}]  # flax Dense kernel (in, out) -> torch Linear weight (out, in)


class KeyMapError(ValueError):
    """A JAX path without a rule, a rule producing a duplicate torch key, or a bad op."""


def _rule(pattern: str, target: str, ops=(), *, stacked=False, split=None, drop=None) -> Rule:
    return {
        "pattern": pattern,
        "target": target,
        "stacked": stacked,
        "split": list(split) if split else None,
        "ops": list(ops),
        "drop": drop,
    }


def _dense(jax_prefix: str, torch_prefix: str, *, stacked=False) -> list[Rule]:
    return [
        _rule(rf"{jax_prefix}/kernel", f"{torch_prefix}.weight", T, stacked=stacked),
        _rule(rf"{jax_prefix}/bias", f"{torch_prefix}.bias", stacked=stacked),
    ]


def _layernorm(jax_prefix: str, torch_prefix: str, *, stacked=False) -> list[Rule]:
    return [
        _rule(rf"{jax_prefix}/scale", f"{torch_prefix}.weight", stacked=stacked),
        _rule(rf"{jax_prefix}/bias", f"{torch_prefix}.bias", stacked=stacked),
    ]


def _mha(jax_prefix: str, torch_prefix: str, names=("q", "k", "v", "out"), *, stacked=False) -> list[Rule]:
    """flax DenseGeneral heads: q/k/v kernel (D, N, Hd) -> (N*Hd, D), bias (N, Hd) -> (N*Hd,); out (N, Hd, D)."""
    q, k, v, o = names
    rules = []
    for jn, tn in ((q, "q"), (k, "k"), (v, "v")):
        rules.append(
            _rule(
                rf"{jax_prefix}/{jn}/kernel",
                f"{torch_prefix}.{tn}.weight",
                [{"op": "merge", "start": 1, "stop": 3}, *T],
                stacked=stacked,
            )
        )
        rules.append(
            _rule(
                rf"{jax_prefix}/{jn}/bias",
                f"{torch_prefix}.{tn}.bias",
                [{"op": "merge", "start": 0, "stop": 2}],
                stacked=stacked,
            )
        )
    rules.append(
        _rule(
            rf"{jax_prefix}/{o}/kernel",
            f"{torch_prefix}.o.weight",
            [{"op": "merge", "start": 0, "stop": 2}, *T],
            stacked=stacked,
        )
    )
    rules.append(_rule(rf"{jax_prefix}/{o}/bias", f"{torch_prefix}.o.bias", stacked=stacked))
    return rules


def _gemma_expert(suffix: str, torch_prefix: str) -> list[Rule]:
    """Expert 0 (suffix "") or expert 1 (suffix "_1") of `PaliGemma/llm/layers/...` (stacked on axis 0)."""
    L = "PaliGemma/llm/layers"
    p = f"{torch_prefix}.layers.{{i}}"
    head_in = [{"op": "transpose", "axes": [0, 2, 1]}, {"op": "merge", "start": 0, "stop": 2}]  # (N,D,Hd)->(N*Hd,D)
    rules = [
        _rule(rf"{L}/attn/q_einsum{suffix}/w", f"{p}.attn.q.weight", head_in, stacked=True),
        _rule(rf"{L}/attn/kv_einsum{suffix}/w", f"{p}.attn.{{part}}.weight", head_in, stacked=True, split=["k", "v"]),
        _rule(
            rf"{L}/attn/attn_vec_einsum{suffix}/w",
            f"{p}.attn.o.weight",
            [{"op": "merge", "start": 0, "stop": 2}, *T],
            stacked=True,
        ),
        _rule(rf"{L}/mlp{suffix}/gating_einsum", f"{p}.mlp.{{part}}.weight", T, stacked=True, split=["gate", "up"]),
        _rule(rf"{L}/mlp{suffix}/linear", f"{p}.mlp.down.weight", T, stacked=True),
    ]
    if suffix == "":
        rules += [
            _rule(rf"{L}/pre_attention_norm/scale", f"{p}.ln_attn.scale", stacked=True),
            _rule(rf"{L}/pre_ffw_norm/scale", f"{p}.ln_ffw.scale", stacked=True),
            _rule(r"PaliGemma/llm/final_norm/scale", f"{torch_prefix}.final_norm.scale"),
        ]
    else:
        rules += _dense(rf"{L}/pre_attention_norm{suffix}/Dense_0", f"{p}.ln_attn.mod", stacked=True)
        rules += _dense(rf"{L}/pre_ffw_norm{suffix}/Dense_0", f"{p}.ln_ffw.mod", stacked=True)
        rules += _dense(rf"PaliGemma/llm/final_norm{suffix}/Dense_0", f"{torch_prefix}.final_norm.mod")
    return rules


def _siglip() -> list[Rule]:
    E = "PaliGemma/img/Transformer/encoderblock"
    p = "vision.layers.{i}"
    return [
        _rule(
            r"PaliGemma/img/embedding/kernel", "vision.patch_embed.weight", [{"op": "transpose", "axes": [3, 2, 0, 1]}]
        ),
        _rule(r"PaliGemma/img/embedding/bias", "vision.patch_embed.bias"),
        _rule(r"PaliGemma/img/pos_embedding", "vision.pos_embed", [{"op": "squeeze", "axis": 0}]),
        *_layernorm(f"{E}/LayerNorm_0", f"{p}.ln1", stacked=True),
        *_layernorm(f"{E}/LayerNorm_1", f"{p}.ln2", stacked=True),
        *_mha(f"{E}/MultiHeadDotProductAttention_0", f"{p}.attn", ("query", "key", "value", "out"), stacked=True),
        *_dense(f"{E}/MlpBlock_0/Dense_0", f"{p}.mlp.fc1", stacked=True),
        *_dense(f"{E}/MlpBlock_0/Dense_1", f"{p}.mlp.fc2", stacked=True),
        *_layernorm("PaliGemma/img/Transformer/encoder_norm", "vision.norm"),
        *_dense("PaliGemma/img/head", "vision.head"),
    ]


def _amc() -> list[Rule]:
    X = "PaliGemma/llm/layers/amc_xattn"
    rules = [
        *_layernorm(f"{X}/ln", "expert.layers.{i}.xattn.ln", stacked=True),
        *_mha(X, "expert.layers.{i}.xattn", stacked=True),
        # Per-arm parameters keep their stacked arm axis (the torch port contracts it with einsum, like JAX).
        _rule(r"amc/(codebook|queries|tangent_seeds|arm_embed)", r"amc.\1"),
        _rule(r"amc/(dir_fc1|dir_fc2|detail)/kernel", r"amc.\1.weight"),
        _rule(r"amc/(dir_fc1|dir_fc2|detail)/bias", r"amc.\1.bias"),
        *_dense("amc/arm_mlp_fc1", "amc.arm_mlp_fc1"),
        *_dense("amc/arm_mlp_fc2", "amc.arm_mlp_fc2"),
        *_layernorm("amc/arm_ln", "amc.arm_ln"),
    ]
    return rules


def _force() -> list[Rule]:
    B = r"force/encoder/block_(\d+)"
    b = r"force.encoder.blocks.\1"
    return [
        *_dense("force/encoder/tokenize", "force.encoder.tokenize"),
        _rule(r"force/encoder/lag_embed", "force.encoder.lag_embed"),
        _rule(r"force/encoder/arm_proj", "force.encoder.arm_proj"),
        _rule(r"force/encoder/arm_proj_bias", "force.encoder.arm_proj_bias"),
        *_layernorm("force/encoder/ln_final", "force.encoder.ln_final"),
        *_layernorm(f"{B}/ln_attn", f"{b}.ln_attn"),
        *_layernorm(f"{B}/ln_mlp", f"{b}.ln_mlp"),
        *_mha(f"{B}/attn", f"{b}.attn"),
        *_dense(f"{B}/mlp_in", f"{b}.mlp_in"),
        *_dense(f"{B}/mlp_out", f"{b}.mlp_out"),
        *_dense("force/adapter/w_q", "force.adapter.w_q"),
        *_layernorm("force/adapter/ln_q", "force.adapter.ln_q"),
        *_mha("force/adapter/cross_attn", "force.adapter.cross_attn"),
        *_dense("force/adapter/w_h", "force.adapter.w_h"),
        *_dense("force/adapter/w_o", "force.adapter.w_o"),
        _rule(r"force/predictor/.*", "", drop="B1 future-force predictor: training only, not in the deployed graph"),
    ]


def default_rules() -> list[Rule]:
    """The rules for `Pi05` and `AMCPolicy` parameter trees (backbone, AMC route, force route)."""
    return [
        *_siglip(),
        _rule(r"PaliGemma/llm/embedder/input_embedding", "llm.embed.weight"),
        *_gemma_expert("", "llm"),
        *_gemma_expert("_1", "expert"),
        *_dense("action_in_proj", "action_in_proj"),
        *_dense("action_out_proj", "action_out_proj"),
        *_dense("time_mlp_in", "time_mlp_in"),
        *_dense("time_mlp_out", "time_mlp_out"),
        *_amc(),
        *_force(),
    ]


RULES: list[Rule] = default_rules()


# ----------------------------------------------------------------------------------------------------- ops


def _op_shape(op: Mapping, shape: tuple[int, ...], where: str) -> tuple[int, ...]:
    kind = op.get("op")
    if kind == "transpose":
        axes = list(op["axes"])
        if sorted(axes) != list(range(len(shape))):
            raise KeyMapError(f"{where}: transpose axes {axes} do not fit shape {shape}")
        return tuple(shape[a] for a in axes)
    if kind == "merge":
        a, b = op["start"], op["stop"]
        if not 0 <= a < b <= len(shape):
            raise KeyMapError(f"{where}: merge {a}:{b} does not fit shape {shape}")
        return shape[:a] + (int(np.prod(shape[a:b])),) + shape[b:]
    if kind == "squeeze":
        a = op["axis"]
        if a >= len(shape) or shape[a] != 1:
            raise KeyMapError(f"{where}: squeeze axis {a} of shape {shape} is not of size 1")
        return shape[:a] + shape[a + 1 :]
    raise KeyMapError(f"{where}: unknown op {op!r}")


def _op_apply(op: Mapping, x: np.ndarray) -> np.ndarray:
    kind = op["op"]
    if kind == "transpose":
        return np.transpose(x, op["axes"])
    if kind in ("merge", "squeeze"):
        return x.reshape(_op_shape(op, x.shape, "apply"))
    raise KeyMapError(f"unknown op {op!r}")


def _op_invert(op: Mapping, y: np.ndarray, in_shape: tuple[int, ...]) -> np.ndarray:
    if op["op"] == "transpose":
        return np.transpose(y, np.argsort(op["axes"]))
    return y.reshape(in_shape)


# ----------------------------------------------------------------------------------------------------- planning


def _match(path: str, rules: list[Rule]) -> tuple[Rule, re.Match] | None:
    for rule in rules:
        m = re.fullmatch(rule["pattern"], path)
        if m:
            return rule, m
    return None


def plan(shapes: Mapping[str, tuple[int, ...]], rules: list[Rule] | None = None) -> dict[str, dict]:
    """For every JAX path (-> shape): the torch keys it becomes, with shapes, without touching any data.

    Returns {jax_path: {"rule": index, "drop": reason|None, "shape": jax shape, "targets": [{"key", "layer",
    "part", "shape"}]}}. Raises KeyMapError naming every unmapped path and any torch key produced twice.
    """
    rules = RULES if rules is None else rules
    out, unmapped, seen = {}, [], {}
    for path, shape in shapes.items():
        shape = tuple(int(s) for s in shape)
        found = _match(path, rules)
        if found is None:
            unmapped.append(f"{path} {shape}")
            continue
        rule, m = found
        idx = rules.index(rule)
        entry = {"rule": idx, "drop": rule["drop"], "shape": list(shape), "targets": []}
        out[path] = entry
        if rule["drop"]:
            continue
        base = m.expand(rule["target"])
        layers = [None]
        piece = shape
        if rule["stacked"]:
            layers, piece = list(range(shape[0])), piece[1:]
        parts = [None]
        if rule["split"]:
            if piece[0] != len(rule["split"]):
                raise KeyMapError(f"{path}: split into {rule['split']} but axis has size {piece[0]} (shape {shape})")
            parts, piece = rule["split"], piece[1:]
        tshape = piece
        for op in rule["ops"]:
            tshape = _op_shape(op, tshape, path)
        for i in layers:
            for part in parts:
                key = base
                if i is not None:
                    key = key.replace("{i}", str(i))
                if part is not None:
                    key = key.replace("{part}", part)
                if "{" in key:
                    raise KeyMapError(f"{path}: template {rule['target']!r} left a placeholder in {key!r}")
                if key in seen:
                    raise KeyMapError(f"torch key {key!r} produced by both {seen[key]!r} and {path!r}")
                seen[key] = path
                entry["targets"].append({"key": key, "layer": i, "part": part, "shape": list(tshape)})
    if unmapped:
        raise KeyMapError(f"{len(unmapped)} parameters have no key-map rule:\n  " + "\n  ".join(unmapped))
    return out


def piece(flat: Mapping[str, np.ndarray], path: str, target: Mapping, rules: list[Rule] | None = None) -> np.ndarray:
    """The torch tensor of one plan target (one layer / part of `flat[path]`), computed on its own (streaming)."""
    rules = RULES if rules is None else rules
    rule = _match(path, rules)[0]
    y = np.asarray(flat[path])
    if target["layer"] is not None:
        y = y[target["layer"]]
    if target["part"] is not None:
        y = y[rule["split"].index(target["part"])]
    for op in rule["ops"]:
        y = _op_apply(op, y)
    return np.ascontiguousarray(y)


def targets(plan_: Mapping[str, dict]) -> dict[str, tuple[str, dict]]:
    """{torch_key: (jax_path, target)} of a plan, dropped leaves excluded."""
    return {t["key"]: (path, t) for path, e in plan_.items() if not e["drop"] for t in e["targets"]}


def apply(flat: Mapping[str, np.ndarray], rules: list[Rule] | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """{jax_path: array} -> ({torch_key: array}, plan). Dropped leaves appear in the plan only."""
    rules = RULES if rules is None else rules
    p = plan({k: np.shape(v) for k, v in flat.items()}, rules)
    return {key: piece(flat, path, t, rules) for key, (path, t) in targets(p).items()}, p


def invert(tensors: Mapping[str, np.ndarray], plan_: Mapping[str, dict], rules: list[Rule] | None = None) -> dict:
    """{torch_key: array} + the export plan -> {jax_path: array} (dropped leaves are absent)."""
    rules = RULES if rules is None else rules
    out = {}
    for path, entry in plan_.items():
        if entry["drop"]:
            continue
        rule = rules[entry["rule"]]
        shape = tuple(entry["shape"])
        piece = shape[1:] if rule["stacked"] else shape
        piece = piece[1:] if rule["split"] else piece
        shapes = [piece]
        for op in rule["ops"]:
            shapes.append(_op_shape(op, shapes[-1], path))
        pieces = {}
        for t in entry["targets"]:
            if t["key"] not in tensors:
                raise KeyMapError(f"inverse map: torch key {t['key']!r} (from {path!r}) is missing")
            y = np.asarray(tensors[t["key"]])
            for op, in_shape in zip(reversed(rule["ops"]), reversed(shapes[:-1])):
                y = _op_invert(op, y, in_shape)
            pieces[(t["layer"], t["part"])] = y
        layers = range(shape[0]) if rule["stacked"] else [None]
        parts = rule["split"] or [None]
        stack = [np.stack([pieces[(i, pt)] for pt in parts]) if rule["split"] else pieces[(i, None)] for i in layers]
        out[path] = np.stack(stack) if rule["stacked"] else stack[0]
    return out

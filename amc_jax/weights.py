"""Loading openpi `params` checkpoints into our pure-dict parameter tree, validated path by path.

An openpi checkpoint directory `<step>/params` is an orbax PyTree checkpoint of `{"params": tree}` (openpi.md
section c). Training-saved trees (nnx.State) end every leaf path in `value`; released ones do not. We restore to
numpy, strip the trailing `value`, cast each leaf to the target dtype, and validate against the target shapes
(`jax.eval_shape` of the model init) with a diff that names every missing, unexpected or mismatching path.

Trees are compared as "/"-paths (`amc_jax.paths.flatten`, shared with the stage masks, train state and export).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Literal

import jax
import numpy as np

from amc_jax.paths import flatten
from amc_jax.paths import unflatten


def to_pure_dict(tree):  # a dict for a mapping, the leaf itself otherwise (recursion)
    """FrozenDict / nested mappings -> plain nested dicts."""
    if isinstance(tree, Mapping):
        return {k: to_pure_dict(v) for k, v in tree.items()}
    return tree


def strip_value_suffix(flat: Mapping[str, object]) -> dict[str, object]:
    """Drop a trailing `/value` (nnx.State leaves) from every path that has it."""
    out = {}
    for k, v in flat.items():
        key = k[: -len("/value")] if k.endswith("/value") else k
        if key in out:
            raise ValueError(f"checkpoint holds both {key!r} and {key + '/value'!r}")
        out[key] = v
    return out


def _shape_dtype(x):
    return tuple(x.shape), np.dtype(x.dtype)


def tree_diff(params: Mapping, target: Mapping, *, check_dtype: bool = True) -> list[str]:
    """Human-readable differences between two trees: missing / unexpected keys, shape and dtype mismatches."""
    fp, ft = flatten(params), flatten(target)
    lines = []
    for k in sorted(ft.keys() - fp.keys()):
        lines.append(f"missing    {k}  expected {ft[k].shape} {np.dtype(ft[k].dtype)}")
    for k in sorted(fp.keys() - ft.keys()):
        lines.append(f"unexpected {k}  {tuple(fp[k].shape)} {np.dtype(fp[k].dtype)}")
    for k in sorted(fp.keys() & ft.keys()):
        (sp, dp), (st, dt) = _shape_dtype(fp[k]), _shape_dtype(ft[k])
        if sp != st:
            lines.append(f"shape      {k}  checkpoint {sp} vs model {st}")
        elif check_dtype and dp != dt:
            lines.append(f"dtype      {k}  {dp} vs model {dt}")
    return lines


def _kind(dtype) -> str:
    """'f' for every floating type (bfloat16 included), else numpy's kind: casts only within a kind."""
    dt = np.dtype(dtype)
    return "f" if np.issubdtype(dt, np.floating) or dt.name == "bfloat16" else dt.kind


class CheckpointMismatchError(ValueError):
    pass


def restore_checkpoint(path: str | Path) -> dict[str, np.ndarray]:
    """Restore an openpi-style orbax `params` directory to a flat {path: np.ndarray}, `value` suffix stripped.

    Accepts the item directory itself (holding {"params": tree}) or a tree saved without the "params" wrapper.
    """
    import orbax.checkpoint as ocp

    path = Path(path).resolve()
    if not path.exists():
        raise FileNotFoundError(f"checkpoint directory not found: {path}")
    if not (path / "_METADATA").exists() and (path / "params" / "_METADATA").exists():
        path = path / "params"  # given the step directory <step>/{params, train_state, assets}
    ckptr = ocp.PyTreeCheckpointer()
    meta = ckptr.metadata(path)
    meta_tree = getattr(meta, "item_metadata", None)
    meta_tree = meta_tree if meta_tree is not None else meta
    meta_tree = getattr(meta_tree, "tree", meta_tree)
    meta_tree = to_pure_dict(meta_tree)
    restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), meta_tree)
    restored = ckptr.restore(path, args=ocp.args.PyTreeRestore(item=meta_tree, restore_args=restore_args))
    restored = to_pure_dict(restored)
    if set(restored) == {"params"}:
        restored = restored["params"]
    return strip_value_suffix(flatten(restored))


def load_params(
    path: str | Path | Mapping,
    target_shapes: Mapping,
    *,
    missing: Literal["init", "error"] = "error",
    init_params: Mapping | None = None,
    allow_unexpected: bool = False,
) -> dict:
    """Load checkpoint parameters into the layout (and dtypes) of `target_shapes`.

    path: an orbax `params` directory, or an already restored (nested or flat "/") dict.
    target_shapes: ShapeDtypeStructs (or arrays), e.g. `amc_jax.nn.param_shapes(model)`.
    missing="init": keys absent from the checkpoint (e.g. `amc/...`, `force/...`,
    `PaliGemma/llm/layers/amc_xattn/...`) are taken from `init_params`; "error": any missing key raises.
    Unexpected checkpoint keys raise unless `allow_unexpected`. Shape mismatches always raise.
    """
    if missing not in ("init", "error"):
        raise ValueError(f"load_params: missing must be 'init' or 'error', got {missing!r}")
    if isinstance(path, Mapping):
        flat = flatten(to_pure_dict(path)) if any(isinstance(v, Mapping) for v in path.values()) else dict(path)
        flat = strip_value_suffix({k: v if hasattr(v, "dtype") else np.asarray(v) for k, v in flat.items()})
    else:
        flat = restore_checkpoint(path)
    target = flatten(to_pure_dict(target_shapes))
    problems = []
    missing_keys = sorted(target.keys() - flat.keys())
    unexpected = sorted(flat.keys() - target.keys())
    if missing_keys and missing == "error":
        problems += [f"missing    {k}  expected {target[k].shape} {np.dtype(target[k].dtype)}" for k in missing_keys]
    if unexpected and not allow_unexpected:
        problems += [f"unexpected {k}  {tuple(flat[k].shape)} {np.dtype(flat[k].dtype)}" for k in unexpected]
    for k in sorted(flat.keys() & target.keys()):
        if tuple(flat[k].shape) != tuple(target[k].shape):
            problems.append(f"shape      {k}  checkpoint {tuple(flat[k].shape)} vs model {tuple(target[k].shape)}")
        elif _kind(flat[k].dtype) != _kind(target[k].dtype):
            problems.append(
                f"dtype      {k}  checkpoint {np.dtype(flat[k].dtype)} vs model {np.dtype(target[k].dtype)}"
            )
    if problems:
        raise CheckpointMismatchError(
            f"checkpoint {path if not isinstance(path, Mapping) else '<dict>'} does not match the model "
            f"({len(problems)} problems):\n  " + "\n  ".join(problems)
        )
    init_flat = None
    if missing_keys:
        if init_params is None:
            raise ValueError(
                f"load_params: {len(missing_keys)} keys missing (first {missing_keys[0]!r}) and no init_params"
            )
        init_flat = flatten(to_pure_dict(init_params))
        absent = [k for k in missing_keys if k not in init_flat]
        if absent:
            raise CheckpointMismatchError(f"keys missing from both checkpoint and init_params: {absent[:10]}")
    out = {}
    for k, t in target.items():
        v = flat[k] if k in flat else init_flat[k]
        if tuple(v.shape) != tuple(t.shape):
            raise CheckpointMismatchError(f"init_params {k}: shape {tuple(v.shape)} vs model {tuple(t.shape)}")
        out[k] = jax.numpy.asarray(v, dtype=t.dtype)
    return unflatten(out)


def save_openpi_checkpoint(path: str | Path, params: Mapping, *, nnx_values: bool = False) -> None:
    """Write `{"params": params}` with orbax's PyTreeCheckpointer, as openpi lays out `<step>/params`.

    nnx_values=True appends a `value` key to every leaf, as training-saved (nnx.State) checkpoints have.
    Used by tests (synthetic checkpoints) and to hand our parameters to openpi tooling.
    """
    import orbax.checkpoint as ocp

    tree = to_pure_dict(params)
    if nnx_values:
        tree = unflatten({f"{k}/value": v for k, v in flatten(tree).items()})
    tree = jax.tree.map(np.asarray, tree)
    ocp.PyTreeCheckpointer().save(Path(path).resolve(), {"params": tree})

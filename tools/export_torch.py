"""Export an amc_jax checkpoint for the PyTorch port (`amc_torch.load`): safetensors + keymap + config + norm stats.

    python tools/export_torch.py --checkpoint WORKDIR_OR_CKPT_DIR --out DIR [--dtype float32|bfloat16] [--step N]
                                 [--variant paper|small|tiny] [--norm-stats FILE]

--checkpoint is a training work directory / `checkpoints` directory / one step of it (amc_jax.training
.checkpoints layout: params + assets; the variant, the theta_max bounds (`model.*`) and the norm stats come from the
assets), or a plain params directory saved with orbax StandardCheckpointer (then --variant is required and the
bounds are the paper's). Prints what was written; a parameter that no key-map rule covers is an error naming it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _is_manager_layout(path: Path) -> bool:
    if (path / "checkpoints").is_dir() or (path / "params").is_dir():
        return True
    return any(p.is_dir() and p.name.isdigit() and (p / "params").is_dir() for p in path.iterdir())


def restore(path: Path, step: int | None) -> tuple[dict, dict | None]:
    """(params as numpy, assets or None) from either checkpoint layout."""
    import numpy as np

    if _is_manager_layout(path):
        from amc_jax.training.checkpoints import load_params

        return load_params(path, step)
    if step is not None:
        raise SystemExit(f"--step {step} given, but {path} is a plain params directory, not a step-numbered one")
    import jax
    import orbax.checkpoint as ocp

    with ocp.StandardCheckpointer() as ckptr:
        meta = ckptr.metadata(path)
        tree = getattr(getattr(meta, "item_metadata", meta), "tree", getattr(meta, "item_metadata", meta))
        target = jax.tree.map(lambda m: np.zeros(m.shape, m.dtype), dict(tree))
        params = ckptr.restore(path, target)
    return params, None


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--step", type=int, default=None)
    ap.add_argument("--variant", default=None, help="model variant (default: from the checkpoint's assets)")
    ap.add_argument("--norm-stats", type=Path, default=None, help="norm stats JSON (default: from the assets)")
    args = ap.parse_args(argv)

    from amc_jax.config import config_from_dict
    from amc_jax.export import export
    from amc_jax.nn.config import ModelOptions
    from amc_jax.nn.config import get_variant
    from amc_jax.nn.policy import model_from_config
    from amc_jax.nn.policy import policy_param_shapes
    from amc_jax.paths import flatten
    from amc_jax.weights import tree_diff

    if not args.checkpoint.exists():
        raise SystemExit(f"checkpoint {args.checkpoint} does not exist")
    params, assets = restore(args.checkpoint.absolute(), args.step)
    train_cfg = (assets or {}).get("config") or {}
    variant = args.variant or train_cfg.get("model_variant")
    if variant is None:
        raise SystemExit("no model variant: the checkpoint has no assets config; pass --variant paper|small|tiny")
    # The run's theta_max bounds (TrainConfig.model) go into config.json, the value the torch port applies.
    options = config_from_dict(ModelOptions, train_cfg.get("model") or {}, "model")
    model = model_from_config(get_variant(variant), options=options)
    diff = tree_diff(params, policy_param_shapes(model), check_dtype=False)
    if diff:
        raise SystemExit(f"checkpoint does not match the {variant!r} AMCPolicy:\n  " + "\n  ".join(diff[:20]))
    norm_stats = args.norm_stats or (assets or {}).get("norm_stats")
    summary = export(
        params,
        args.out,
        model_config=model.config,
        amc_config=model.amc_config,
        force_config=model.force_config,
        dtype=args.dtype,
        norm_stats=norm_stats,
    )
    n_leaves = len(flatten(params))
    print(f"exported {args.checkpoint} ({variant}, {n_leaves} leaves, {summary['jax_params']:,} params) -> {args.out}")
    print(
        f"  model.safetensors: {summary['torch_tensors']} tensors, {summary['torch_params']:,} params, "
        f"{summary['dtype']}, {summary['safetensors_bytes']:,} bytes"
    )
    print(f"  dropped (training only): {len(summary['dropped'])} leaves, {summary['dropped_params']:,} params")
    print("  unmapped: 0 (an unmapped leaf is an error)")
    print(f"  norm stats: {'norm_stats.json' if norm_stats is not None else 'none given'}")
    print("  files:", ", ".join(sorted(p.name for p in args.out.iterdir())))
    return summary


if __name__ == "__main__":
    from amc_jax import entry

    sys.exit(entry.run(main, prog="tools/export_torch.py"))

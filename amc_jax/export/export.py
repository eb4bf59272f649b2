"""Export an amc_jax parameter tree for the PyTorch port: model.safetensors, keymap.json, config.json, norm stats.

`export(params, out_dir, model_config=..., amc_config=..., force_config=...)` flattens the tree to "/"-paths, runs
the declarative key map (`amc_jax.export.keymap.RULES`), casts to float32 or bfloat16 and writes

  model.safetensors   torch state-dict keys -> tensors (the only weights `amc_torch.load` reads)
  keymap.json         the rules and, for every JAX path, its shape, the rule, the torch key(s) and transform
  config.json         {"format", "dtype", "model", "amc", "force"}: everything `amc_torch` needs to build itself
  norm_stats.json     copied when given (a path or an already loaded JSON dict)

An unmapped leaf raises (KeyMapError naming it); training-only leaves are dropped by explicit rules and listed.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from amc_jax.export import keymap
from amc_jax.export.safetensors_io import NUMPY_DTYPES
from amc_jax.export.safetensors_io import save_streaming
from amc_jax.paths import flatten
from amc_jax.weights import to_pure_dict

FORMAT = "amc_torch/1"


def config_dict(model_config, amc_config=None, force_config=None, dtype: str = "float32") -> dict:
    """The config.json content: dataclasses as plain JSON (tuples become lists)."""

    def asdict(c):
        return None if c is None else json.loads(json.dumps(dataclasses.asdict(c)))

    return {
        "format": FORMAT,
        "dtype": dtype,
        "model": asdict(model_config),
        "amc": asdict(amc_config),
        "force": asdict(force_config),
    }


def export(
    params: Mapping,
    out_dir: str | Path,
    *,
    model_config,
    amc_config=None,
    force_config=None,
    dtype: str = "float32",
    norm_stats: str | Path | Mapping | None = None,
    rules: list | None = None,
) -> dict:
    """Write the export files into `out_dir`; returns a summary (counts, bytes, dtype, dropped paths).

    `params` is the nested parameter tree or its flat {"a/b/c": array} form.
    """
    if dtype not in NUMPY_DTYPES:
        raise ValueError(f"export dtype must be one of {sorted(NUMPY_DTYPES)}, got {dtype!r}")
    if (amc_config is None) != (force_config is None):
        raise ValueError("export: give both amc_config and force_config (AMCPolicy) or neither (plain Pi05)")
    rules = keymap.RULES if rules is None else rules
    nested = any(isinstance(v, Mapping) for v in params.values())
    flat = {k: np.asarray(v) for k, v in (flatten(to_pure_dict(params)) if nested else params).items()}
    bad = [k for k, v in flat.items() if not np.issubdtype(v.dtype, np.floating) and v.dtype.name != "bfloat16"]
    if bad:
        raise TypeError(f"export: non-floating parameters {bad[:5]}")
    plan = keymap.plan({k: v.shape for k, v in flat.items()}, rules)
    np_dtype = NUMPY_DTYPES[dtype]
    tmap = keymap.targets(plan)
    specs = {key: (tuple(t["shape"]), np_dtype) for key, (_, t) in tmap.items()}

    def get(key):  # one torch tensor at a time: no second full copy of the parameters
        path, t = tmap[key]
        return keymap.piece(flat, path, t, rules).astype(np_dtype)

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    nbytes = save_streaming(specs, get, out / "model.safetensors", {"format": FORMAT, "dtype": dtype})
    entries = {}
    for path, e in plan.items():
        rule = rules[e["rule"]]
        entries[path] = {
            "shape": e["shape"],
            "rule": e["rule"],
            "drop": e["drop"],
            "stacked": rule["stacked"],
            "split": rule["split"],
            "ops": rule["ops"],
            "targets": e["targets"],
        }
    (out / "keymap.json").write_text(json.dumps({"format": FORMAT, "rules": rules, "entries": entries}, indent=1))
    (out / "config.json").write_text(json.dumps(config_dict(model_config, amc_config, force_config, dtype), indent=1))
    if norm_stats is not None:
        if isinstance(norm_stats, Mapping):
            (out / "norm_stats.json").write_text(json.dumps(norm_stats, indent=1))
        else:
            shutil.copyfile(norm_stats, out / "norm_stats.json")
    dropped = sorted(k for k, e in plan.items() if e["drop"])
    return {
        "out_dir": str(out),
        "dtype": dtype,
        "jax_leaves": len(flat),
        "jax_params": int(sum(v.size for v in flat.values())),
        "torch_tensors": len(specs),
        "torch_params": int(sum(np.prod(s, dtype=np.int64) for s, _ in specs.values())),
        "dropped": dropped,
        "dropped_params": int(sum(flat[k].size for k in dropped)),
        "safetensors_bytes": nbytes,
    }


def load_keymap(export_dir: str | Path) -> dict:
    return json.loads((Path(export_dir) / "keymap.json").read_text())


def import_tensors(tensors: Mapping[str, np.ndarray], export_dir: str | Path) -> dict[str, np.ndarray]:
    """Inverse of the export: torch-keyed arrays -> flat {jax_path: array} via the stored keymap.json."""
    km = load_keymap(export_dir)
    return keymap.invert(tensors, km["entries"], km["rules"])

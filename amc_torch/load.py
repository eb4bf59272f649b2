"""Load an exported model directory (config.json + model.safetensors [+ norm_stats.json]) into `AMCPolicy`.

Every tensor is checked against the module built from config.json before anything is assigned: a missing key,
an unexpected key, a wrong shape or a dtype other than the one config.json declares raises ExportMismatchError
naming each offending key.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from amc_torch.model import AMCPolicy

FORMAT = "amc_torch/1"
_TORCH_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


class ExportMismatchError(ValueError):
    """The exported files do not match the module their config describes."""


def build(config: dict, device: str | torch.device = "cpu") -> AMCPolicy:
    """The module (uninitialized parameters) for a config.json dict; device="meta" allocates nothing."""
    if config.get("format") != FORMAT:
        raise ExportMismatchError(f"config.json format is {config.get('format')!r}, expected {FORMAT!r}")
    with torch.device(device):
        return AMCPolicy(config)


def check_state(model: AMCPolicy, tensors: dict, dtype: torch.dtype) -> list[str]:
    """Differences between the file's tensors and the module's state dict, one line per key."""
    expected = model.state_dict()
    problems = [f"missing    {k}  expected {tuple(v.shape)}" for k, v in expected.items() if k not in tensors]
    problems += [f"unexpected {k}  {tuple(v.shape)}" for k, v in tensors.items() if k not in expected]
    for k in expected.keys() & tensors.keys():
        if tuple(tensors[k].shape) != tuple(expected[k].shape):
            problems.append(f"shape      {k}  file {tuple(tensors[k].shape)} vs module {tuple(expected[k].shape)}")
        elif tensors[k].dtype != dtype:
            problems.append(f"dtype      {k}  file {tensors[k].dtype} vs declared {dtype}")
    return sorted(problems, key=lambda s: s.split()[1])


def load(export_dir: str | Path, *, dtype: torch.dtype = torch.float32, device: str = "cpu") -> AMCPolicy:
    """Build from config.json, check and load model.safetensors, cast to `dtype`; attaches `norm_stats` if present.

    The graph computes in float32 (as the parity tests run it), so `dtype` must be torch.float32 for now: a
    bfloat16 export is upcast on load. Factory tensors follow the parameters' device (tested on CPU only).
    """
    from safetensors.torch import load_file

    if dtype != torch.float32:
        raise ValueError(f"amc_torch.load: only float32 compute is implemented, got dtype={dtype}")

    d = Path(export_dir)
    for name in ("config.json", "model.safetensors"):
        if not (d / name).is_file():
            raise FileNotFoundError(f"{d / name} not found (is {d} an amc_jax export directory?)")
    config = json.loads((d / "config.json").read_text())
    if config.get("dtype") not in _TORCH_DTYPES:
        raise ExportMismatchError(f"config.json declares dtype {config.get('dtype')!r}; known {sorted(_TORCH_DTYPES)}")
    model = build(config, "meta")
    tensors = load_file(str(d / "model.safetensors"), device=device)
    problems = check_state(model, tensors, _TORCH_DTYPES[config["dtype"]])
    if problems:
        raise ExportMismatchError(
            f"{d / 'model.safetensors'} does not match the module of config.json ({len(problems)} problems):\n  "
            + "\n  ".join(problems)
        )
    model.load_state_dict({k: v.to(dtype) for k, v in tensors.items()}, strict=True, assign=True)
    model.norm_stats = json.loads((d / "norm_stats.json").read_text()) if (d / "norm_stats.json").is_file() else None
    return model.requires_grad_(False).eval()  # an inference graph: no autograd bookkeeping

"""grain data pipeline: LeRobot v3.0 dataset -> normalized, tokenized, labeled training batches (WORKSPACE.md).

norm.py quantile normalization and stats; chunks.py action chunks and force-state windows; labels.py the FK label
sidecar; source.py the random-access source; image.py resize and augmentation; transforms.py the per-example
chain; spec.py the batch layout; loader.py DataConfig, make_dataset, to_global.

The names below are imported on first use (PEP 562): importing one numpy module of the package (`chunks`, `norm`,
`image`) must not pull in the grain loader and JAX, so that the JAX-free serving client
(`amc_jax.serve.client`, through `amc_jax.runtime.history`) can cut the training layout's windows.
"""

from __future__ import annotations

import importlib

# name -> the module of this package that defines it
_EXPORTS = {
    "BatchSpecError": "spec",
    "DataConfig": "loader",
    "NormStats": "norm",
    "batch_spec": "spec",
    "compute_norm_stats": "norm",
    "make_dataset": "loader",
    "make_source": "loader",
    "normalize": "norm",
    "output_actions": "transforms",
    "to_absolute": "chunks",
    "to_global": "loader",
    "unnormalize": "norm",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"amc_jax.data.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'amc_jax.data' has no attribute {name!r}")

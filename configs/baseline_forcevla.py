"""Baseline: ForceVLA on the pi0.5 backbone (`amc_jax.nn.forcevla`; the original is on pi0).

Same data and budget as the z_M stage, plain flow loss (`amc_jax.eval.baselines.plain_flow`), force token from the
current (newest) 120 Hz wrench sample of both arms (12 channels, [right, left]). `model(variant)` builds the network;
the training entry point builds `AMCPolicy` from `model_variant` and has no hook for another model yet, and the
fusion parameters (force/adapter/...) must be trainable together with the VLM and action expert (a stage mask
"vlm, action_expert, force_adapter"), so this config is usable once those two switches exist.

`python -m amc_jax.train --config configs/baseline_forcevla.py[:tiny|small][,dataset=PATH] --workdir DIR`
"""

from __future__ import annotations

from common import make_config

from amc_jax.eval.baselines import plain_flow

FORCE_DIM = 12
TRAINABLE_GROUPS = ("vlm", "action_expert", "force_adapter")


def model(variant: str = "paper", **overrides):
    from amc_jax.nn.forcevla import forcevla_from_variant

    return forcevla_from_variant(variant, force_dim=FORCE_DIM, **overrides)


def get_config(arg: str | None = None):
    cfg = make_config("zm", arg)
    return plain_flow(cfg, name=f"baseline_forcevla_{cfg.model_variant}")

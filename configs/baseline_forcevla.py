"""Baseline: ForceVLA on the pi0.5 backbone (`amc_jax.nn.forcevla`; the original is on pi0).

`route="forcevla"`: the model is `ForceVLA` (built by the route registry, `amc_jax.nn.routes`; `model(variant)`
below is the same network), trained with the same data and budget as the z_M stage and the plain flow loss
(`amc_jax.training.train_config.plain_flow`). The force token is the current (newest) 120 Hz wrench sample of both
arms (`FORCE_DIM` = 12 channels, [right, left], normalized; `amc_jax.nn.forcevla.current_wrench` of the batch's
`wrench_slow`), fused late and added before action_out_proj. Trainable: VLM, action expert and the fusion
(force/adapter/..., group force_adapter; `amc_jax.training.stages.route_trainable`). Evaluation feeds the current
wrench at every chunk and RTC update (`amc_jax.eval.policy.InferencePolicy`); with the force route off (steering)
the token is zero, the official "force ablation".

`python -m amc_jax.train --config configs/baseline_forcevla.py[:tiny|small][,dataset=PATH] --workdir DIR`
"""

from __future__ import annotations

import dataclasses

from common import make_config

from amc_jax.nn.routes import FORCEVLA_FORCE_DIM
from amc_jax.nn.routes import get_route
from amc_jax.training.train_config import plain_flow

FORCE_DIM = FORCEVLA_FORCE_DIM
TRAINABLE_GROUPS = ("vlm", "action_expert", "force_adapter")


def model(variant: str = "paper", **overrides):
    return get_route("forcevla").build(variant, **overrides)


def get_config(arg: str | None = None):
    cfg = make_config("zm", arg)
    return dataclasses.replace(plain_flow(cfg, name=f"baseline_forcevla_{cfg.model_variant}"), route="forcevla")

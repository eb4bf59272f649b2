"""Baseline: fine-tuned pi0.5 (no AMC route) on the same data and budget as the z_M stage.

`route="plain"`: the plain pi0.5 backbone (`amc_jax.nn.policy.PlainPolicy`, no amc/, force/ or amc_xattn
parameters), trained on the full observation with the plain flow loss (`amc_jax.training.losses.flow_loss`), with the
z_M-stage recipe otherwise (same steps / batch / learning-rate schedule, VLM and action expert trainable), no final
continuation / stabilization sub-phase (`amc_jax.training.train_config.plain_flow`). Evaluation samples with the plain
Euler sampler (no z_M, no force route).

`python -m amc_jax.train --config configs/baseline_pi05.py[:tiny|small][,dataset=PATH] --workdir DIR`
(arguments as configs/common.py).
"""

from __future__ import annotations

import dataclasses

from common import make_config

from amc_jax.training.train_config import plain_flow


def get_config(arg: str | None = None):
    cfg = make_config("zm", arg)
    return dataclasses.replace(plain_flow(cfg, name=f"baseline_pi05_{cfg.model_variant}"), route="plain")

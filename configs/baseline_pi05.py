"""Baseline: fine-tuned pi0.5 (no AMC route) on the same data and budget as the z_M stage.

The z_M-stage recipe (full observation, same steps / batch / learning-rate schedule, same trainable groups) with the
plain flow loss: every AMC term off and no final continuation / stabilization sub-phase
(`amc_jax.eval.baselines.plain_flow`). Limitation until the training config can build the plain backbone: the AMC
query heads and the cross-attention residual are still in the model and condition the action expert on z_M, trained
by the flow loss alone (no codebook alignment).

`python -m amc_jax.train --config configs/baseline_pi05.py[:tiny|small][,dataset=PATH] --workdir DIR`
(arguments as configs/common.py).
"""

from __future__ import annotations

from common import make_config

from amc_jax.eval.baselines import plain_flow


def get_config(arg: str | None = None):
    cfg = make_config("zm", arg)
    return plain_flow(cfg, name=f"baseline_pi05_{cfg.model_variant}")

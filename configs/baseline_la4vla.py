"""Baseline: LA4VLA-style. Stage `la`: vision-masked atomic (language-action) pretraining with a plain flow loss;
stage `vla`: conventional full-observation training from it (related-work.md section 1.3).

Both stages are `route="plain"` (the plain pi0.5 backbone: no AMC heads, no codebook, no AMC losses). `la` reuses the
z_T stage (same budget; the loss covers the labeled arm of atomic segments) with an untruncated DCT (target = the
actions; `amc_jax.training.train_config.plain_flow`) and `vision_free_images="mask"`: the image slots stay in the prefix
with padding mask 0 (`Pi05.embed_prefix(images="mask")`, LA4VLA's `--vision_masked`); the vision-free batch carries
no pixels, the slots are synthesized inside the step (`amc_jax.nn.policy.masked_image_observation`). `vla` is the
fine-tuned-pi0.5 recipe (configs/baseline_pi05.py) started from the `la` run (`--set init_from=LA_WORKDIR`).

    python -m amc_jax.train --config configs/baseline_la4vla.py:stage=la,variant=tiny --workdir runs/la
    python -m amc_jax.train --config configs/baseline_la4vla.py:stage=vla,variant=tiny --workdir runs/la_vla \
        --set init_from=runs/la
"""

from __future__ import annotations

import dataclasses

from common import forward_arg
from common import make_config

from amc_jax.config import parse_arg
from amc_jax.training.train_config import plain_flow

STAGES = {"la": "zt", "vla": "zm"}
VISION_FREE_IMAGES = "mask"  # stage la: image slots kept and masked (LA4VLA), not dropped (AMC's z_T)


def get_config(arg: str | None = None):
    a = parse_arg(arg, stage="la", variant="paper", dataset="", steps=0, batch=0)
    if a.stage not in STAGES:
        raise ValueError(f"baseline_la4vla: stage must be one of {sorted(STAGES)}, got {a.stage!r}")
    cfg = make_config(STAGES[a.stage], forward_arg(a))
    cfg = plain_flow(cfg, name=f"baseline_la4vla_{a.stage}_{cfg.model_variant}")
    return dataclasses.replace(cfg, route="plain", vision_free_images=VISION_FREE_IMAGES)

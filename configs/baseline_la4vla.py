"""Baseline: LA4VLA-style. Stage `la`: vision-masked atomic (language-action) pretraining with a plain flow loss;
stage `vla`: conventional full-observation training from it (related-work.md section 1.3).

`la` reuses the z_T stage (same budget; the loss covers the labeled arm of atomic segments) with the Two-Way / Top-2
terms off and an untruncated DCT (target = the actions; `amc_jax.eval.baselines.plain_flow`). `vla` is the
fine-tuned-pi0.5 recipe (configs/baseline_pi05.py) started from the `la` run (`--set init_from=LA_WORKDIR`).

Fidelity: LA4VLA MASKS the images (slots kept, padding mask 0, `Pi05.embed_prefix(images="mask")`), while the
current training entry point withholds vision by dropping the image tokens (`LinenPolicy.vision_free_images`
defaults to "drop" and no config field reaches it): until it does, `la` trains with dropped image tokens. The AMC
heads stay in the model (no switch yet), with no codebook loss.

    python -m amc_jax.train --config configs/baseline_la4vla.py:stage=la,variant=tiny --workdir runs/la
    python -m amc_jax.train --config configs/baseline_la4vla.py:stage=vla,variant=tiny --workdir runs/la_vla \
        --set init_from=runs/la
"""

from __future__ import annotations

from common import make_config

from amc_jax.config import parse_arg
from amc_jax.eval.baselines import forward_arg
from amc_jax.eval.baselines import plain_flow

STAGES = {"la": "zt", "vla": "zm"}
VISION_FREE_IMAGES = "mask"  # what LinenPolicy.vision_free_images should be for stage la


def get_config(arg: str | None = None):
    a = parse_arg(arg, stage="la", variant="paper", dataset="", steps=0, batch=0)
    if a.stage not in STAGES:
        raise ValueError(f"baseline_la4vla: stage must be one of {sorted(STAGES)}, got {a.stage!r}")
    cfg = make_config(STAGES[a.stage], forward_arg(a))
    return plain_flow(cfg, name=f"baseline_la4vla_{a.stage}_{cfg.model_variant}")

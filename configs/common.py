"""Shared builder of the four stage configs (zt.py, zm.py, b1.py, b2.py): paper scale by default, `tiny` / `small`.

Config argument (after the colon): `variant` (paper | small | tiny), `dataset=PATH` (a LeRobot v3.0 root; without
it the data is `fake`), `steps=N`, `batch=N`, `recipe=force` (z_M: 20k steps before B1/B2), `zt_prompt=label |
subtask` (z_T: "label", the default, is the paper's feed: the atomic prompt built from each row's FK label on rows
with an atomic arm label, `data.prompt_source="label"`, `data.row_label_kinds=(1, 2, 4)`; "subtask" is the earlier
behaviour kept for comparison: the native subtask text on every row). Examples:

    python -m amc_jax.train --config configs/zm.py:tiny,dataset=runs/quickstart/data --workdir runs/zm
    python -m amc_jax.train --config zt.py --set data.dataset=/data/cr1 --set data.fake=false --workdir runs/zt
"""

from __future__ import annotations

import dataclasses

from amc_jax.config import parse_arg
from amc_jax.conventions import ATOMIC_LABEL_KINDS
from amc_jax.data import DataConfig
from amc_jax.nn.force import get_force_variant
from amc_jax.training.losses import LossConfig
from amc_jax.training.stages import ZM_STEPS_FORCE_RECIPE
from amc_jax.training.stages import get_stage
from amc_jax.training.train_config import TrainConfig

# Model input sizes per variant (amc_jax.nn.config.get_variant): SigLIP image side and prompt length.
_INPUTS = {"paper": ((224, 224), 200), "small": ((112, 112), 96), "tiny": ((32, 32), 96)}
# Small-scale runs: (batch, steps, peak lr, warmup, log, save) per stage; the tiny model needs a larger lr to move
# in a few hundred updates. Tiny B2 (action expert + force adapter only) needs 3x z_M's lr: on a fixed batch of the
# quickstart data its loss moved 0.648 -> 0.588 in 60 updates of batch 8 at 1e-3, 0.648 -> 0.448 at 3e-3 x 100 x 16.
# Tiny z_M at 3e-3: on two episodes 1000 updates imitate (TCP RMS 5.0 mm, step 1.7x the demonstration's; 600 left
# the step at 2.3x; experiments/imitation, the slow imitation test). The quickstart's 15 minutes hold 300 z_T + 800
# z_M updates: its held-out z_T accuracy was still rising steeply at 120 z_T updates, z_M's slowly after 600.
# Tiny z_T at batch 32 and 3e-3 (4x the samples of batch 8): on the quickstart's data (72 atomic episodes) 300 updates
# name 100% / 100% of held-out single-atom rows, against 63% / 65% at batch 8 and 1e-3 (experiments/grounding).
_SMALL = {
    "tiny": {"zt": (32, 300, 3e-3, 10, 10, 150), "zm": (8, 800, 3e-3, 30, 50, 400),
             "b1": (8, 60, 3e-3, 5, 10, 30), "b2": (16, 100, 3e-3, 10, 10, 50)},
    "small": {"zt": (32, 3000, 1e-4, 100, 50, 500), "zm": (32, 3000, 1e-4, 100, 50, 500),
              "b1": (32, 1000, 3e-4, 50, 50, 500), "b2": (32, 1000, 5e-5, 50, 50, 500)},
}  # fmt: skip
# Tiny z_M teacher weight (the authors' 0.05 elsewhere): on the quickstart's data the tiny d_M drifted from its frozen
# z_T teacher under vision at 0.05 (held-out single-atom d_M 73% / 24% after 800 updates, the teacher 100% / 100%);
# at 0.5: 79% / 47%, single-atom pair separation 69% against 58% on the same interventions (experiments/grounding).
TINY_W_TEACHER = 0.5
# z_T prompt feeds: (DataConfig.prompt_source, DataConfig.row_label_kinds). "label": the paper's (and the authors'
# loader's) atomic prompt of each row's FK label, only on rows where an arm has an atomic label (single, dual, hold).
ZT_PROMPTS = {"label": ("label", ATOMIC_LABEL_KINDS), "subtask": ("subtask", None)}


def forward_arg(a, keys=("variant", "dataset", "steps", "batch")) -> str:
    """Rebuild the `make_config` argument string from a parsed namespace (baseline configs add their own keys)."""
    parts = []
    for k in keys:
        v = getattr(a, k)
        if v not in ("", 0, None):
            parts.append(f"{k}={v}")
    return ",".join(parts)


def make_config(stage: str, arg: str | None) -> TrainConfig:
    a = parse_arg(arg, variant="paper", dataset="", steps=0, batch=0, recipe="", zt_prompt="label")
    if a.variant not in _INPUTS:
        raise ValueError(f"unknown variant {a.variant!r}; expected one of {sorted(_INPUTS)}")
    if a.zt_prompt not in ZT_PROMPTS:
        raise ValueError(f"zt_prompt must be one of {sorted(ZT_PROMPTS)}, got {a.zt_prompt!r}")
    prompt_source, row_kinds = ZT_PROMPTS[a.zt_prompt] if stage == "zt" else ("subtask", None)
    st = get_stage(stage)
    image_size, max_len = _INPUTS[a.variant]
    data = DataConfig(
        dataset=a.dataset or None,
        fake=not a.dataset,
        image_size=image_size,
        max_token_len=max_len,
        # z_T: vision withheld (image tokens dropped); B1 reads only the wrench, so its loader decodes no frames.
        vision=stage not in ("zt", "b1"),
        # z_T: eq. (zt) supervises the labeled arms' joints only, padded steps masked out. Every later stage trains
        # the velocity of all 32 channels and all 50 steps, padding included (openpi): the sampler integrates them
        # all, and an untrained channel drifts off the noise path and drags the real ones with it (issue 16).
        flow_mask="labeled_arms" if stage == "zt" else "all",
        mask_padded_steps=stage == "zt",
        prompt_source=prompt_source,
        row_label_kinds=row_kinds,
        # B1 regresses the predictor's future wrench increments: the loader must yield that many samples.
        future_samples=get_force_variant(a.variant).predictor_steps if stage == "b1" else 0,
    )
    cfg = TrainConfig(
        name=f"{stage}_{a.variant}",
        stage=stage,
        model_variant=a.variant,
        data=data,
        batch_size=st.batch_size,
        num_steps=ZM_STEPS_FORCE_RECIPE if (stage == "zm" and a.recipe == "force") else st.steps,
        peak_lr=st.lr_peak,
        min_lr=st.lr_min,
        warmup_steps=st.warmup_steps,
        loss=LossConfig(stage=stage),
        cf_from_frac=0.8 if stage == "zm" else None,
        stabilize_from_frac=0.9 if stage == "zm" else None,
    )
    if a.variant in _SMALL:
        batch, steps, lr, warmup, log, save = _SMALL[a.variant][stage]
        cfg = dataclasses.replace(
            cfg, batch_size=batch, num_steps=steps, peak_lr=lr, min_lr=lr / 10, warmup_steps=warmup,
            log_interval=log, save_interval=save, xla_opt_level=0 if a.variant == "tiny" else None,
        )  # fmt: skip
    if a.variant == "tiny" and stage == "zm":
        cfg = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, w_teacher=TINY_W_TEACHER))
    if a.steps:
        warmup = min(cfg.warmup_steps, max(a.steps // 10, 0))
        cfg = dataclasses.replace(
            cfg, num_steps=a.steps, warmup_steps=warmup, save_interval=min(cfg.save_interval, a.steps)
        )
    if a.batch:
        cfg = dataclasses.replace(cfg, batch_size=a.batch)
    return cfg

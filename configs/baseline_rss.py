"""Baseline: RSS adapted to pi0.5 (related-work.md section 1.2): the fine-tuned-pi0.5 recipe with 10% prompt dropout
to a null prompt in training, and two-pass guided sampling (gamma 1.25, 10 Euler steps) at evaluation.

Training: configs/baseline_pi05.py's recipe; the prompt dropout is `amc_jax.eval.baselines.prompt_dropout` with
`PROMPT_DROPOUT` (per example, whole prompt). No training or data config field applies it yet: it belongs in the
data pipeline's per-example transforms (the tokenized null prompt is fixed) or at the top of the training step.
Evaluation: `amc_jax.eval.baselines.guided_sample_actions(..., gamma=GAMMA)`. MCSI paraphrase averaging is not
reproduced.

`python -m amc_jax.train --config configs/baseline_rss.py[:tiny|small][,dataset=PATH] --workdir DIR`
"""

from __future__ import annotations

from common import make_config

from amc_jax.eval.baselines import RSS_GAMMA
from amc_jax.eval.baselines import RSS_PROMPT_DROPOUT
from amc_jax.eval.baselines import plain_flow

PROMPT_DROPOUT = RSS_PROMPT_DROPOUT
GAMMA = RSS_GAMMA
NULL_PROMPT = ""  # the task text of the null prompt (the discretized state stays in the pi0.5 prompt)


def get_config(arg: str | None = None):
    cfg = make_config("zm", arg)
    return plain_flow(cfg, name=f"baseline_rss_{cfg.model_variant}")

"""Baseline: RSS adapted to pi0.5 (related-work.md section 1.2): the fine-tuned-pi0.5 recipe with 10% prompt dropout
to a null prompt in training, and two-pass guided sampling (gamma 1.25, 10 Euler steps) at evaluation.

Training: configs/baseline_pi05.py's recipe (`route="plain"`, plain flow loss) with `data.prompt_dropout =
PROMPT_DROPOUT`: per example, in the data pipeline (`amc_jax.data.transforms`, training split only), the task text
becomes NULL_PROMPT ("") while the discretized state stays in the pi0.5 prompt. Evaluation: `guidance = GAMMA`
makes `amc_jax.eval.policy.InferencePolicy` sample with v = gamma v(prompt) + (1 - gamma) v(null prompt), the null
prompt tokenized exactly as in training (override with the eval CLI's `--set guidance=G`). MCSI paraphrase
averaging is not reproduced.

`python -m amc_jax.train --config configs/baseline_rss.py[:tiny|small][,dataset=PATH] --workdir DIR`
"""

from __future__ import annotations

import dataclasses

from common import make_config

from amc_jax.data.transforms import NULL_PROMPT as _NULL_PROMPT
from amc_jax.nn.routes import RSS_GAMMA
from amc_jax.nn.routes import RSS_PROMPT_DROPOUT
from amc_jax.training.train_config import plain_flow

PROMPT_DROPOUT = RSS_PROMPT_DROPOUT
GAMMA = RSS_GAMMA
NULL_PROMPT = _NULL_PROMPT  # the task text of the null prompt (the discretized state stays in the pi0.5 prompt)


def get_config(arg: str | None = None):
    cfg = make_config("zm", arg)
    cfg = plain_flow(cfg, name=f"baseline_rss_{cfg.model_variant}")
    data = cfg.data.replace(prompt_dropout=PROMPT_DROPOUT)
    return dataclasses.replace(cfg, route="plain", data=data, guidance=GAMMA)

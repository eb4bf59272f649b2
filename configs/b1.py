"""Stage b1: B1 force prediction (force encoder + GRU predictor).

`python -m amc_jax.train --config configs/b1.py[:tiny|small][,dataset=PATH] --workdir DIR [--set key=value ...]`
(see configs/common.py for the arguments).
"""

from __future__ import annotations

from common import make_config


def get_config(arg: str | None = None):
    return make_config("b1", arg)

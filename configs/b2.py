"""Stage b2: B2 force adaptation (action expert + force adapter, training-time RTC).

`python -m amc_jax.train --config configs/b2.py[:tiny|small][,dataset=PATH] --workdir DIR [--set key=value ...]`
(see configs/common.py for the arguments).
"""

from __future__ import annotations

from common import make_config


def get_config(arg: str | None = None):
    return make_config("b2", arg)

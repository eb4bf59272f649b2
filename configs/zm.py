"""Stage zm: z_M full observation (+ final continuation with L_cf and final stabilization).

`python -m amc_jax.train --config configs/zm.py[:tiny|small][,dataset=PATH] --workdir DIR [--set key=value ...]`
(see configs/common.py for the arguments).
"""

from __future__ import annotations

from common import make_config


def get_config(arg: str | None = None):
    return make_config("zm", arg)

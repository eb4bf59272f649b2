"""Stage zt: z_T grounding with vision withheld (paper eq. zt).

`python -m amc_jax.train --config configs/zt.py[:tiny|small][,dataset=PATH] --workdir DIR [--set key=value ...]`
(see configs/common.py for the arguments).
"""

from __future__ import annotations

from common import make_config


def get_config(arg: str | None = None):
    return make_config("zt", arg)

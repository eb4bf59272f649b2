"""Networks (linen): SigLIP, the Gemma expert mixture, the pi0.5 backbone; AMC and force routes build on these.

Public names: `get_variant`, `ModelConfig`, `Pi05`, `Observation`, `init_params`, `param_shapes`.
"""

from amc_jax.nn.config import GemmaConfig
from amc_jax.nn.config import ModelConfig
from amc_jax.nn.config import SiglipConfig
from amc_jax.nn.config import get_variant
from amc_jax.nn.pi05 import Observation
from amc_jax.nn.pi05 import Pi05
from amc_jax.nn.pi05 import fake_observation
from amc_jax.nn.pi05 import init_params
from amc_jax.nn.pi05 import num_params
from amc_jax.nn.pi05 import param_shapes

__all__ = [
    "GemmaConfig",
    "ModelConfig",
    "Observation",
    "Pi05",
    "SiglipConfig",
    "fake_observation",
    "get_variant",
    "init_params",
    "num_params",
    "param_shapes",
]

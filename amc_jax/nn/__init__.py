"""Networks (linen): SigLIP, the Gemma expert mixture, the pi0.5 backbone; AMC and force routes build on these.

Public names: `get_variant`, `ModelConfig`, `Pi05`, `Observation`, `init_params`, `param_shapes`, and the AMC
policy built on them: `AMCPolicy`, `model_from_config`, `AMCConfig`, `ForceConfig`, `Prefix`, `ForceInputs`.
"""

from amc_jax.nn.amc import AMCConfig
from amc_jax.nn.config import GemmaConfig
from amc_jax.nn.config import ModelConfig
from amc_jax.nn.config import SiglipConfig
from amc_jax.nn.config import get_variant
from amc_jax.nn.force import ForceConfig
from amc_jax.nn.pi05 import Observation
from amc_jax.nn.pi05 import Pi05
from amc_jax.nn.pi05 import fake_observation
from amc_jax.nn.pi05 import init_params
from amc_jax.nn.pi05 import num_params
from amc_jax.nn.pi05 import param_shapes
from amc_jax.nn.policy import AMCPolicy
from amc_jax.nn.policy import ForceInputs
from amc_jax.nn.policy import Prefix
from amc_jax.nn.policy import model_from_config

__all__ = [
    "AMCConfig",
    "AMCPolicy",
    "ForceConfig",
    "ForceInputs",
    "Prefix",
    "model_from_config",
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

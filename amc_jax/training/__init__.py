"""Training: stage parameter masks and schedules (`stages`), plus the train state, losses and loop (training room).

`amc_jax.training.stages` is import-light (no model code), so configs and tools can read the stage table cheaply.
"""

from amc_jax.training.stages import GROUPS
from amc_jax.training.stages import STAGES
from amc_jax.training.stages import StageConfig
from amc_jax.training.stages import count_by_group
from amc_jax.training.stages import get_stage
from amc_jax.training.stages import trainable_mask

__all__ = ["GROUPS", "STAGES", "StageConfig", "count_by_group", "get_stage", "trainable_mask"]

"""grain data pipeline: LeRobot v3.0 dataset -> normalized, tokenized, labeled training batches (WORKSPACE.md).

norm.py quantile normalization and stats; chunks.py action chunks and force-state windows; labels.py the FK label
sidecar; source.py the random-access source; image.py resize and augmentation; transforms.py the per-example
chain; spec.py the batch layout; loader.py DataConfig, make_dataset, to_global.
"""

from amc_jax.data.chunks import to_absolute
from amc_jax.data.loader import DataConfig
from amc_jax.data.loader import make_dataset
from amc_jax.data.loader import make_source
from amc_jax.data.loader import to_global
from amc_jax.data.norm import NormStats
from amc_jax.data.norm import compute_norm_stats
from amc_jax.data.norm import normalize
from amc_jax.data.norm import unnormalize
from amc_jax.data.spec import BatchSpecError
from amc_jax.data.spec import batch_spec
from amc_jax.data.transforms import output_actions

__all__ = [
    "BatchSpecError",
    "DataConfig",
    "NormStats",
    "batch_spec",
    "compute_norm_stats",
    "make_dataset",
    "make_source",
    "normalize",
    "output_actions",
    "to_absolute",
    "to_global",
    "unnormalize",
]

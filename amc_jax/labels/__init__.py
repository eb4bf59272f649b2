"""FK-derived horizon labels (SPEC section 2) and their sidecar; CLI: `python -m amc_jax.labels`.

Kind codes (WORKSPACE): 0 none/rejected, 1 single, 2 dual, 3 drop (Top-5 mixture), 4 hold.
`Labeler` (MJX FK + gate) is imported lazily, so reading a sidecar needs neither mujoco nor MJX.
"""

from amc_jax.labels.gate import KIND_DROP
from amc_jax.labels.gate import KIND_DUAL
from amc_jax.labels.gate import KIND_HOLD
from amc_jax.labels.gate import KIND_NAMES
from amc_jax.labels.gate import KIND_NONE
from amc_jax.labels.gate import KIND_SINGLE
from amc_jax.labels.gate import HorizonLabels
from amc_jax.labels.gate import LabelConfig
from amc_jax.labels.gate import block_scores
from amc_jax.labels.gate import displacement
from amc_jax.labels.gate import gate
from amc_jax.labels.gate import label_poses
from amc_jax.labels.sidecar import load_sidecar
from amc_jax.labels.sidecar import load_sidecar_meta

__all__ = [
    "KIND_DROP",
    "KIND_DUAL",
    "KIND_HOLD",
    "KIND_NAMES",
    "KIND_NONE",
    "KIND_SINGLE",
    "HorizonLabels",
    "LabelConfig",
    "Labeler",
    "block_scores",
    "displacement",
    "gate",
    "label_poses",
    "load_sidecar",
    "load_sidecar_meta",
]


def __getattr__(name):
    if name == "Labeler":
        from amc_jax.labels.labeler import Labeler

        return Labeler
    raise AttributeError(f"module 'amc_jax.labels' has no attribute {name!r}")

"""FK-derived horizon labels (SPEC section 2) and their sidecar; CLI: `python -m amc_jax.labels`.

Kind codes: `amc_jax.conventions.LabelKind` (0 none/rejected, 1 single, 2 dual, 3 drop (Top-5 mixture), 4 hold).
`Labeler` (MJX FK + gate) is imported lazily, so reading a sidecar needs neither mujoco nor MJX.
"""

from amc_jax.labels.gate import HorizonLabels
from amc_jax.labels.gate import LabelConfig
from amc_jax.labels.gate import block_scores
from amc_jax.labels.gate import displacement
from amc_jax.labels.gate import gate
from amc_jax.labels.gate import label_poses
from amc_jax.labels.sidecar import load_sidecar
from amc_jax.labels.sidecar import load_sidecar_meta

__all__ = [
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

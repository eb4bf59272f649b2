"""LeRobot v3.0 dataset format on the ground floor: layout and schema, writer, reader, episode selection.

pyarrow and PyAV only, and nothing else from amc_jax: `sim` writes through this package, `data`, `labels`, `eval`
and `planner` read through it. Layout: `format.py`; mp4 side: `video.py`.
"""

from amc_jax.lerobot.format import AMC_CAMERAS
from amc_jax.lerobot.format import AMC_FEATURES
from amc_jax.lerobot.format import CODEBASE_VERSION
from amc_jax.lerobot.format import DatasetFormatError
from amc_jax.lerobot.format import EpisodeData
from amc_jax.lerobot.format import infer_features
from amc_jax.lerobot.reader import LeRobotDataset
from amc_jax.lerobot.reader import episode_family
from amc_jax.lerobot.reader import select_episodes
from amc_jax.lerobot.writer import DatasetWriter
from amc_jax.lerobot.writer import write_dataset

__all__ = [
    "AMC_CAMERAS",
    "AMC_FEATURES",
    "CODEBASE_VERSION",
    "DatasetFormatError",
    "DatasetWriter",
    "EpisodeData",
    "LeRobotDataset",
    "episode_family",
    "infer_features",
    "select_episodes",
    "write_dataset",
]

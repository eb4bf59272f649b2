"""LeRobot v3.0 dataset format: writer and reader (pyarrow and PyAV only; imports nothing else from amc_jax)."""

from amc_jax.lerobot.writer import AMC_CAMERAS
from amc_jax.lerobot.writer import AMC_FEATURES
from amc_jax.lerobot.writer import CODEBASE_VERSION
from amc_jax.lerobot.writer import DatasetFormatError
from amc_jax.lerobot.writer import DatasetWriter
from amc_jax.lerobot.writer import EpisodeData
from amc_jax.lerobot.writer import LeRobotDataset
from amc_jax.lerobot.writer import write_dataset

__all__ = [
    "AMC_CAMERAS",
    "AMC_FEATURES",
    "CODEBASE_VERSION",
    "DatasetFormatError",
    "DatasetWriter",
    "EpisodeData",
    "LeRobotDataset",
    "write_dataset",
]

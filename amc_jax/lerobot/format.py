"""LeRobot v3.0 dataset format: the folder layout, the feature schema, the AMC feature set and the format error.

Layout written (and expected on read), as LeRobot v3.0 defines it:

    meta/info.json                     codebase_version "v3.0", fps, features {key: {dtype, shape, names}},
                                       data_path / video_path templates, totals, splits {"train": "0:40", ...}
    meta/stats.json                    per feature: min, max, mean, std, count, q01, q10, q50, q90, q99 (train split)
    meta/tasks.parquet                 task text (pandas index "task") -> task_index
    meta/subtasks.parquet              subtask text (index "subtask") -> subtask_index   (AMC extension, optional)
    meta/episodes/chunk-000/file-000.parquet   per episode: episode_index, tasks, length, data/chunk_index,
                                       data/file_index, dataset_from_index, dataset_to_index (global frame index,
                                       stop exclusive), videos/{key}/{chunk_index,file_index,from_timestamp,
                                       to_timestamp}, meta/episodes/{chunk_index,file_index}, split (AMC)
    data/chunk-000/file-000.parquet    one row per frame: features + timestamp, frame_index, episode_index, index,
                                       task_index (+ subtask_index); dtype "image" features are struct<bytes, path>
                                       PNG cells; dtype "video" features live in
    videos/{key}/chunk-000/file-000.mp4   episodes concatenated; a frame is found by timestamp
                                       (episode from_timestamp + frame timestamp), as LeRobot does.

AMC features (WORKSPACE "Dataset"): observation.state (16), action (32), observation.images.{base,left_wrist,
right_wrist}, observation.wrench (4, 2, 6) = four 120 Hz samples per 30 Hz frame, arm axis [right, left],
task_index, subtask_index (another robot: its own state width, actions padded to 32). A dataset from a user may lack
some of them: `LeRobotDataset.missing_amc_features()` says which, marking the optional ones, and
`image_keys={"base": "observation.images.top", ...}` renames cameras.

`writer.py` writes this layout, `reader.py` reads it (and selects episodes), `video.py` holds the mp4 side. The
package imports nothing else from amc_jax, so every room may read or write datasets through it.

Axis legend: T frames of one episode, H, W image height and width.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

CODEBASE_VERSION = "v3.0"
DEFAULT_CHUNK_SIZE = 1000
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
SUBTASKS_PATH = "meta/subtasks.parquet"

INDEX_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
VISUAL_DTYPES = ("image", "video")
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)

# What the AMC training pipeline reads (WORKSPACE "Dataset"), in the built-in robot's shapes; another robot's state and
# action widths are its own (`LeRobotDataset.missing_amc_features` judges a dataset by its own state width).
AMC_FEATURES = {
    "observation.state": (16,),
    "action": (32,),
    "observation.images.base": None,
    "observation.images.left_wrist": None,
    "observation.images.right_wrist": None,
    "observation.wrench": (4, 2, 6),
    "subtask_index": (1,),
}
MAX_ACTION_DIM = 32  # the pi0.5 action interface: the state's columns, padded up to this width
# Features the pipeline reads when present and does without otherwise: what it does without each.
_CAMERA_OPTIONAL = "map another camera to the slot with data.camera_map, or declare it absent (None)"
AMC_OPTIONAL = {
    "observation.images.base": _CAMERA_OPTIONAL,
    "observation.images.left_wrist": _CAMERA_OPTIONAL,
    "observation.images.right_wrist": _CAMERA_OPTIONAL,
    "observation.wrench": "without it z_T and z_M train with the force route off; B1 and B2 need it",
    "subtask_index": "without it a frame's prompt is its episode task",
}
AMC_CAMERAS = {
    "base": "observation.images.base",
    "left_wrist": "observation.images.left_wrist",
    "right_wrist": "observation.images.right_wrist",
}


class DatasetFormatError(ValueError):
    """The folder is not a readable LeRobot v3.0 dataset; the message says what is wrong and where."""


@dataclasses.dataclass
class EpisodeData:
    """One recorded episode: per-frame arrays (T, ...) keyed by feature name, its task, per-frame subtasks."""

    frames: dict[str, np.ndarray]
    task: str
    subtasks: Sequence[str] | None = None
    split: str = "train"
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)  # extra JSON-able episode columns

    @property
    def length(self) -> int:
        lengths = {k: len(v) for k, v in self.frames.items()}
        if not lengths:
            raise ValueError("episode has no frames")
        if len(set(lengths.values())) != 1:
            raise ValueError(f"episode features have different lengths: {lengths}")
        return next(iter(lengths.values()))


def is_visual(arr: np.ndarray) -> bool:
    """uint8 (T, H, W, 3) frames: stored as an image or video feature, not as numbers."""
    return arr.dtype == np.uint8 and arr.ndim == 4 and arr.shape[-1] == 3


def infer_features(ep: EpisodeData, image_mode: str, names: dict[str, Any] | None = None) -> dict[str, dict]:
    """LeRobot feature specs for the arrays of one episode (numeric: float32/int64/bool; uint8 (T,H,W,3): visual)."""
    names = names or {}
    feats = {}
    for key, arr in ep.frames.items():
        arr = np.asarray(arr)
        if key in INDEX_FEATURES or key == "subtask_index":
            raise ValueError(f"feature name {key!r} is reserved (the writer fills it)")
        if is_visual(arr):
            feats[key] = {
                "dtype": "image" if image_mode == "png" else "video",
                "shape": [int(arr.shape[1]), int(arr.shape[2]), 3],
                "names": ["height", "width", "channels"],
            }
            continue
        if arr.dtype.kind == "f":
            dtype = "float32"
        elif arr.dtype.kind in "iu":
            dtype = "int64"
        elif arr.dtype.kind == "b":
            dtype = "bool"
        else:
            raise ValueError(f"feature {key!r}: unsupported dtype {arr.dtype} (numeric, bool or uint8 images)")
        shape = [int(s) for s in arr.shape[1:]] or [1]
        feats[key] = {"dtype": dtype, "shape": shape, "names": names.get(key)}
    return feats

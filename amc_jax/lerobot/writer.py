"""LeRobot dataset v3.0 writer and reader with pyarrow and PyAV only (no lerobot, no torch, no pandas).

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
task_index, subtask_index. A dataset from a user may lack some of them: `LeRobotDataset.missing_amc_features()`
says which, and `image_keys={"base": "observation.images.top", ...}` renames cameras.

Axis legend: N frames, T frames of one episode, H, W image height and width.
"""

from __future__ import annotations

import bisect
import collections
import dataclasses
import io
import json
import os
import re
import shutil
import threading
from collections.abc import Iterable
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration to stderr otherwise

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

# What the AMC training pipeline reads (WORKSPACE "Dataset").
AMC_FEATURES = {
    "observation.state": (16,),
    "action": (32,),
    "observation.images.base": None,
    "observation.images.left_wrist": None,
    "observation.images.right_wrist": None,
    "observation.wrench": (4, 2, 6),
    "subtask_index": (1,),
}
AMC_CAMERAS = {
    "base": "observation.images.base",
    "left_wrist": "observation.images.left_wrist",
    "right_wrist": "observation.images.right_wrist",
}
VIDEO_CODECS = {"libsvtav1": "av1", "av1": "av1", "libx264": "h264", "h264": "h264"}


class DatasetFormatError(ValueError):
    """The folder is not a readable LeRobot v3.0 dataset; the message says what is wrong and where."""


# ============================================================================ writing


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


def _is_visual(arr: np.ndarray) -> bool:
    return arr.dtype == np.uint8 and arr.ndim == 4 and arr.shape[-1] == 3


def infer_features(ep: EpisodeData, image_mode: str, names: dict[str, Any] | None = None) -> dict[str, dict]:
    """LeRobot feature specs for the arrays of one episode (numeric: float32/int64/bool; uint8 (T,H,W,3): visual)."""
    names = names or {}
    feats = {}
    for key, arr in ep.frames.items():
        arr = np.asarray(arr)
        if key in INDEX_FEATURES or key == "subtask_index":
            raise ValueError(f"feature name {key!r} is reserved (the writer fills it)")
        if _is_visual(arr):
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


def _arrow_numeric(arr: np.ndarray, shape: Sequence[int], dtype: str) -> pa.Array:
    np_dtype = {"float32": np.float32, "float64": np.float64, "int64": np.int64, "bool": np.bool_}[dtype]
    arr = np.ascontiguousarray(arr, dtype=np_dtype)
    n = arr.shape[0]
    if list(shape) == [1]:
        return pa.array(arr.reshape(n))
    out = pa.array(arr.reshape(-1))
    for d in reversed(list(shape)):  # innermost first: nested fixed-size lists with the feature shape
        out = pa.FixedSizeListArray.from_arrays(out, int(d))
    return out


def _png_bytes(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img, dtype=np.uint8)).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _pandas_index_metadata(index_name: str, value_name: str) -> bytes:
    """Schema metadata that makes pandas.read_parquet restore `index_name` as the index (how LeRobot reads tasks)."""
    meta = {
        "index_columns": [index_name],
        "column_indexes": [
            {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object", "metadata": None}
        ],
        "columns": [
            {"name": value_name, "field_name": value_name, "pandas_type": "int64", "numpy_type": "int64"},
            {"name": index_name, "field_name": index_name, "pandas_type": "unicode", "numpy_type": "object"},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    for c in meta["columns"]:
        c["metadata"] = None
    return json.dumps(meta).encode()


def _write_index_table(path: Path, texts: list[str], index_name: str, value_name: str) -> None:
    table = pa.table({value_name: pa.array(range(len(texts)), pa.int64()), index_name: pa.array(texts, pa.string())})
    table = table.replace_schema_metadata({b"pandas": _pandas_index_metadata(index_name, value_name)})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


class _VideoFile:
    """One open mp4 of one camera; episodes are appended and addressed by timestamp."""

    def __init__(self, path: Path, fps: int, height: int, width: int, codec: str, crf: int, gop: int):
        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.container = av.open(str(path), mode="w")
        self.stream = self.container.add_stream(codec, rate=fps)
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, "yuv420p"
        opts = {"g": str(gop), "crf": str(crf)}
        if codec in ("libsvtav1", "av1"):
            opts["preset"] = "12"
        self.stream.options = opts
        self.frames = 0
        self.fps = fps

    def add(self, images: np.ndarray) -> tuple[float, float]:
        import av

        start = self.frames
        for img in images:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img, dtype=np.uint8), format="rgb24")
            frame.pts = self.frames
            for packet in self.stream.encode(frame):
                self.container.mux(packet)
            self.frames += 1
        return start / self.fps, self.frames / self.fps

    def size_mb(self) -> float:
        return self.path.stat().st_size / 2**20 if self.path.exists() else 0.0

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def _file_location(counter: int, chunks_size: int) -> tuple[int, int]:
    return counter // chunks_size, counter % chunks_size


class DatasetWriter:
    """Incremental LeRobot v3.0 writer: `add_episode(EpisodeData)` per episode, then `finalize()`.

    Episodes must arrive grouped by split (all train, then all ood) because info.json stores splits as episode
    ranges. image_mode "video" encodes cameras to mp4 (AV1 via SVT-AV1 by default, or "libx264"); "png" stores PNG
    bytes in the data parquet (bit-exact).
    """

    def __init__(
        self,
        root: str | Path,
        *,
        fps: int = 30,
        image_mode: str = "video",
        features: dict[str, dict] | None = None,
        feature_names: dict[str, Any] | None = None,
        robot_type: str | None = "amc_dual_arm",
        video_codec: str = "libsvtav1",
        crf: int = 30,
        gop: int = 2,
        chunks_size: int = DEFAULT_CHUNK_SIZE,
        data_files_size_in_mb: float = DEFAULT_DATA_FILE_SIZE_IN_MB,
        video_files_size_in_mb: float = DEFAULT_VIDEO_FILE_SIZE_IN_MB,
        stats_split: str = "train",
        extra_info: dict[str, Any] | None = None,
        overwrite: bool = False,
    ):
        if image_mode not in ("png", "video"):
            raise ValueError(f"image_mode must be 'png' or 'video', got {image_mode!r}")
        if video_codec not in VIDEO_CODECS:
            raise ValueError(f"video_codec must be one of {sorted(VIDEO_CODECS)}, got {video_codec!r}")
        self.root = Path(root)
        if self.root.exists() and any(self.root.iterdir()):
            if not overwrite:
                raise FileExistsError(f"{self.root} exists and is not empty (pass overwrite=True to replace it)")
            shutil.rmtree(self.root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.fps = int(fps)
        self.image_mode = image_mode
        self.features = features
        self.feature_names = feature_names or {}
        self.robot_type = robot_type
        self.video_codec, self.crf, self.gop = video_codec, int(crf), int(gop)
        self.chunks_size = int(chunks_size)
        self.data_mb, self.video_mb = float(data_files_size_in_mb), float(video_files_size_in_mb)
        self.stats_split = stats_split
        self.extra_info = extra_info or {}
        self.tasks: dict[str, int] = {}
        self.subtasks: dict[str, int] = {}
        self.episodes: list[dict] = []
        self.splits: list[str] = []
        self.num_frames = 0
        self._data_counter = 0
        self._data_writer: pq.ParquetWriter | None = None
        self._data_path: Path | None = None
        self._video_counter: dict[str, int] = {}
        self._videos: dict[str, _VideoFile] = {}
        self._stats_rows: dict[str, list[np.ndarray]] = collections.defaultdict(list)
        self._stats_images: dict[str, list[np.ndarray]] = collections.defaultdict(list)
        self._use_subtasks: bool | None = None
        self._finalized = False

    # ---------------------------------------------------------------- per episode
    def add_episode(self, ep: EpisodeData) -> int:
        if self._finalized:
            raise RuntimeError("DatasetWriter.add_episode after finalize()")
        n = ep.length
        if self.features is None:
            self.features = infer_features(ep, self.image_mode, self.feature_names)
        missing = set(self.features) - set(ep.frames)
        extra = set(ep.frames) - set(self.features)
        if missing or extra:
            raise ValueError(
                f"episode features differ from the dataset's: missing {sorted(missing)}, extra {sorted(extra)}"
            )
        if self._use_subtasks is None:
            self._use_subtasks = ep.subtasks is not None
        if (ep.subtasks is not None) != self._use_subtasks:
            raise ValueError("either every episode carries per-frame subtasks or none does")
        if ep.subtasks is not None and len(ep.subtasks) != n:
            raise ValueError(f"subtasks has {len(ep.subtasks)} entries for {n} frames")
        if self.splits and ep.split != self.splits[-1] and ep.split in self.splits:
            raise ValueError(
                f"episode of split {ep.split!r} after {self.splits[-1]!r}: write episodes grouped by split "
                "(info.json stores each split as one episode range)"
            )
        if not self.splits or ep.split != self.splits[-1]:
            self.splits.append(ep.split)

        ep_index = len(self.episodes)
        start = self.num_frames
        task_index = self.tasks.setdefault(ep.task, len(self.tasks))
        cols: dict[str, pa.Array] = {}
        record: dict[str, Any] = {"episode_index": ep_index, "tasks": [ep.task], "length": n}
        for key, spec in self.features.items():
            arr = np.asarray(ep.frames[key])
            if spec["dtype"] in VISUAL_DTYPES:
                if arr.shape[1:] != tuple(spec["shape"]):
                    raise ValueError(f"{key}: frames of shape {arr.shape[1:]}, dataset has {spec['shape']}")
                if spec["dtype"] == "image":
                    cols[key] = pa.StructArray.from_arrays(
                        [pa.array([_png_bytes(im) for im in arr], pa.binary()), pa.array([None] * n, pa.string())],
                        names=["bytes", "path"],
                    )
                else:
                    record.update(self._add_video(key, arr))
                if ep.split == self.stats_split:
                    self._stats_images[key].append(arr[:: max(1, n // 10)])
                continue
            want = tuple(spec["shape"])
            got = arr.shape[1:] or (1,)
            if got != want:
                raise ValueError(f"{key}: frames of shape {got}, dataset has {want}")
            cols[key] = _arrow_numeric(arr, want, spec["dtype"])
            if ep.split == self.stats_split:
                self._stats_rows[key].append(arr.reshape(n, *want).astype(np.float64))
        frame_index = np.arange(n, dtype=np.int64)
        cols["timestamp"] = pa.array((frame_index / self.fps).astype(np.float32))
        cols["frame_index"] = pa.array(frame_index)
        cols["episode_index"] = pa.array(np.full(n, ep_index, np.int64))
        cols["index"] = pa.array(start + frame_index)
        cols["task_index"] = pa.array(np.full(n, task_index, np.int64))
        if ep.subtasks is not None:
            cols["subtask_index"] = pa.array(
                np.array([self.subtasks.setdefault(s, len(self.subtasks)) for s in ep.subtasks], np.int64)
            )
        if ep.split == self.stats_split:
            for key in ("timestamp", "frame_index", "episode_index", "index", "task_index", "subtask_index"):
                if key in cols:
                    self._stats_rows[key].append(cols[key].to_numpy().astype(np.float64)[:, None])
        chunk, file = self._write_data(pa.table(cols))
        record.update(
            {
                "data/chunk_index": chunk,
                "data/file_index": file,
                "dataset_from_index": start,
                "dataset_to_index": start + n,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
                "split": ep.split,
            }
        )
        for k, v in ep.meta.items():
            if k in record:
                raise ValueError(f"episode meta key {k!r} collides with a LeRobot episode column")
            record[k] = v if isinstance(v, (str, int, float, bool)) or v is None else json.dumps(v)
        self.episodes.append(record)
        self.num_frames += n
        return ep_index

    def _write_data(self, table: pa.Table) -> tuple[int, int]:
        if self._data_writer is not None and self._data_path.stat().st_size / 2**20 >= self.data_mb:
            self._data_writer.close()
            self._data_writer = None
            self._data_counter += 1
        chunk, file = _file_location(self._data_counter, self.chunks_size)
        if self._data_writer is None:
            self._data_path = self.root / DATA_PATH.format(chunk_index=chunk, file_index=file)
            self._data_path.parent.mkdir(parents=True, exist_ok=True)
            self._data_writer = pq.ParquetWriter(self._data_path, table.schema)
        elif table.schema != self._data_writer.schema:
            table = table.cast(self._data_writer.schema)
        self._data_writer.write_table(table)
        return chunk, file

    def _add_video(self, key: str, images: np.ndarray) -> dict[str, Any]:
        vf = self._videos.get(key)
        if vf is not None and vf.size_mb() >= self.video_mb:
            vf.close()
            vf = None
            self._video_counter[key] += 1
        counter = self._video_counter.setdefault(key, 0)
        chunk, file = _file_location(counter, self.chunks_size)
        if vf is None:
            path = self.root / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
            h, w = images.shape[1:3]
            if h % 2 or w % 2:
                raise ValueError(f"{key}: video frames need even height and width (yuv420p), got {h}x{w}; use png")
            vf = self._videos[key] = _VideoFile(path, self.fps, h, w, self.video_codec, self.crf, self.gop)
        t0, t1 = vf.add(images)
        return {
            f"videos/{key}/chunk_index": chunk,
            f"videos/{key}/file_index": file,
            f"videos/{key}/from_timestamp": t0,
            f"videos/{key}/to_timestamp": t1,
        }

    # ---------------------------------------------------------------- closing
    def finalize(self) -> Path:
        if self._finalized:
            return self.root
        if not self.episodes:
            raise ValueError("DatasetWriter.finalize: no episodes were added")
        self._finalized = True
        if self._data_writer is not None:
            self._data_writer.close()
        for vf in self._videos.values():
            vf.close()
        for spec in self.features.values():
            if spec["dtype"] == "video":
                spec["info"] = {
                    "video.height": spec["shape"][0],
                    "video.width": spec["shape"][1],
                    "video.codec": VIDEO_CODECS[self.video_codec],
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": False,
                    "video.fps": self.fps,
                    "video.channels": 3,
                    "has_audio": False,
                }
        self._write_episodes()
        _write_index_table(self.root / TASKS_PATH, list(self.tasks), "task", "task_index")
        if self._use_subtasks:
            _write_index_table(self.root / SUBTASKS_PATH, list(self.subtasks), "subtask", "subtask_index")
        self._write_info()
        self._write_stats()
        return self.root

    def _write_episodes(self) -> None:
        keys: list[str] = []
        for rec in self.episodes:
            keys += [k for k in rec if k not in keys]
        cols = {}
        for k in keys:
            vals = [rec.get(k) for rec in self.episodes]
            cols[k] = pa.array(vals, pa.list_(pa.string())) if k == "tasks" else pa.array(vals)
        path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(cols), path)

    def _write_info(self) -> None:
        features = dict(self.features)
        for key in INDEX_FEATURES:
            features[key] = {"dtype": "float32" if key == "timestamp" else "int64", "shape": [1], "names": None}
        if self._use_subtasks:
            features["subtask_index"] = {"dtype": "int64", "shape": [1], "names": None}
        splits = {}
        for name in self.splits:
            idx = [i for i, r in enumerate(self.episodes) if r["split"] == name]
            splits[name] = f"{idx[0]}:{idx[-1] + 1}"
        has_video = any(s["dtype"] == "video" for s in self.features.values())
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(self.episodes),
            "total_frames": self.num_frames,
            "total_tasks": len(self.tasks),
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": self.data_mb,
            "video_files_size_in_mb": self.video_mb,
            "fps": self.fps,
            "splits": splits,
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if has_video else None,
            "features": features,
        }
        info.update(self.extra_info)
        (self.root / INFO_PATH).write_text(json.dumps(info, indent=4) + "\n")

    def _write_stats(self) -> None:
        stats = {}
        for key, rows in self._stats_rows.items():
            x = np.concatenate(rows, axis=0)
            stats[key] = _summary(x, axis=0)
        for key, frames in self._stats_images.items():
            x = np.concatenate(frames, axis=0).astype(np.float64) / 255.0  # (n, H, W, 3) -> per channel (3, 1, 1)
            x = x.reshape(-1, 3)
            stats[key] = {
                k: np.asarray(v).reshape(3, 1, 1).tolist() if k != "count" else v for k, v in _summary(x, 0).items()
            }
        (self.root / STATS_PATH).write_text(json.dumps(stats) + "\n")

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.finalize()
        else:  # leave no half-written encoders behind
            if self._data_writer is not None:
                self._data_writer.close()
            for vf in self._videos.values():
                try:
                    vf.close()
                except Exception:
                    pass


def _summary(x: np.ndarray, axis: int) -> dict[str, Any]:
    out = {
        "min": x.min(axis).tolist(),
        "max": x.max(axis).tolist(),
        "mean": x.mean(axis).tolist(),
        "std": x.std(axis).tolist(),
        "count": [int(x.shape[axis])],
    }
    qs = np.quantile(x, QUANTILES, axis=axis)
    for q, v in zip(QUANTILES, qs):
        out[f"q{round(q * 100):02d}"] = v.tolist()
    return out


def write_dataset(
    root: str | Path, episodes: Iterable[EpisodeData], fps: int = 30, image_mode: str = "png", **kwargs
) -> Path:
    """Write all `episodes` (grouped by split) as one LeRobot v3.0 dataset at root; returns root."""
    with DatasetWriter(root, fps=fps, image_mode=image_mode, **kwargs) as w:
        for ep in episodes:
            w.add_episode(ep)
    return Path(root)


# ============================================================================ reading


def _flatten_to_numpy(col: pa.ChunkedArray | pa.Array, n: int, shape: Sequence[int], key: str) -> np.ndarray:
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if isinstance(arr, pa.ExtensionArray):  # e.g. Hugging Face Array2D/3D
        arr = arr.storage
    while pa.types.is_list(arr.type) or pa.types.is_fixed_size_list(arr.type) or pa.types.is_large_list(arr.type):
        arr = arr.flatten()
        if isinstance(arr, pa.ExtensionArray):
            arr = arr.storage
    values = arr.to_numpy(zero_copy_only=False)
    size = int(np.prod(shape))
    if values.size != n * size:
        raise DatasetFormatError(f"column {key!r}: {values.size} values for {n} frames of shape {tuple(shape)}")
    return values.reshape(n, *shape)


def _index_table_texts(path: Path, value_name: str, index_name: str) -> list[str]:
    table = pq.read_table(path)
    names = table.column_names
    text_col = None
    if index_name in names:
        text_col = index_name
    else:
        meta = table.schema.metadata or {}
        if b"pandas" in meta:
            idx = json.loads(meta[b"pandas"]).get("index_columns", [])
            text_col = next((c for c in idx if isinstance(c, str) and c in names), None)
        if text_col is None and "__index_level_0__" in names:
            text_col = "__index_level_0__"
    if text_col is None or value_name not in names:
        raise DatasetFormatError(f"{path}: expected columns {index_name!r} (or a pandas index) and {value_name!r}")
    pairs = {int(i): str(t) for i, t in zip(table.column(value_name).to_pylist(), table.column(text_col).to_pylist())}
    if sorted(pairs) != list(range(len(pairs))):
        raise DatasetFormatError(f"{path}: {value_name} must be 0..{len(pairs) - 1}, got {sorted(pairs)[:10]}...")
    return [pairs[i] for i in range(len(pairs))]


def _parse_splits(splits: dict[str, str], num_episodes: int) -> dict[int, str]:
    out = {}
    for name, rng in (splits or {}).items():
        m = re.fullmatch(r"\s*(\d+)\s*:\s*(\d+)\s*", str(rng))
        if not m:
            continue
        for e in range(int(m.group(1)), min(int(m.group(2)), num_episodes)):
            out[e] = name
    return out


class _VideoDecoder:
    """Random access into one mp4 by timestamp, as LeRobot's PyAV backend does: seek to the keyframe at or before
    the first query, decode forward, keep the frame nearest each query and check it lies within tolerance."""

    def __init__(self, path: Path, tolerance_s: float):
        import av

        self.path = path
        self.container = av.open(str(path))
        self.stream = self.container.streams.video[0]
        self.stream.thread_type = "AUTO"
        self.tolerance_s = tolerance_s

    def frames_at(self, timestamps: np.ndarray) -> np.ndarray:
        ts = np.asarray(timestamps, dtype=np.float64)
        first, last = float(ts.min()), float(ts.max())
        tb = float(self.stream.time_base)
        self.container.seek(max(0, int(first / tb) - 1), stream=self.stream, backward=True, any_frame=False)
        got_t, got_img = [], []
        for frame in self.container.decode(self.stream):
            t = float(frame.pts * tb)
            if t < first - self.tolerance_s:
                continue
            got_t.append(t)
            got_img.append(frame.to_ndarray(format="rgb24"))
            if t >= last - 1e-9:
                break
        if not got_t:
            raise DatasetFormatError(f"{self.path}: no frame decoded near t = {first:.4f} s")
        got_t = np.asarray(got_t)
        nearest = np.abs(got_t[None, :] - ts[:, None]).argmin(axis=1)
        err = np.abs(got_t[nearest] - ts)
        if err.max() > self.tolerance_s:
            i = int(err.argmax())
            raise DatasetFormatError(
                f"{self.path}: query t = {ts[i]:.4f} s, nearest decoded frame at {got_t[nearest[i]]:.4f} s"
                f" (tolerance {self.tolerance_s:.4f} s): timestamps and video disagree"
            )
        return np.stack([got_img[j] for j in nearest])

    def close(self) -> None:
        self.container.close()


class LeRobotDataset:
    """Read-only LeRobot v3.0 dataset with random access by global frame index; numpy only, no torch.

    image_keys: None (every image/video feature under its own key), a list of feature keys, or a dict
    {alias: feature key} that renames cameras (e.g. {"base": "observation.images.top"}); `frame()` and `images()`
    then accept and return the aliases.
    """

    def __init__(self, root: str | Path, *, image_keys: Sequence[str] | dict[str, str] | None = None, tolerance_s=None):
        self.root = Path(root)
        info_path = self.root / INFO_PATH
        if not info_path.exists():
            raise DatasetFormatError(f"{self.root}: not a LeRobot dataset ({INFO_PATH} is missing)")
        self.info: dict = json.loads(info_path.read_text())
        version = str(self.info.get("codebase_version", ""))
        if not version.startswith("v3"):
            raise DatasetFormatError(
                f"{info_path}: codebase_version {version!r}; only LeRobot v3.x datasets are read (convert v2.x with "
                "lerobot's convert_dataset_v21_to_v30)"
            )
        for k in ("fps", "features", "data_path", "total_episodes", "total_frames"):
            if k not in self.info:
                raise DatasetFormatError(f"{info_path}: required key {k!r} is missing")
        self.fps = int(self.info["fps"])
        self.features: dict[str, dict] = self.info["features"]
        for key, spec in self.features.items():
            if "dtype" not in spec or "shape" not in spec:
                raise DatasetFormatError(f"{info_path}: feature {key!r} needs 'dtype' and 'shape'")
        self.tolerance_s = float(tolerance_s) if tolerance_s is not None else 0.5 / self.fps

        self._load_episodes()
        self._load_data()
        self._load_texts()
        visual = [k for k, s in self.features.items() if s["dtype"] in VISUAL_DTYPES]
        if image_keys is None:
            self.image_keys = {k: k for k in visual}
        else:
            mapping = dict(image_keys) if isinstance(image_keys, dict) else {k: k for k in image_keys}
            bad = [v for v in mapping.values() if v not in visual]
            if bad:
                raise KeyError(f"image keys {bad} are not image/video features of {self.root}; it has {visual}")
            self.image_keys = mapping
        self._decoders: dict[Path, _VideoDecoder] = {}
        self._lock = threading.Lock()
        self.stats = json.loads((self.root / STATS_PATH).read_text()) if (self.root / STATS_PATH).exists() else None

    # ---------------------------------------------------------------- loading
    def _load_episodes(self) -> None:
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetFormatError(f"{self.root}: no episode metadata (meta/episodes/chunk-*/file-*.parquet)")
        tables = [pq.read_table(f) for f in files]
        cols = sorted(set().union(*[t.column_names for t in tables]))
        rows: list[dict] = []
        for t in tables:
            d = t.to_pydict()
            for i in range(t.num_rows):
                rows.append({c: (d[c][i] if c in d else None) for c in cols if not c.startswith("stats/")})
        need = ("episode_index", "dataset_from_index", "dataset_to_index", "data/chunk_index", "data/file_index")
        for k in need:
            if k not in cols:
                raise DatasetFormatError(f"{self.root}/meta/episodes: column {k!r} is missing")
        rows.sort(key=lambda r: r["episode_index"])
        self._episodes = rows
        self.num_episodes = len(rows)
        self._from = np.array([r["dataset_from_index"] for r in rows], dtype=np.int64)
        self._to = np.array([r["dataset_to_index"] for r in rows], dtype=np.int64)
        if self.num_episodes != int(self.info["total_episodes"]):
            raise DatasetFormatError(
                f"{self.root}: info.json says {self.info['total_episodes']} episodes, meta/episodes has {len(rows)}"
            )
        self._split_of = _parse_splits(self.info.get("splits", {}), self.num_episodes)

    def _load_data(self) -> None:
        locs = sorted({(int(r["data/chunk_index"]), int(r["data/file_index"])) for r in self._episodes})
        self._data_files = []
        for chunk, file in locs:
            path = self.root / self.info["data_path"].format(chunk_index=chunk, file_index=file)
            if not path.exists():
                raise DatasetFormatError(f"{self.root}: data file {path.relative_to(self.root)} is missing")
            self._data_files.append(path)
        table = self._read_table()
        self.num_frames = table.num_rows
        if self.num_frames != int(self.info["total_frames"]):
            raise DatasetFormatError(
                f"{self.root}: info.json says {self.info['total_frames']} frames, the data files hold {self.num_frames}"
            )
        self._table = table
        self._numeric: dict[str, np.ndarray] = {}
        for key, spec in self.features.items():
            if spec["dtype"] == "video":
                continue
            if key not in table.column_names:
                raise DatasetFormatError(f"{self.root}: feature {key!r} is declared in info.json but not in the data")
            if spec["dtype"] == "image":
                continue
            if spec["dtype"] == "string":
                self._numeric[key] = np.asarray(table.column(key).to_pylist(), dtype=object)
                continue
            shape = [int(s) for s in spec["shape"]]
            col = _flatten_to_numpy(table.column(key), self.num_frames, shape, key)
            self._numeric[key] = col.reshape(self.num_frames) if shape == [1] else col  # LeRobot: (1,) is a scalar

    def _read_table(self) -> pa.Table:
        """All data files as one table ordered by global frame index (memory-mapped, image bytes stay on disk)."""
        tables = [pq.read_table(path, memory_map=True) for path in self._data_files]
        table = pa.concat_tables(tables, promote_options="default") if len(tables) > 1 else tables[0]
        if "index" in table.column_names:
            order = np.argsort(table.column("index").to_numpy(), kind="stable")
            if not np.array_equal(order, np.arange(len(order))):
                table = table.take(pa.array(order))
        return table

    def _load_texts(self) -> None:
        path = self.root / TASKS_PATH
        if not path.exists():
            raise DatasetFormatError(f"{self.root}: {TASKS_PATH} is missing")
        self.tasks = _index_table_texts(path, "task_index", "task")
        sub = self.root / SUBTASKS_PATH
        self.subtasks = _index_table_texts(sub, "subtask_index", "subtask") if sub.exists() else []

    # ---------------------------------------------------------------- metadata
    def __len__(self) -> int:
        return self.num_frames

    @property
    def camera_keys(self) -> list[str]:
        return list(self.image_keys)

    def missing_amc_features(self) -> list[str]:
        """AMC features (WORKSPACE "Dataset") that this dataset lacks or stores with another shape."""
        out = []
        for alias, key in AMC_CAMERAS.items():
            if alias not in self.image_keys and key not in self.image_keys.values():
                out.append(key)
        for key, shape in AMC_FEATURES.items():
            if key.startswith("observation.images."):
                continue
            spec = self.features.get(key)
            if spec is None:
                out.append(key)
            elif tuple(spec["shape"]) != shape:
                out.append(f"{key} (shape {tuple(spec['shape'])}, expected {shape})")
        return out

    def episode_bounds(self, ep: int) -> tuple[int, int]:
        """Global frame range [start, stop) of episode ep."""
        self._check_episode(ep)
        return int(self._from[ep]), int(self._to[ep])

    def episode_of(self, i: int) -> int:
        return bisect.bisect_right(self._from.tolist(), int(i)) - 1

    def episode_meta(self, ep: int) -> dict[str, Any]:
        """The episode's metadata row (tasks, length, split, data/video locations, AMC extras)."""
        self._check_episode(ep)
        out = dict(self._episodes[ep])
        out.setdefault("length", int(self._to[ep] - self._from[ep]))
        if out.get("split") is None:
            out["split"] = self._split_of.get(ep, "train")
        return out

    def episodes_in_split(self, split: str) -> list[int]:
        return [e for e in range(self.num_episodes) if self.episode_meta(e)["split"] == split]

    def _check_episode(self, ep: int) -> None:
        if not 0 <= int(ep) < self.num_episodes:
            raise IndexError(f"episode {ep} out of range [0, {self.num_episodes})")

    # ---------------------------------------------------------------- frames
    def _resolve_image_key(self, key: str) -> str:
        if key in self.image_keys:
            return self.image_keys[key]
        raise KeyError(f"{key!r} is not an image key of this dataset; available: {list(self.image_keys)}")

    def column(self, key: str) -> np.ndarray:
        """The whole numeric column (N, *shape), e.g. observation.state, action, observation.wrench; features of
        shape (1,) (task_index, subtask_index, timestamp, ...) come back as (N,), as LeRobot treats them as scalars."""
        if key not in self._numeric:
            if key in self.features and self.features[key]["dtype"] in VISUAL_DTYPES:
                raise KeyError(f"{key!r} is an image feature: use images(key, indices)")
            raise KeyError(f"no numeric feature {key!r}; available: {sorted(self._numeric)}")
        return self._numeric[key]

    def frame(self, i: int, keys: Sequence[str] | None = None) -> dict[str, Any]:
        """One frame: numeric features with their shapes, images uint8 (H, W, 3), "task" and "subtask" text
        (subtask falls back to the task text when the dataset has no subtask annotation)."""
        i = int(i)
        if not 0 <= i < self.num_frames:
            raise IndexError(f"frame {i} out of range [0, {self.num_frames})")
        if keys is None:
            keys = [k for k in self._numeric] + list(self.image_keys) + ["task", "subtask"]
        out: dict[str, Any] = {}
        for key in keys:
            if key == "task":
                out[key] = self.tasks[int(self._numeric["task_index"][i])]
            elif key == "subtask":
                if "subtask_index" in self._numeric and self.subtasks:
                    out[key] = self.subtasks[int(self._numeric["subtask_index"][i])]
                else:
                    out[key] = self.tasks[int(self._numeric["task_index"][i])]
            elif key in self.image_keys:
                out[key] = self.images(key, [i])[0]
            elif key in self._numeric:
                out[key] = self._numeric[key][i]
            else:
                raise KeyError(f"{key!r} is not a feature of {self.root}; features: {sorted(self.features)}")
        return out

    def images(self, key: str, indices: Sequence[int] | np.ndarray) -> np.ndarray:
        """Frames (n, H, W, 3) uint8 of camera `key` (an alias if image_keys renamed it) at global indices."""
        fkey = self._resolve_image_key(key)
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.num_frames):
            raise IndexError(f"frame indices out of range [0, {self.num_frames})")
        if self.features[fkey]["dtype"] == "image":
            return self._png_frames(fkey, idx)
        return self._video_frames(fkey, idx)

    def _png_frames(self, key: str, idx: np.ndarray) -> np.ndarray:
        from PIL import Image

        if self._table is None:  # dropped when pickled to a worker process
            self._table = self._read_table()
        col = self._table.column(key)
        out = []
        for i in idx:
            cell = col[int(i)].as_py()
            if isinstance(cell, dict):
                data, path = cell.get("bytes"), cell.get("path")
            else:
                data, path = cell, None
            if data is None:
                if path is None:
                    raise DatasetFormatError(f"{key}: frame {i} has neither bytes nor path")
                p = Path(path) if Path(path).is_absolute() else self.root / path
                data = p.read_bytes()
            out.append(np.asarray(Image.open(io.BytesIO(data)).convert("RGB")))
        return np.stack(out) if out else np.zeros((0, *self.features[key]["shape"]), np.uint8)

    def _video_frames(self, key: str, idx: np.ndarray) -> np.ndarray:
        out: list[np.ndarray | None] = [None] * len(idx)
        eps = np.searchsorted(self._from, idx, side="right") - 1
        ts = self._numeric["timestamp"][idx].astype(np.float64) if "timestamp" in self._numeric else None
        for ep in np.unique(eps):
            sel = np.nonzero(eps == ep)[0]
            meta = self._episodes[int(ep)]
            ck, fk = meta.get(f"videos/{key}/chunk_index"), meta.get(f"videos/{key}/file_index")
            if ck is None or fk is None:
                raise DatasetFormatError(f"episode {ep}: meta/episodes lacks videos/{key}/chunk_index or file_index")
            t0 = float(meta.get(f"videos/{key}/from_timestamp") or 0.0)
            local = ts[sel] if ts is not None else (idx[sel] - self._from[ep]) / self.fps
            path = self.root / self.info["video_path"].format(video_key=key, chunk_index=int(ck), file_index=int(fk))
            order = np.argsort(local)
            with self._lock:  # a PyAV container is not thread-safe
                dec = self._decoders.get(path)
                if dec is None:
                    if not path.exists():
                        raise DatasetFormatError(f"{self.root}: video {path.relative_to(self.root)} is missing")
                    dec = self._decoders[path] = _VideoDecoder(path, self.tolerance_s)
                frames = dec.frames_at(t0 + local[order])
            for j, f in zip(sel[order], frames):
                out[j] = f
        if not out:
            return np.zeros((0, *self.features[key]["shape"]), np.uint8)
        return np.stack(out)

    def wrench_stream(self, ep: int, key: str = "observation.wrench") -> tuple[np.ndarray, np.ndarray]:
        """The episode's wrench at its native rate: (times (T*S,), samples (T*S, 2, 6)) from (T, S, 2, 6) frames;
        sample s of frame t was taken at the end of sub-interval s of the step that led to frame t."""
        a, b = self.episode_bounds(ep)
        w = self.column(key)[a:b]
        if w.ndim != 4:
            raise DatasetFormatError(f"{key}: expected (frames, samples, arms, 6), got {w.shape[1:]}")
        s = w.shape[1]
        t = (np.arange(b - a)[:, None] + (np.arange(1, s + 1)[None, :] / s) - 1.0) / self.fps
        return t.reshape(-1), w.reshape(-1, *w.shape[2:])

    # ---------------------------------------------------------------- lifecycle
    def close(self) -> None:
        for d in self._decoders.values():
            d.close()
        self._decoders = {}

    def __getstate__(self):  # picklable for multiprocess data loaders: decoders reopen lazily
        state = dict(self.__dict__)
        state["_decoders"] = {}
        state["_table"] = None  # re-read (memory-mapped) on first image access instead of pickling image bytes
        del state["_lock"]
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def __repr__(self) -> str:
        return (
            f"LeRobotDataset({str(self.root)!r}, episodes={self.num_episodes}, frames={self.num_frames}, "
            f"fps={self.fps}, cameras={self.camera_keys})"
        )

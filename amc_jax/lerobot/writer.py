"""LeRobot v3.0 writer with pyarrow and PyAV only (no lerobot, no torch, no pandas): the layout of `format.py`.

Episodes arrive one at a time (`DatasetWriter.add_episode`), grouped by split; data parquet and camera mp4 files
roll over at their size limits; `finalize()` writes meta/episodes, tasks, subtasks, info.json and stats.json (the
statistics of the `stats_split` episodes only).

Axis legend: N frames, T frames of one episode, H, W image height and width.
"""

from __future__ import annotations

import collections
import io
import json
import shutil
from collections.abc import Iterable
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from amc_jax.lerobot.format import CODEBASE_VERSION
from amc_jax.lerobot.format import DATA_PATH
from amc_jax.lerobot.format import DEFAULT_CHUNK_SIZE
from amc_jax.lerobot.format import DEFAULT_DATA_FILE_SIZE_IN_MB
from amc_jax.lerobot.format import DEFAULT_VIDEO_FILE_SIZE_IN_MB
from amc_jax.lerobot.format import EPISODES_PATH
from amc_jax.lerobot.format import INDEX_FEATURES
from amc_jax.lerobot.format import INFO_PATH
from amc_jax.lerobot.format import QUANTILES
from amc_jax.lerobot.format import STATS_PATH
from amc_jax.lerobot.format import SUBTASKS_PATH
from amc_jax.lerobot.format import TASKS_PATH
from amc_jax.lerobot.format import VIDEO_PATH
from amc_jax.lerobot.format import VISUAL_DTYPES
from amc_jax.lerobot.format import EpisodeData
from amc_jax.lerobot.format import infer_features
from amc_jax.lerobot.video import VIDEO_CODECS
from amc_jax.lerobot.video import VideoEncoder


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
        self._videos: dict[str, VideoEncoder] = {}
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
            vf = self._videos[key] = VideoEncoder(path, self.fps, h, w, self.video_codec, self.crf, self.gop)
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

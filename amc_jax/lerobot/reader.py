"""LeRobot v3.0 reader with pyarrow and PyAV only (no lerobot, no torch, no pandas), and episode selection.

`LeRobotDataset` gives random access by global frame index to the layout of `format.py` (numeric columns held in
memory, PNG cells and mp4 frames decoded on demand) and is picklable for multiprocess loaders. `select_episodes` is
the one place that picks episodes by split and family: the data pipeline, the norm stats, the labels, the eval
protocols and the planner's boundary evaluation all call it, on this reader or on any object with its
`num_episodes` / `episode_meta` interface.

A corrupt or truncated metadata or parquet file raises `DatasetFormatError` naming the file (`_read_json`,
`_read_parquet`), never a bare JSONDecodeError or ArrowInvalid.

Axis legend: N frames, T frames of one episode, H, W image height and width.
"""

from __future__ import annotations

import bisect
import io
import json
import re
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from amc_jax.lerobot.format import AMC_CAMERAS
from amc_jax.lerobot.format import AMC_FEATURES
from amc_jax.lerobot.format import AMC_OPTIONAL
from amc_jax.lerobot.format import INFO_PATH
from amc_jax.lerobot.format import MAX_ACTION_DIM
from amc_jax.lerobot.format import STATS_PATH
from amc_jax.lerobot.format import SUBTASKS_PATH
from amc_jax.lerobot.format import TASKS_PATH
from amc_jax.lerobot.format import VISUAL_DTYPES
from amc_jax.lerobot.format import DatasetFormatError
from amc_jax.lerobot.video import VideoDecoder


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


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetFormatError(f"{path}: corrupt JSON ({e})") from e


def _read_parquet(path: Path, **kw) -> pa.Table:
    try:
        return pq.read_table(path, **kw)
    except (pa.ArrowInvalid, pa.ArrowIOError, OSError) as e:  # truncated / not parquet / unreadable
        raise DatasetFormatError(f"{path}: unreadable parquet file ({e})") from e


def _index_table_texts(path: Path, value_name: str, index_name: str) -> list[str]:
    table = _read_parquet(path)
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
        self.info: dict = _read_json(info_path)
        if not isinstance(self.info, dict):
            raise DatasetFormatError(f"{info_path}: expected a JSON object, found {type(self.info).__name__}")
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
        self._decoders: dict[Path, VideoDecoder] = {}
        self._lock = threading.Lock()
        self.stats = _read_json(self.root / STATS_PATH) if (self.root / STATS_PATH).exists() else None

    # ---------------------------------------------------------------- loading
    def _load_episodes(self) -> None:
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetFormatError(f"{self.root}: no episode metadata (meta/episodes/chunk-*/file-*.parquet)")
        tables = [_read_parquet(f) for f in files]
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
        tables = [_read_parquet(path, memory_map=True) for path in self._data_files]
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

    def missing_amc_features(self, *, optional: bool = True) -> list[str]:
        """AMC features (WORKSPACE "Dataset") that this dataset lacks or stores with a shape the pipeline cannot read,
        judged against the dataset's own state width (any robot's, not the built-in 16).

        Required: `observation.state` (S,) of any width S and `action` (A,) with S <= A <= 32 (the state's columns,
        padded); an entry names the key, with the shape found and expected where it is the shape that is wrong.
        Optional, entries marked "KEY (optional: what happens without it)": each camera, `observation.wrench` (a wrong
        shape is not optional) and `subtask_index`. optional=False lists the required entries only."""
        out = []

        def shape_of(key):
            spec = self.features.get(key)
            return None if spec is None else tuple(int(s) for s in spec.get("shape") or ())

        state, action = shape_of("observation.state"), shape_of("action")
        if state is None:
            out.append("observation.state")
        elif len(state) != 1 or state[0] < 1:
            out.append(f"observation.state (shape {state}, expected (S,): one value per state column)")
        if action is None:
            out.append("action")
        else:
            s = state[0] if state is not None and len(state) == 1 else None
            lo = s if s is not None and s <= MAX_ACTION_DIM else 1
            if len(action) != 1 or not lo <= action[0] <= MAX_ACTION_DIM:
                want = f"(A,) with {s if s is not None else 'S'} <= A <= {MAX_ACTION_DIM}"
                out.append(f"action (shape {action}, expected {want}: the state's columns, padded)")
        wrench = shape_of("observation.wrench")
        if wrench is not None and wrench != AMC_FEATURES["observation.wrench"]:
            out.append(f"observation.wrench (shape {wrench}, expected {AMC_FEATURES['observation.wrench']})")
        if not optional:
            return out
        for alias, key in AMC_CAMERAS.items():
            if alias not in self.image_keys and key not in self.image_keys.values():
                out.append(f"{key} (optional: {AMC_OPTIONAL[key]})")
        for key in ("observation.wrench", "subtask_index"):
            if key not in self.features:
                out.append(f"{key} (optional: {AMC_OPTIONAL[key]})")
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
                    dec = self._decoders[path] = VideoDecoder(path, self.tolerance_s)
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


# ============================================================================ episode selection


def select_episodes(
    dataset,
    *,
    splits: Sequence[str] | None = ("train",),
    families: Sequence[str] | None = None,
    episodes: Sequence[int] | None = None,
) -> list[int]:
    """Indices of the episodes whose meta `split` is in `splits` (None: any) and `family` in `families` (None: any).

    dataset: a `LeRobotDataset` or any reader with `num_episodes` and `episode_meta(ep)`. episodes: only these
    candidates, in their order (None: every episode, in index order). A filter on a key the metadata lacks is an
    error, never a silent "all" or "none".
    """
    if isinstance(splits, str) or isinstance(families, str):
        raise TypeError(f"splits and families are sequences of names, got {splits!r} / {families!r}")
    candidates = range(int(dataset.num_episodes)) if episodes is None else episodes
    out = []
    for ep in candidates:
        meta = dataset.episode_meta(int(ep))
        if splits is not None:
            if "split" not in meta:
                raise KeyError(f"episode {ep} meta has no 'split' (keys: {sorted(meta)}); cannot filter by split")
            if meta["split"] not in splits:
                continue
        if families is not None and episode_family(meta, int(ep)) not in families:
            continue
        out.append(int(ep))
    return out


def episode_family(meta: dict[str, Any], ep: int) -> str:
    """The task family of an episode: its `family` column, else the family inside its `layout` JSON (amc_jax.sim)."""
    if "family" in meta:
        return meta["family"]
    layout = meta.get("layout")
    if isinstance(layout, str):
        layout = json.loads(layout)
    if isinstance(layout, dict) and "family" in layout:
        return layout["family"]
    raise KeyError(f"episode {ep} meta has no 'family' (keys: {sorted(meta)}); cannot filter by family")

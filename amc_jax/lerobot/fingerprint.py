"""One fingerprint of a LeRobot dataset's content, recorded in everything derived from it (labels, norm stats, the z_M
teacher table, checkpoints) so that nothing is used against other data.

`dataset_fingerprint(root)` returns a small JSON dict:

    version          FINGERPRINT_VERSION
    episodes         number of episodes (meta/episodes)
    frames           number of frames (sum of the episodes' lengths)
    episode_frames   sha256 (hex, 16 digits) of the per-episode frame counts in episode order
    content          sha256 (hex, 16 digits) of what training reads: the bytes of `meta/info.json`,
                     `meta/tasks.parquet`, `meta/subtasks.parquet`, `meta/episodes/**.parquet` and `data/**.parquet`,
                     streamed in path order, plus for each video file its size and its first and last MiB

Derived files inside the dataset root (`amc_labels/`, `amc_norm_stats.json`, `meta/stats.json`) are not part of it,
so writing them does not change the fingerprint.

Cost: the episode counts come from the episode index (three parquet columns). The content hash reads every byte of
the parquet and metadata files once (sha256, about 1 GB/s on one core: a million frames of state, action and wrench
columns are ~0.5 GB, about half a second) and only 2 MiB of each mp4, so with video cameras it grows with the numeric
data, not with the pixels; images stored as PNG cells inside the parquet files are hashed in full (~1 s per GB). The
result is cached per process by (path, size, mtime) of every file, so the several readers of one run (preflight,
norm stats, labels, teacher) hash the data once.

`differences(old, new)` names what changed ("episodes 12 -> 10", "frames 1388 -> 1259", "content hash a1.. -> 3f..");
`warn_unrecorded(what)` logs, once per process and artifact, that an artifact from before fingerprints is accepted.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from amc_jax.lerobot.format import INFO_PATH
from amc_jax.lerobot.format import DatasetFormatError

__all__ = [
    "FINGERPRINT_KEY",
    "FINGERPRINT_VERSION",
    "dataset_fingerprint",
    "differences",
    "warn_once",
    "warn_unrecorded",
]

log = logging.getLogger(__name__)

FINGERPRINT_VERSION = 1
FINGERPRINT_KEY = "dataset_fingerprint"  # the key under which artifacts record it
_CHUNK = 1 << 20
_VIDEO_SAMPLE = 1 << 20
_DIGITS = 16
_cache: dict[tuple, dict] = {}
_warned: set[str] = set()


def _files(root: Path) -> list[Path]:
    """The files training reads, in a fixed order (relative path order)."""
    out = [root / INFO_PATH]
    for rel in ("meta/tasks.parquet", "meta/subtasks.parquet"):
        if (root / rel).is_file():
            out.append(root / rel)
    for sub, pattern in (("meta/episodes", "*.parquet"), ("data", "*.parquet"), ("videos", "*.mp4")):
        if (root / sub).is_dir():
            out.extend(sorted((root / sub).rglob(pattern)))
    return out


def _hash_file(h, path: Path, size: int) -> None:
    with open(path, "rb") as f:
        if path.suffix == ".mp4" and size > 2 * _VIDEO_SAMPLE:
            h.update(f.read(_VIDEO_SAMPLE))
            f.seek(size - _VIDEO_SAMPLE)
            h.update(f.read(_VIDEO_SAMPLE))
            return
        while chunk := f.read(_CHUNK):
            h.update(chunk)


def _episode_lengths(root: Path) -> np.ndarray:
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise DatasetFormatError(f"{root}: no episode metadata (meta/episodes/chunk-*/file-*.parquet)")
    index, lengths = [], []
    for f in files:
        try:
            t = pq.read_table(f, columns=["episode_index", "dataset_from_index", "dataset_to_index"])
        except Exception as e:  # noqa: BLE001 - a corrupt or foreign file, named
            raise DatasetFormatError(f"{f}: unreadable parquet file ({e})") from e
        index.append(t.column("episode_index").to_numpy())
        lengths.append(t.column("dataset_to_index").to_numpy() - t.column("dataset_from_index").to_numpy())
    order = np.argsort(np.concatenate(index), kind="stable")
    return np.concatenate(lengths)[order].astype(np.int64)


def dataset_fingerprint(root: str | os.PathLike) -> dict:
    """The fingerprint of the LeRobot dataset at `root` (module docstring: fields, cost)."""
    root = Path(root).resolve()
    if not (root / INFO_PATH).is_file():
        raise DatasetFormatError(f"{root}: not a LeRobot dataset ({INFO_PATH} is missing)")
    files = _files(root)
    stats = [(str(p.relative_to(root)), st.st_size, st.st_mtime_ns) for p in files for st in [p.stat()]]
    key = (str(root), tuple(stats))
    if key in _cache:
        return dict(_cache[key])
    lengths = _episode_lengths(root)
    h = hashlib.sha256()
    for p, (rel, size, _) in zip(files, stats):
        h.update(f"{rel}\0{size}\0".encode())
        _hash_file(h, p, size)
    fp = {
        "version": FINGERPRINT_VERSION,
        "episodes": int(len(lengths)),
        "frames": int(lengths.sum()),
        "episode_frames": hashlib.sha256(json.dumps(lengths.tolist()).encode()).hexdigest()[:_DIGITS],
        "content": h.hexdigest()[:_DIGITS],
    }
    _cache[key] = fp
    return dict(fp)


def differences(old: dict | None, new: dict | None) -> list[str]:
    """What differs between two fingerprints, in words ([] when equal or when either is missing)."""
    if not old or not new:
        return []
    out = []
    for k, name in (("episodes", "episodes"), ("frames", "frames")):
        if old.get(k) != new.get(k):
            out.append(f"{name} {old.get(k)} -> {new.get(k)}")
    if old.get("episode_frames") != new.get("episode_frames") and not out:
        out.append("per-episode frame counts differ")
    if old.get("content") != new.get("content"):
        out.append(f"content hash {old.get('content')} -> {new.get('content')}")
    return out


def warn_once(logger: logging.Logger, message: str) -> None:
    """`logger.warning(message)` the first time this process sees `message`."""
    if message in _warned:
        return
    _warned.add(message)
    logger.warning("%s", message)


def warn_unrecorded(what: str) -> None:
    """Warn once per process that `what` (an artifact from before fingerprints) is accepted unchecked."""
    warn_once(log, f"{what} records no dataset fingerprint (written before fingerprints): accepted unchecked")

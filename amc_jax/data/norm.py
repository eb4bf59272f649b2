"""Quantile normalization of state, actions and wrench (SPEC section 1, "normalization"), without clipping.

    normalize(x)   = (x - q01) / (q99 - q01 + 1e-6) * 2 - 1          (first d dims; dims >= d untouched)
    unnormalize(y) = (y + 1) / 2 * (q99 - q01 + 1e-6) + q01

The authors patch openpi to remove the clip to [-1, 1]; values outside the training range stay outside. Stats come
from the training split only and are stored as JSON next to the dataset (`DIR/amc_norm_stats.json`) and with the
checkpoint. Each key holds per-dim q01 / q99 / mean / std over its first d dims, where d is the real (unpadded)
width: padding dims of 32-wide vectors are never normalized, so their zeros stay zeros.

Keys written by `compute_norm_stats`:
  state    (d = state dim, 16)     over every selected frame
  actions  (d = state dim, 16)     over every unpadded step of every 50-step chunk, in the configured action mode
                                   (absolute, or arm joints as deltas to the chunk's current state)
  wrench   (6)                     [fx fy fz tx ty tz] pooled over both arms and all 120 Hz samples

Quantiles are exact (numpy's default linear interpolation over all values) unless the data exceed
`max_exact_values`, in which case a two-pass streaming histogram (`StreamingQuantiles`, 20k bins per dim between the
observed min and max, linear interpolation inside a bin) keeps the error within one bin width plus the gap between
the two order statistics numpy would interpolate between (negligible on large data).

Axis legend: N values (frames or chunk steps), A dims of one key (d real + padding).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Callable
from collections.abc import Iterable
from collections.abc import Sequence

import numpy as np
from jaxtyping import ArrayLike
from jaxtyping import Float

from amc_jax.conventions import SAMPLES_PER_FRAME
from amc_jax.conventions import WRENCH_DIM
from amc_jax.conventions import StateLayout
from amc_jax.data import chunks
from amc_jax.data import robot_layout
from amc_jax.data import validate
from amc_jax.lerobot import fingerprint as fp_lib
from amc_jax.lerobot import select_episodes

log = logging.getLogger(__name__)

__all__ = [
    "EPS",
    "KeyStats",
    "NormStats",
    "StreamingQuantiles",
    "compute_norm_stats",
    "normalize",
    "unnormalize",
]

EPS = 1e-6
STATS_FILENAME = "amc_norm_stats.json"
FORMAT_VERSION = 1


@dataclasses.dataclass(frozen=True)
class KeyStats:
    """Per-dim statistics of one key; all four arrays have the same shape (d,)."""

    q01: np.ndarray
    q99: np.ndarray
    mean: np.ndarray
    std: np.ndarray

    def __post_init__(self):
        arrs = {f: np.asarray(getattr(self, f), dtype=np.float64) for f in ("q01", "q99", "mean", "std")}
        for f, a in arrs.items():
            if a.ndim != 1:
                raise ValueError(f"KeyStats.{f} must be 1-D (one value per dim), got shape {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"KeyStats.{f} contains non-finite values: {a}")
            object.__setattr__(self, f, a)
        shapes = {f: a.shape for f, a in arrs.items()}
        if len(set(shapes.values())) != 1:
            raise ValueError(f"KeyStats arrays must share one shape, got {shapes}")
        if np.any(arrs["q99"] < arrs["q01"]):
            raise ValueError("KeyStats: q99 < q01 in some dim")

    @property
    def dim(self) -> int:
        return int(self.q01.shape[0])

    def to_json(self) -> dict:
        return {f: getattr(self, f).tolist() for f in ("q01", "q99", "mean", "std")}

    @classmethod
    def from_json(cls, d: dict, *, key: str = "?") -> KeyStats:
        missing = [f for f in ("q01", "q99", "mean", "std") if f not in d]
        if missing:
            raise KeyError(f"norm stats for {key!r} lack fields {missing}")
        return cls(**{f: np.asarray(d[f], dtype=np.float64) for f in ("q01", "q99", "mean", "std")})


@dataclasses.dataclass(frozen=True)
class NormStats:
    """Stats per key plus how they were made (meta: action_mode, action_horizon, split, families, counts)."""

    stats: dict[str, KeyStats]
    meta: dict = dataclasses.field(default_factory=dict)

    def __getitem__(self, key: str) -> KeyStats:
        if key not in self.stats:
            raise KeyError(f"norm stats have no key {key!r}; present: {sorted(self.stats)}")
        return self.stats[key]

    def __contains__(self, key: str) -> bool:
        return key in self.stats

    def normalize(self, key: str, x):
        return normalize(x, self[key])

    def unnormalize(self, key: str, y):
        return unnormalize(y, self[key])

    def to_json(self) -> dict:
        return {
            "format_version": FORMAT_VERSION,
            "meta": self.meta,
            "norm_stats": {k: v.to_json() for k, v in self.stats.items()},
        }

    @classmethod
    def from_json(cls, d: dict) -> NormStats:
        if "norm_stats" not in d:
            raise KeyError("norm stats JSON has no 'norm_stats' object")
        return cls(
            stats={k: KeyStats.from_json(v, key=k) for k, v in d["norm_stats"].items()}, meta=dict(d.get("meta", {}))
        )

    def save(self, path: str | os.PathLike) -> None:
        path = os.fspath(path)
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(self.to_json(), f, indent=1)
        os.replace(tmp, path)  # atomic: a reader never sees half a file

    @classmethod
    def load(cls, path: str | os.PathLike) -> NormStats:
        path = os.fspath(path)
        if os.path.isdir(path):
            path = os.path.join(path, STATS_FILENAME)
        if not os.path.exists(path):
            raise FileNotFoundError(
                f"no norm stats at {path}; run `python tools/compute_norm_stats.py --dataset DIR` first"
            )
        with open(path) as f:
            return cls.from_json(json.load(f))


def _split(x, stats: KeyStats):
    d = stats.dim
    if x.shape[-1] < d:
        raise ValueError(f"cannot normalize a value of width {x.shape[-1]} with stats of width {d}")
    return d


def normalize(x: Float[ArrayLike, "... A"], stats: KeyStats) -> Float[ArrayLike, "... A"]:
    """Quantile-normalize the first `stats.dim` dims of x (no clipping); the remaining dims are returned unchanged.

    Works on numpy and jax arrays (float32 out for numpy).
    """
    xp = _xp(x)
    x = xp.asarray(x)
    d = _split(x, stats)
    q01 = stats.q01.astype(np.float32)
    scale = (stats.q99 - stats.q01 + EPS).astype(np.float32)
    head = (x[..., :d].astype(np.float32) - q01) / scale * 2.0 - 1.0
    if x.shape[-1] == d:
        return head
    return xp.concatenate([head, x[..., d:].astype(np.float32)], axis=-1)


def unnormalize(y: Float[ArrayLike, "... A"], stats: KeyStats) -> Float[ArrayLike, "... A"]:
    """Inverse of `normalize` (exact up to float rounding); dims >= stats.dim unchanged."""
    xp = _xp(y)
    y = xp.asarray(y)
    d = _split(y, stats)
    q01 = stats.q01.astype(np.float32)
    scale = (stats.q99 - stats.q01 + EPS).astype(np.float32)
    head = (y[..., :d].astype(np.float32) + 1.0) / 2.0 * scale + q01
    if y.shape[-1] == d:
        return head
    return xp.concatenate([head, y[..., d:].astype(np.float32)], axis=-1)


def _xp(x):
    if isinstance(x, np.ndarray | np.generic | list | tuple | float | int):
        return np
    import jax.numpy as jnp

    return jnp


class StreamingQuantiles:
    """Two-pass per-dim quantiles for data too large to hold: pass 1 `observe_range`, pass 2 `add`.

    Pass 1 records min/max (and running sums for mean/std); pass 2 fills `bins` equal-width bins per dim. A quantile
    is read from the cumulative histogram with linear interpolation inside the bin that contains it, so the error is
    below one bin width (max - min) / bins plus the gap between the neighbouring order statistics.
    """

    def __init__(self, dim: int, bins: int = 20_000):
        self.dim, self.bins = int(dim), int(bins)
        self.lo = np.full(dim, np.inf)
        self.hi = np.full(dim, -np.inf)
        self.n = 0
        self.sum = np.zeros(dim)
        self.sumsq = np.zeros(dim)
        self.hist: np.ndarray | None = None

    def observe_range(self, x: Float[np.ndarray, "N A"]) -> None:
        x = np.asarray(x, dtype=np.float64).reshape(-1, self.dim)
        if len(x) == 0:
            return
        self.lo = np.minimum(self.lo, x.min(0))
        self.hi = np.maximum(self.hi, x.max(0))
        self.n += len(x)
        self.sum += x.sum(0)
        self.sumsq += (x * x).sum(0)

    def add(self, x: Float[np.ndarray, "N A"]) -> None:
        if self.n == 0:
            raise RuntimeError("StreamingQuantiles.add before observe_range: run the range pass first")
        if self.hist is None:
            self.hist = np.zeros((self.dim, self.bins), dtype=np.int64)
        x = np.asarray(x, dtype=np.float64).reshape(-1, self.dim)
        width = np.maximum(self.hi - self.lo, 1e-12)
        idx = np.clip(((x - self.lo) / width * self.bins).astype(np.int64), 0, self.bins - 1)
        for j in range(self.dim):
            self.hist[j] += np.bincount(idx[:, j], minlength=self.bins)

    def quantile(self, q: float) -> np.ndarray:
        if self.hist is None:
            raise RuntimeError("StreamingQuantiles.quantile before the histogram pass")
        width = np.maximum(self.hi - self.lo, 1e-12) / self.bins
        out = np.empty(self.dim)
        # numpy's linear quantile sits at rank q * (n - 1) of the sorted values (0-based)
        target = q * (self.n - 1) + 0.5
        for j in range(self.dim):
            cdf = np.cumsum(self.hist[j])
            b = int(np.searchsorted(cdf, target, side="left"))
            b = min(b, self.bins - 1)
            before = cdf[b - 1] if b > 0 else 0
            frac = (target - before) / max(self.hist[j, b], 1)
            out[j] = self.lo[j] + (b + frac) * width[j]
        return np.clip(out, self.lo, self.hi)

    def stats(self) -> KeyStats:
        mean = self.sum / max(self.n, 1)
        var = np.maximum(self.sumsq / max(self.n, 1) - mean**2, 0.0)
        return KeyStats(q01=self.quantile(0.01), q99=self.quantile(0.99), mean=mean, std=np.sqrt(var))


def exact_stats(x: Float[np.ndarray, "N A"]) -> KeyStats:
    """Exact per-dim q01/q99 (numpy linear interpolation), mean and std (ddof 0) over axis 0, in float64."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or len(x) == 0:
        raise ValueError(f"exact_stats needs a non-empty (N, A) array, got shape {x.shape}")
    q01, q99 = np.quantile(x, [0.01, 0.99], axis=0)
    return KeyStats(q01=q01, q99=q99, mean=x.mean(0), std=x.std(0))


def _stats_from_blocks(
    blocks: Callable[[], Iterable[np.ndarray]], dim: int, total: int, max_exact_values: int, bins: int
) -> KeyStats:
    """Exact stats when total * dim fits max_exact_values, else two streaming passes over `blocks()`."""
    if total * dim <= max_exact_values:
        parts = [b.reshape(-1, dim) for b in blocks()]
        return exact_stats(np.concatenate(parts, axis=0))
    sq = StreamingQuantiles(dim, bins)
    for b in blocks():
        sq.observe_range(b)
    for b in blocks():
        sq.add(b)
    return sq.stats()


def compute_norm_stats(
    dataset,
    *,
    action_mode: str = "delta",
    action_horizon: int = 50,
    splits: Sequence[str] = ("train",),
    families: Sequence[str] | None = None,
    state_key: str = "observation.state",
    action_key: str = "action",
    wrench_key: str | None = "observation.wrench",
    max_exact_values: int = 50_000_000,
    bins: int = 20_000,
    progress: bool = False,
    layout: StateLayout | None = None,
    limits: validate.StateLimits | None = None,
) -> NormStats:
    """Stats of state / actions / wrench over the episodes of `splits` (training split only by default), picked by
    `amc_jax.lerobot.select_episodes` as the data source picks them.

    `dataset` follows the `amc_jax.lerobot.LeRobotDataset` interface (num_episodes, episode_bounds,
    episode_meta, column). Action stats use exactly the chunks the data source yields (same action mode and
    horizon), excluding steps padded past the episode end.

    `layout`: the robot spec's state layout (`amc_jax.data.robot_layout`; None: the built-in robot's at width 16, else
    the width guess with a warning); it decides which columns are delta-encoded and is recorded in the meta. A
    dataset without the `wrench_key` feature gets no wrench stats (its force route is off). `limits`: your robot's
    joint limits (`validate.limits_of_robot`), checked on the state and the action targets.
    """
    chunks.check_action_mode(action_mode)
    episodes = select_episodes(dataset, splits=splits, families=families)
    if not episodes:
        raise ValueError(f"no episodes with split in {tuple(splits)} and family in {families}: cannot compute stats")
    states = np.asarray(dataset.column(state_key), dtype=np.float32)
    actions_all = np.asarray(dataset.column(action_key), dtype=np.float32)
    if states.ndim != 2:
        raise ValueError(f"{state_key!r}: expected shape (N, state_dim), found {states.shape}")
    state_dim = states.shape[1]
    if actions_all.ndim != 2 or actions_all.shape[1] < state_dim:
        raise ValueError(f"{action_key!r}: expected shape (N, >= {state_dim}), found {actions_all.shape}")
    where = f"dataset {getattr(dataset, 'root', '')}".strip()
    robot_layout.check_fps(getattr(dataset, "info", None) or {}, where)
    if layout is None:
        layout = robot_layout.resolve_layout(state_dim, where=where)
    if layout.state_dim != state_dim:
        raise ValueError(f"{where}: {state_key!r} is {state_dim} wide, the robot layout has {layout.state_dim} columns")
    actions_all = layout.actions_to_state_order(actions_all)
    validate.check_columns(dataset, states=states, actions=actions_all, state_key=state_key, action_key=action_key,
                           limits=limits)  # fmt: skip
    actions_all = actions_all[:, :state_dim]
    bounds = [dataset.episode_bounds(ep) for ep in episodes]
    n_frames = int(sum(b - a for a, b in bounds))
    delta_mask = layout.delta_mask() if action_mode == "delta" else None

    def _iter(seq, desc):
        if not progress:
            return seq
        from tqdm.auto import tqdm

        return tqdm(seq, desc=desc, unit="ep")

    def state_blocks():
        for a, b in bounds:
            yield states[a:b]

    def action_blocks():
        for a, b in _iter(bounds, "actions"):
            frames = np.arange(a, b)
            chunk, is_pad = chunks.action_chunks(actions_all, states, frames, a, b, action_horizon, delta_mask)
            yield chunk[~is_pad]

    n_steps = int(sum(_valid_steps(b - a, action_horizon) for a, b in bounds))
    out = {
        "state": _stats_from_blocks(state_blocks, state_dim, n_frames, max_exact_values, bins),
        "actions": _stats_from_blocks(action_blocks, state_dim, n_steps, max_exact_values, bins),
    }
    features = getattr(dataset, "features", None)
    if wrench_key == "observation.wrench" and features is not None and wrench_key not in features:
        log.info("%s has no wrench stream %r: no wrench stats (the force route is off)", where, wrench_key)
        wrench_key = None
    if wrench_key is not None:
        wrench = np.asarray(dataset.column(wrench_key), dtype=np.float32)
        if wrench.ndim != 4 or wrench.shape[-1] != WRENCH_DIM:
            raise ValueError(
                f"{wrench_key!r}: expected shape (N, {SAMPLES_PER_FRAME}, 2, {WRENCH_DIM}), found {wrench.shape}"
            )
        validate.check_wrench(dataset, wrench, wrench_key)

        def wrench_blocks():
            for a, b in bounds:
                yield wrench[a:b].reshape(-1, WRENCH_DIM)

        n_w = n_frames * wrench.shape[1] * wrench.shape[2]
        out["wrench"] = _stats_from_blocks(wrench_blocks, WRENCH_DIM, n_w, max_exact_values, bins)
    meta = {
        "action_mode": action_mode,
        "action_horizon": int(action_horizon),
        "splits": list(splits),
        "families": None if families is None else list(families),
        "num_episodes": len(episodes),
        "num_frames": n_frames,
        "num_action_steps": n_steps,
        "state_dim": int(state_dim),
        robot_layout.LAYOUT_META_KEY: layout.to_dict(),
        "method": "exact" if max(n_frames, n_steps) * state_dim <= max_exact_values else "histogram",
    }
    root = getattr(dataset, "root", None)
    if root is not None and os.path.isfile(os.path.join(root, "meta", "info.json")):  # checked when training opens it
        meta[fp_lib.FINGERPRINT_KEY] = fp_lib.dataset_fingerprint(root)
    return NormStats(stats=out, meta=meta)


def _valid_steps(length: int, horizon: int) -> int:
    """Unpadded chunk steps of an episode of `length` frames: sum over f of min(H, length - f)."""
    f = np.arange(length)
    return int(np.minimum(horizon, length - f).sum())

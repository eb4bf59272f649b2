"""The grain pipeline: `DataConfig` -> per-host iterable of training batches -> global jax.Arrays.

    MapDataset.source(LeRobotSource)          anchor frames of the selected episodes (source.py)
      [shard_index::shard_count]              each host reads a disjoint, equally long slice
      .shuffle(seed)                          a fresh permutation per epoch
      .repeat(num_epochs)                     None = forever (training)
      .random_map(SampleTransform, seed)      per-example rng: RTC offset, augmentation (transforms.py)
      .batch(global_batch // shard_count, drop_remainder)
      .to_iter_dataset()  [.mp_prefetch()]    worker processes when num_workers > 0

`iter(make_dataset(...))` is a grain DatasetIterator: `get_state()` / `set_state()` resume exactly at the next batch
(store it with orbax: `grain.checkpoint.CheckpointSave(iterator)`). `to_global` assembles the per-host batches into
global arrays sharded over the mesh's data axes. `DataConfig(fake=True)` yields correctly shaped random batches with
no dataset at all (benchmarks, mesh tests).

`DataConfig.prompt_dropout` (RSS) replaces the task text by the null prompt "" per example in TRAINING pipelines
only (transforms.py, step 5); fake batches use `fake_null_prompt` (one token id 0) instead.

Axis legend: B batch (global_batch // shard_count per host), see spec.py for every key.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
from collections.abc import Callable
from collections.abc import Sequence

import grain
import jax
import numpy as np

from amc_jax import config_rules
from amc_jax import tokenizer as tok_lib
from amc_jax.conventions import ACTION_DIM
from amc_jax.conventions import ATOMIC_LABEL_KINDS
from amc_jax.conventions import LABEL_KIND_NAMES
from amc_jax.conventions import NUM_LABEL_KINDS
from amc_jax.conventions import RTC_OFFSETS
from amc_jax.conventions import SAMPLES_PER_FRAME
from amc_jax.conventions import WRENCH_DIM
from amc_jax.conventions import fast_window_valid
from amc_jax.conventions import has_state_channels
from amc_jax.data import chunks
from amc_jax.data import labels as labels_lib
from amc_jax.data import norm as norm_lib
from amc_jax.data import robot_layout
from amc_jax.data import source as source_lib
from amc_jax.data import spec as spec_lib
from amc_jax.data import transforms as tf
from amc_jax.data import validate
from amc_jax.labels.sidecar import load_sidecar_meta
from amc_jax.lerobot import fingerprint as fp_lib

log = logging.getLogger(__name__)

__all__ = [
    "FAKE_NULL_LEN",
    "DataConfig",
    "FakeSource",
    "data_layout",
    "fake_null_prompt",
    "labels_dir",
    "make_dataset",
    "make_source",
    "to_global",
]

FAKE_NULL_LEN = 1  # fake batches have no tokenizer: their null prompt is one token id 0, the rest padding


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Everything the data pipeline needs; a frozen (hashable) part of the training configs."""

    dataset: str | None = None  # LeRobot v3.0 root
    fake: bool = False  # random batches, no dataset
    norm_stats: str | None = None  # default DATASET/amc_norm_stats.json
    labels: str | None = "auto"  # label sidecar dir; "auto": DATASET/amc_labels if present; None: no labels
    tokenizer: str | None = None  # SentencePiece model path (PaligemmaTokenizer); None: the simulation vocabulary
    prompt_source: str = "subtask"  # "subtask" | "task" | "label" (atomic prompt from the FK label)
    # label prompts: also name an arm that holds while the other moves, as the authors' template names every annotated
    # arm (issue 27, lead 4); False: a holding arm is named only when no arm moves (source.label_prompt)
    name_holding_arms: bool = False
    # keep only anchor frames where some arm's FK label kind is in this set (z_T: (1, 2, 4) single / dual / hold);
    # None keeps every frame
    row_label_kinds: Sequence[int] | None = None
    action_mode: str = "delta"  # "absolute" | "delta" (arm joints relative to the anchor state, grippers absolute)
    action_horizon: int = 50
    action_dim: int = ACTION_DIM
    max_token_len: int = 200
    # Sequence fields accept lists (JSON / --set) and are stored as tuples by __post_init__.
    # model slot -> dataset camera: {slot: camera or None} or (slot, camera) pairs; None or a slot left out: absent
    # (`source.camera_map_pairs`); a camera named must exist in the dataset
    camera_map: dict[str, str | None] | Sequence[Sequence[str | None]] = source_lib.DEFAULT_CAMERA_MAP
    image_size: Sequence[int] = (224, 224)
    vision: bool = True  # False: vision-free z_T mode, no images read or yielded
    augment: bool = True  # only ever applied to the training split
    wrench_key: str | None = "observation.wrench"  # None: dataset without wrench (zero windows, nothing valid)
    wrench_channels: int = 22  # 6 (wrench only) or 6 + state dim (wrench + state per 120 Hz sample)
    normalize_wrench: bool = True
    rtc_offsets: Sequence[int] = RTC_OFFSETS
    future_samples: int = 0  # > 0: also yield wrench_future / future_valid, the samples after the anchor (B1: 200)
    flow_mask: str = "action_dims"  # "labeled_arms" (z_T: needs FK labels) | "action_dims" (z_M, B2) | "all"
    dct_k: int = 3
    dct_label_kinds: Sequence[int] = ATOMIC_LABEL_KINDS  # label kinds whose arm is "labeled" (single, dual, hold)
    mask_rtc_prefix: bool = False  # flow_mask 0 on steps h < rtc_offset (B2: the executed prefix has no loss)
    mask_padded_steps: bool = False  # flow_mask 0 on steps padded past the episode end
    families: Sequence[str] | None = None  # episode family filter (None: all)
    splits: Sequence[str] | None = None  # episode split filter (None: the split passed to make_dataset)
    num_workers: int = 0  # grain worker processes (mp_prefetch); 0: in-process
    worker_buffer_size: int = 2
    read_threads: int = 8  # grain ReadOptions: threads reading/transforming elements in each process
    read_buffer: int = 128  # grain ReadOptions: elements prefetched ahead (per process)
    state_key: str = "observation.state"
    action_key: str = "action"
    fake_len: int = 1 << 20
    prompt_dropout: float = 0.0  # RSS: per example, the task text becomes "" (the null prompt) with this probability
    # "builtin" or a robot spec file (.json / .py): where the state / action columns sit (`robot_layout`); None: the
    # spec the label sidecar or the norm stats recorded, else the built-in robot's 16-D layout
    robot: str | None = None

    def __post_init__(self):
        # configs loaded from JSON / --set give lists: store tuples so the config stays hashable and comparable
        for name in ("image_size", "rtc_offsets", "dct_label_kinds", "families", "splits", "row_label_kinds"):
            v = getattr(self, name)
            if v is not None and not isinstance(v, str):
                object.__setattr__(self, name, tuple(v))
        for name in ("families", "splits"):
            if isinstance(getattr(self, name), str):
                object.__setattr__(self, name, (getattr(self, name),))
        object.__setattr__(self, "camera_map", source_lib.camera_map_pairs(self.camera_map))
        config_rules.check(self)  # numeric rules, naming the key (amc_jax/config_rules.py)
        chunks.check_action_mode(self.action_mode)
        if self.prompt_source not in source_lib.PROMPT_SOURCES:
            raise ValueError(f"DataConfig.prompt_source must be one of {source_lib.PROMPT_SOURCES}")
        if self.row_label_kinds is not None and (
            not self.row_label_kinds or any(not 0 <= int(k) < NUM_LABEL_KINDS for k in self.row_label_kinds)
        ):
            raise ValueError(
                f"DataConfig.row_label_kinds must be None or a non-empty tuple of label kinds in "
                f"[0, {NUM_LABEL_KINDS}) (0 none, 1 single, 2 dual, 3 drop, 4 hold), got {self.row_label_kinds}"
            )
        if self.flow_mask not in tf.FLOW_MASK_MODES:
            raise ValueError(f"DataConfig.flow_mask must be one of {tf.FLOW_MASK_MODES}, got {self.flow_mask!r}")
        if not self.fake and not self.dataset:
            raise ValueError("DataConfig needs a dataset path (or fake=True)")
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"DataConfig.image_size must be (h, w), got {self.image_size}")
        if self.future_samples < 0 or self.future_samples % SAMPLES_PER_FRAME:
            raise ValueError(
                f"DataConfig.future_samples must be a non-negative multiple of {SAMPLES_PER_FRAME}, "
                f"got {self.future_samples}"
            )
        if self.wrench_channels < WRENCH_DIM:
            raise ValueError(
                f"DataConfig.wrench_channels must be {WRENCH_DIM} or {WRENCH_DIM} + state dim, "
                f"got {self.wrench_channels}"
            )
        if not 0.0 <= self.prompt_dropout <= 1.0:
            raise ValueError(f"DataConfig.prompt_dropout must be in [0, 1], got {self.prompt_dropout}")
        for o in self.rtc_offsets:
            if not 0 <= o <= self.action_horizon:
                raise ValueError(f"RTC offset {o} outside [0, action_horizon={self.action_horizon}]")

    def replace(self, **kw) -> DataConfig:
        return dataclasses.replace(self, **kw)

    def spec(self) -> dict:
        return spec_lib.batch_spec(
            image_size=tuple(self.image_size), vision=self.vision, max_token_len=self.max_token_len,
            action_horizon=self.action_horizon, action_dim=self.action_dim, wrench_channels=self.wrench_channels,
            future_samples=self.future_samples,
        )  # fmt: skip

    @property
    def norm_stats_path(self) -> str:
        if self.norm_stats:
            return self.norm_stats
        return os.path.join(self.dataset, norm_lib.STATS_FILENAME)


def _splits(cfg: DataConfig, split) -> tuple[str, ...] | None:
    if cfg.splits is not None:
        return tuple(cfg.splits)
    if split is None or split == "all":
        return None
    return (split,) if isinstance(split, str) else tuple(split)


def labels_dir(cfg: DataConfig) -> str | None:
    """The label sidecar directory `cfg` reads (None: no labels)."""
    if cfg.labels is None:
        return None
    if cfg.labels != "auto":
        return cfg.labels
    side = os.path.join(cfg.dataset, "amc_labels") if cfg.dataset is not None else None
    return side if side is not None and os.path.isdir(side) else None


def data_layout(cfg: DataConfig, state_dim: int, stats: norm_lib.NormStats | None = None):
    """The dataset's `StateLayout` (`robot_layout.resolve_layout`: cfg.robot, the sidecar, the norm stats)."""
    if stats is None and not cfg.fake and cfg.dataset is not None and os.path.isfile(cfg.norm_stats_path):
        stats = norm_lib.NormStats.load(cfg.norm_stats_path)
    return robot_layout.resolve_layout(
        state_dim, robot=cfg.robot, labels_dir=labels_dir(cfg), stats=stats, where=f"dataset {cfg.dataset}"
    )


def make_source(
    cfg: DataConfig, *, split="train", dataset=None, stats: norm_lib.NormStats | None = None
) -> source_lib.LeRobotSource:
    """The random-access source for `cfg` (opens the dataset unless one is given), in the robot's state layout."""
    ds = dataset if dataset is not None else source_lib.open_dataset(cfg.dataset)
    labels = None
    side = labels_dir(cfg)
    if side is not None:
        labels = labels_lib.load_labels(side, int(ds.num_frames))
        check_labels_fingerprint(side, ds)
    width = np.asarray(ds.column(cfg.state_key)).shape[-1] if cfg.state_key in (ds.features or {}) else None
    layout = data_layout(cfg, int(width), stats) if width is not None else None
    needs = [
        name
        for name, on in (
            ("flow_mask='labeled_arms' (z_T)", cfg.flow_mask == "labeled_arms"),
            (f"row_label_kinds={cfg.row_label_kinds}", cfg.row_label_kinds is not None),
            ("prompt_source='label'", cfg.prompt_source == "label"),
        )
        if on
    ]
    if labels is None and needs:
        raise ValueError(
            f"DataConfig.{', '.join(needs)} needs FK labels, but none were found "
            f"(labels={cfg.labels!r}); write the sidecar with `python -m amc_jax.labels` or set DataConfig.labels"
        )
    src = source_lib.LeRobotSource(
        ds,
        splits=_splits(cfg, split),
        families=cfg.families,
        camera_map=cfg.camera_map,
        with_images=cfg.vision,
        prompt_source=cfg.prompt_source,
        name_holding_arms=cfg.name_holding_arms,
        action_mode=cfg.action_mode,
        action_horizon=cfg.action_horizon,
        action_dim=cfg.action_dim,
        labels=labels,
        wrench_key=cfg.wrench_key,
        wrench_with_state=has_state_channels(cfg.wrench_channels),
        rtc_offsets=cfg.rtc_offsets,
        future_samples=cfg.future_samples,
        state_key=cfg.state_key,
        action_key=cfg.action_key,
        row_label_kinds=cfg.row_label_kinds,
        layout=layout,
        limits=validate.limits_of_robot(robot_layout.resolve_robot(cfg.robot, side)),
    )
    if src.wrench_key is not None and src.wrench_channels != cfg.wrench_channels:
        raise ValueError(
            f"DataConfig.wrench_channels={cfg.wrench_channels}, but the dataset gives {src.wrench_channels} "
            f"(6 wrench + {src.state_dim} state, or 6 without state)"
        )
    return src


def labelled_rows_note(src: source_lib.LeRobotSource) -> str:
    """What the rows of a label-filtered source are, for an error about having too few of them ('' unfiltered)."""
    kinds = getattr(src, "row_label_kinds", None)
    if kinds is None:
        return ""
    names = ", ".join(LABEL_KIND_NAMES[k] for k in kinds)
    return (
        f": these are the rows where an arm has an FK label kind in data.row_label_kinds={tuple(kinds)} ({names}), "
        f"{len(src)} of the split's {src.rows_before_label_filter} frames; the data holds too little atomic motion "
        "for this stage (see the label counts `python -m amc_jax.labels` prints; record atomic episodes, or lower "
        "batch_size)"
    )


def _default_tokenizer(cfg: DataConfig) -> Callable:
    """A picklable factory of PaligemmaTokenizer(cfg.tokenizer or the simulation model, cfg.max_token_len)."""
    path = cfg.tokenizer if cfg.tokenizer is not None else tok_lib.SIM_MODEL_PATH
    if not os.path.isfile(path):
        raise FileNotFoundError(f"DataConfig.tokenizer: SentencePiece model not found at {path}")
    return functools.partial(tok_lib.PaligemmaTokenizer, path, cfg.max_token_len)


def make_dataset(
    cfg: DataConfig,
    *,
    split="train",
    seed: int = 0,
    shard_index: int | None = None,
    shard_count: int | None = None,
    global_batch: int,
    train: bool | None = None,
    num_epochs: int | None = None,
    drop_remainder: bool = True,
    norm_stats: norm_lib.NormStats | None = None,
    tokenizer=None,
    dataset=None,
    rtc_offset: int | None = None,
) -> grain.IterDataset:
    """Per-host grain IterDataset of batches (dicts in the spec.py layout, leading axis global_batch // shard_count).

    split: episode split(s) to read ("train", "ood", a tuple, or "all"); cfg.splits overrides it.
    train: augmentation on (and, by default, repeat forever); defaults to split == "train".
    num_epochs: None = repeat forever when training, one pass otherwise.
    tokenizer: an object with .tokenize(prompt, state) or a factory; default PaligemmaTokenizer(cfg.tokenizer or the
        simulation SentencePiece model, cfg.max_token_len), built lazily in each worker.
    dataset: an already opened LeRobotDataset (else cfg.dataset is opened).
    rtc_offset: fix the RTC offset (evaluation); None samples one per example.
    """
    shard_index = jax.process_index() if shard_index is None else int(shard_index)
    shard_count = jax.process_count() if shard_count is None else int(shard_count)
    if not 0 <= shard_index < shard_count:
        raise ValueError(f"shard_index {shard_index} outside [0, shard_count={shard_count})")
    if global_batch % shard_count:
        raise ValueError(f"global_batch {global_batch} is not divisible by the {shard_count} hosts")
    per_host = global_batch // shard_count
    train = (split == "train") if train is None else bool(train)
    epochs = num_epochs if num_epochs is not None else (None if train else 1)

    if cfg.fake:
        fake = FakeSource(cfg, seed=seed, length=cfg.fake_len, prompt_dropout=cfg.prompt_dropout if train else 0.0)
        ds = grain.MapDataset.source(fake)
        ds = ds[shard_index::shard_count]
    else:
        stats = norm_stats if norm_stats is not None else norm_lib.NormStats.load(cfg.norm_stats_path)
        src = make_source(cfg, split=split, dataset=dataset, stats=stats)
        _check_stats(stats, cfg, src)
        if norm_stats is None:  # the dataset's own stats file (a caller's stats, e.g. a checkpoint's, are its choice)
            check_stats_fingerprint(stats, cfg.norm_stats_path, src.dataset)
        if train:  # training frames only: an evaluation split (OOD) may lie outside the training stats by design
            validate.check_stats_range(
                src.dataset, stats, states=src.raw_states, actions=src.raw_actions, frames=src.frames,
                state_key=cfg.state_key, action_key=cfg.action_key, limits=src.limits,
            )  # fmt: skip
        n = (len(src) // shard_count) * shard_count  # equal length on every host keeps the hosts in lockstep
        if n == 0:
            raise ValueError(f"{len(src)} samples cannot be split over {shard_count} hosts")
        ds = grain.MapDataset.source(src)[shard_index:n:shard_count]
        transform = tf.SampleTransform(
            stats=stats,
            tokenizer=tokenizer if tokenizer is not None else _default_tokenizer(cfg),
            state_dim=src.state_dim,
            image_size=tuple(cfg.image_size),
            vision=cfg.vision,
            augment=cfg.augment and train,
            max_token_len=cfg.max_token_len,
            action_horizon=cfg.action_horizon,
            action_dim=cfg.action_dim,
            wrench_channels=cfg.wrench_channels,
            rtc_offsets=cfg.rtc_offsets,
            rtc_offset=rtc_offset,
            normalize_wrench=cfg.normalize_wrench and src.wrench_key is not None,
            flow_mask=cfg.flow_mask,
            dct_k=cfg.dct_k,
            dct_label_kinds=cfg.dct_label_kinds,
            mask_rtc_prefix=cfg.mask_rtc_prefix,
            mask_padded_steps=cfg.mask_padded_steps,
            future_samples=cfg.future_samples,
            prompt_dropout=cfg.prompt_dropout if train else 0.0,
            layout=src.layout,
        )
    if len(ds) < per_host and drop_remainder:
        raise ValueError(
            f"shard {shard_index} has {len(ds)} samples, fewer than one batch of {per_host}"
            + ("" if cfg.fake else labelled_rows_note(src))
        )
    ds = ds.shuffle(seed=seed)
    ds = ds.repeat(epochs)
    if not cfg.fake:
        ds = ds.random_map(transform, seed=seed + 1)
    ds = ds.batch(per_host, drop_remainder=drop_remainder, batch_fn=_stack)
    it = ds.to_iter_dataset(grain.ReadOptions(num_threads=cfg.read_threads, prefetch_buffer_size=cfg.read_buffer))
    if cfg.num_workers > 0:
        it = it.mp_prefetch(
            grain.MultiprocessingOptions(num_workers=cfg.num_workers, per_worker_buffer_size=cfg.worker_buffer_size),
            worker_init_fn=_worker_init,
        )
    return it


def _worker_init(worker_index: int, worker_count: int) -> None:
    """Data workers compute in numpy only: keep any accidental JAX use on the CPU, never on the accelerators."""
    del worker_index, worker_count
    os.environ["JAX_PLATFORMS"] = "cpu"
    os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"


def _stack(examples: Sequence[dict]) -> dict:
    return jax.tree.map(lambda *xs: np.stack(xs), *examples)


def dataset_fingerprint(ds) -> dict | None:
    """The fingerprint (`amc_jax.lerobot.fingerprint`) of an opened dataset with a root on disk, else None."""
    root = getattr(ds, "root", None)
    if root is None or not os.path.isfile(os.path.join(root, "meta", "info.json")):
        return None
    return fp_lib.dataset_fingerprint(root)


def check_labels_fingerprint(side: str, ds) -> None:
    """Refuse a label sidecar written for other data (ValueError naming what changed); one written before
    fingerprints is accepted with a warning (once)."""
    if not os.path.isfile(os.path.join(side, "meta.json")):
        return  # a bare labels.npz / parquet sidecar: no meta to record a fingerprint in
    current = dataset_fingerprint(ds)
    if current is None:
        return
    recorded = (load_sidecar_meta(side).get("dataset") or {}).get(fp_lib.FINGERPRINT_KEY)
    if recorded is None:
        fp_lib.warn_unrecorded(f"label sidecar {side}")
        return
    diff = fp_lib.differences(recorded, current)
    if diff:
        raise ValueError(
            f"label sidecar {side} was written for other data than {ds.root} ({'; '.join(diff)}): rewrite it with "
            f"`python -m amc_jax.labels --dataset {ds.root}`"
        )


def check_stats_fingerprint(stats: norm_lib.NormStats, path: str, ds) -> None:
    """Warn (one line) when the dataset's norm stats were computed on other data; they are still used."""
    current = dataset_fingerprint(ds)
    if current is None:
        return
    recorded = stats.meta.get(fp_lib.FINGERPRINT_KEY)
    if recorded is None:
        fp_lib.warn_unrecorded(f"norm stats {path}")
        return
    diff = fp_lib.differences(recorded, current)
    if diff:
        fp_lib.warn_once(log, f"norm stats {path} were computed on other data than {ds.root} ({'; '.join(diff)}): "
                         f"recompute them with `python tools/compute_norm_stats.py --dataset {ds.root}`")  # fmt: skip


def _check_stats(stats: norm_lib.NormStats, cfg: DataConfig, src: source_lib.LeRobotSource) -> None:
    mode = stats.meta.get("action_mode")
    if mode is not None and mode != cfg.action_mode:
        raise ValueError(
            f"norm stats were computed for action_mode={mode!r}, the config uses {cfg.action_mode!r}: recompute "
            f"them (tools/compute_norm_stats.py --action-mode {cfg.action_mode})"
        )
    h = stats.meta.get("action_horizon")
    if h is not None and int(h) != cfg.action_horizon:
        raise ValueError(f"norm stats were computed for action_horizon={h}, the config uses {cfg.action_horizon}")
    need = ["state", "actions"] + (["wrench"] if cfg.normalize_wrench and src.wrench_key is not None else [])
    missing = [k for k in need if k not in stats]
    if missing:
        raise KeyError(f"norm stats lack keys {missing}; present: {sorted(stats.stats)}")
    for k in ("state", "actions"):
        if stats[k].dim != src.state_dim:
            raise ValueError(f"norm stats[{k!r}] have width {stats[k].dim}, the dataset's state has {src.state_dim}")
    recorded = robot_layout.layout_from_stats(stats)
    if recorded is not None and (recorded.arm_joints, recorded.grippers, recorded.action_columns) != (
        src.layout.arm_joints,
        src.layout.grippers,
        src.layout.action_columns,
    ):
        raise ValueError(
            f"norm stats were computed with state layout {recorded.to_dict()}, the data is read with "
            f"{src.layout.to_dict()} (data.robot / the label sidecar's robot): recompute them with the same robot"
        )


class FakeSource:
    """Random examples in the batch layout, a pure function of (seed, index); no dataset, no tokenizer."""

    def __init__(self, cfg: DataConfig, *, seed: int = 0, length: int = 1 << 20, vocab_size: int = 257_152,
                 prompt_dropout: float = 0.0):  # fmt: skip
        self.spec = cfg.spec()
        self.seed, self.length, self.vocab_size = int(seed), int(length), int(vocab_size)
        self.offsets = tuple(cfg.rtc_offsets)
        if not 0.0 <= prompt_dropout <= 1.0:
            raise ValueError(f"prompt_dropout must be in [0, 1], got {prompt_dropout}")
        self.prompt_dropout = float(prompt_dropout)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> dict:
        rng = np.random.default_rng((self.seed, int(i)))
        out = {}
        for k, s in self.spec.items():
            if isinstance(s, dict):
                out[k] = {c: _fake_leaf(rng, shape, dt, k, self.vocab_size) for c, (shape, dt) in s.items()}
            else:
                out[k] = _fake_leaf(rng, s[0], s[1], k, self.vocab_size)
        s_len = out["tokenized_prompt"].shape[0]
        n_tok = int(rng.integers(1, s_len + 1))
        out["tokenized_prompt_mask"] = np.arange(s_len) < n_tok
        out["tokenized_prompt"] = np.where(out["tokenized_prompt_mask"], out["tokenized_prompt"], 0).astype(np.int32)
        out["label_kind"] = rng.integers(0, NUM_LABEL_KINDS, size=2).astype(np.int32)
        w = rng.random(out["label_weights"].shape).astype(np.float32)
        out["label_weights"] = (w / w.sum(-1, keepdims=True) * (out["label_kind"] > 0)[:, None]).astype(np.float32)
        off = self.offsets[int(rng.integers(len(self.offsets)))]
        out["rtc_offset"] = np.int32(off)
        fv = fast_window_valid(off, out["fast_valid"].shape[-1])  # the newest min(4 i, W) samples exist at offset i
        out["fast_valid"] = np.broadcast_to(fv, out["fast_valid"].shape).copy()
        out["frame_index"] = np.int32(i % (1 << 31))
        if self.prompt_dropout > 0 and rng.random() < self.prompt_dropout:  # last draw: p = 0 stays bit-identical
            out["tokenized_prompt"], out["tokenized_prompt_mask"] = fake_null_prompt(s_len)
        return out


def fake_null_prompt(max_len: int) -> tuple[np.ndarray, np.ndarray]:
    """The null prompt of fake batches: token id 0 at the first `FAKE_NULL_LEN` slots, the rest padding."""
    return np.zeros((max_len,), np.int32), np.arange(max_len) < FAKE_NULL_LEN


def _fake_leaf(rng, shape, dtype, key, vocab):
    dtype = np.dtype(dtype)
    if dtype == np.uint8:
        return rng.integers(0, 256, size=shape, dtype=np.uint8)
    if dtype == np.bool_:
        return np.ones(shape, bool) if key in ("image_mask", "slow_valid") else rng.random(shape) < 0.9
    if dtype == np.int32:
        return rng.integers(0, vocab, size=shape).astype(np.int32)
    if key == "flow_mask":
        return np.ones(shape, np.float32)
    return rng.standard_normal(shape).astype(np.float32)


def to_global(batch: dict, mesh: jax.sharding.Mesh, data_sharding) -> dict:
    """Per-host numpy batch -> global jax.Arrays (leading axis = global batch) via make_array_from_process_local_data.

    data_sharding: a Sharding, or a PartitionSpec over `mesh` (e.g. P(("data", "fsdp"))) for the batch axis.
    """
    if isinstance(data_sharding, jax.sharding.PartitionSpec):
        data_sharding = jax.sharding.NamedSharding(mesh, data_sharding)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(data_sharding, np.asarray(x)), batch)

"""grain random-access source: one raw (unnormalized) training sample per anchor frame of a LeRobot dataset.

`LeRobotSource[i]` reads anchor frame `frames[i]` (global frame index) and returns numpy values:
  image          {slot: uint8 (h, w, 3)}      only cameras present in the dataset (and only if with_images)
  image_mask     {slot: bool ()}              all three slots; False for a missing camera
  state          f32 (A,)                     raw state, zero-padded from state_dim (16) to A (32)
  prompt         str                          subtask text ("subtask"; falls back to the task text when a frame has
                                              none) or the episode task text ("task"); atomic episodes record
                                              their templated atomic prompt as the subtask text and use it in
                                              both modes (family "atomic" in the episode meta); "label": the
                                              templated atomic prompt of the frame's FK label (`label_prompt`),
                                              else the subtask text (z_T: with `row_label_kinds`, every kept row
                                              has a label prompt)
  actions        f32 (H, A)                   chunk from the anchor, absolute or arm-joint deltas to state[anchor]
  action_is_pad  bool (H,)                    steps past the episode end (they repeat the last action)
  label_kind, label_weights, label_atoms, displacement, label_horizon   (see `amc_jax.data.labels`)
  wrench_slow    f32 (2, 120, C), slow_valid bool (2, 120)          C = 6 (+ state_dim when with_state)
  wrench_fast_all f32 (O, 2, 40, C), fast_valid_all bool (O, 2, 40)  one window per RTC offset in rtc_offsets
  wrench_future  f32 (2, F, C), future_valid bool (2, F)            only with future_samples = F > 0 (B1 targets)
  frame_index, episode_index  i32 ()

`row_label_kinds` keeps only the anchor frames where at least one arm's FK label kind is in the set (z_T trains on
rows with an atomic arm label: single, dual or hold, paper Sec. "Vision-Free Atomic Grounding"); None keeps all.

The RTC offset is chosen per example later (a seeded grain random_map in `transforms.SelectRtcOffset`), so this
source stays a pure function of the index. Window definitions: `amc_jax.data.chunks`.

Axis legend: H action horizon, A padded action width (32), O RTC offsets, C force-state channels, arm axis 2 =
[right, left].
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from collections.abc import Sequence

import numpy as np

from amc_jax.atoms import ARMS
from amc_jax.atoms import HOLD
from amc_jax.atoms import atom_prompt
from amc_jax.conventions import ACTION_DIM
from amc_jax.conventions import CAMERA_SLOTS
from amc_jax.conventions import FAST_SAMPLES
from amc_jax.conventions import NUM_LABEL_KINDS
from amc_jax.conventions import RTC_OFFSETS
from amc_jax.conventions import SAMPLES_PER_FRAME
from amc_jax.conventions import SLOT_OF_CAMERA
from amc_jax.conventions import SLOW_SAMPLES
from amc_jax.conventions import WRENCH_DIM
from amc_jax.conventions import LabelKind
from amc_jax.conventions import StateLayout
from amc_jax.data import chunks
from amc_jax.data import labels as labels_lib
from amc_jax.data import robot_layout
from amc_jax.data import validate
from amc_jax.lerobot import LeRobotDataset
from amc_jax.lerobot import select_episodes

__all__ = ["DEFAULT_CAMERA_MAP", "PROMPT_SOURCES", "LeRobotSource", "camera_map_pairs", "open_dataset"]

log = logging.getLogger(__name__)

WRIST_SLOTS = tuple(s for s in CAMERA_SLOTS if s != SLOT_OF_CAMERA["base"])
# Model slot -> dataset feature: the simulator records view v as `observation.images.{v}` (WORKSPACE "Dataset").
DEFAULT_CAMERA_MAP = tuple((slot, f"observation.images.{view}") for view, slot in SLOT_OF_CAMERA.items())
PROMPT_SOURCES = ("subtask", "task", "label")
DEFAULT_WRENCH_KEY = "observation.wrench"


def camera_map_pairs(camera_map) -> tuple[tuple[str, str | None], ...]:
    """The camera map as (slot, dataset camera or None) pairs, from either form it is written in.

    A mapping `{slot: camera}` (the form error messages print; on the command line
    `--set "data.camera_map={'base_0_rgb': 'observation.images.top', 'left_wrist_0_rgb': None}"`) or a sequence of
    (slot, camera) pairs (`[["base_0_rgb", "observation.images.top"]]`). A slot is a model slot (`base_0_rgb`,
    `left_wrist_0_rgb`, `right_wrist_0_rgb`) or its view (`base`, `left_wrist`, `right_wrist`); the camera is a
    dataset image feature (or a reader alias), or None: declared absent (zero image, mask False). A slot the map
    leaves out is absent too; a camera the map names must exist in the dataset."""
    if isinstance(camera_map, str):
        raise ValueError(
            f"camera_map must be a mapping {{slot: camera or None}} or (slot, camera) pairs, got the string "
            f"{camera_map!r} (quote the whole --set argument so the shell keeps the braces and quotes)"
        )
    items = camera_map.items() if isinstance(camera_map, Mapping) else camera_map
    out = []
    for item in items:
        if isinstance(item, str) or len(item) != 2:
            raise ValueError(f"camera_map: expected (slot, camera) pairs, got the entry {item!r}")
        slot, key = item
        slot = SLOT_OF_CAMERA.get(str(slot), str(slot))
        out.append((slot, None if key is None or str(key).lower() == "none" else str(key)))
    return tuple(out)


def open_dataset(root, *, image_keys=None):
    """Open a LeRobot v3.0 dataset with the project reader (`amc_jax.lerobot.LeRobotDataset`)."""
    return LeRobotDataset(root, image_keys=image_keys)


def _feature_shape(features: Mapping, key: str):
    f = features.get(key)
    if f is None:
        return None
    shape = f.get("shape") if isinstance(f, Mapping) else None
    return None if shape is None else tuple(int(s) for s in shape)


def _camera_error(cameras: dict, absent: dict, avail: Sequence[str]) -> str:
    """The unmapped-camera error, with a map to pass that uses the dataset's own cameras (or declares absence)."""
    used = {k for k in cameras.values() if k is not None and k not in absent.values()}
    spare = [k for k in avail if k not in used]
    suggest = {s: (k if s not in absent else (spare.pop(0) if spare else None)) for s, k in cameras.items()}
    return (
        f"cameras {absent} are not in the dataset (its image features: {list(avail)}): map each model slot to one of "
        f"them or declare it absent with None (zero image, mask False), e.g. "
        f'--set "data.camera_map={suggest}" (WORKSPACE "Dataset": the camera map); a slot the map leaves out is '
        "absent"
    )


class LeRobotSource:
    """Random-access source over the anchor frames of the selected episodes (grain RandomAccessDataSource)."""

    def __init__(
        self,
        dataset,
        *,
        splits: Sequence[str] | None = ("train",),
        families: Sequence[str] | None = None,
        camera_map: Mapping[str, str | None] | Sequence[Sequence[str | None]] = DEFAULT_CAMERA_MAP,
        with_images: bool = True,
        prompt_source: str = "subtask",
        action_mode: str = "delta",
        action_horizon: int = 50,
        action_dim: int = ACTION_DIM,
        labels: labels_lib.LabelSource | None = None,
        wrench_key: str | None = "observation.wrench",
        wrench_with_state: bool = True,
        slow_samples: int = SLOW_SAMPLES,
        fast_samples: int = FAST_SAMPLES,
        rtc_offsets: Sequence[int] = RTC_OFFSETS,
        future_samples: int = 0,
        state_key: str = "observation.state",
        action_key: str = "action",
        row_label_kinds: Sequence[int] | None = None,
        layout: StateLayout | None = None,
        limits: validate.StateLimits | None = None,
        name_holding_arms: bool = False,
    ):
        chunks.check_action_mode(action_mode)
        if prompt_source not in PROMPT_SOURCES:
            raise ValueError(f"prompt_source must be one of {PROMPT_SOURCES}, got {prompt_source!r}")
        self.dataset = dataset
        features = dict(getattr(dataset, "features", {}) or {})
        if not features:
            raise ValueError(f"{type(dataset).__name__} exposes no `features`: cannot check the keys it provides")
        self.prompt_source = prompt_source
        self.name_holding_arms = bool(name_holding_arms)
        self.action_mode = action_mode
        self.horizon = int(action_horizon)
        self.action_dim = int(action_dim)
        self.rtc_offsets = tuple(int(o) for o in rtc_offsets)
        self.slow_samples, self.fast_samples = int(slow_samples), int(fast_samples)
        self.future_samples = int(future_samples)

        # whole columns in memory: small next to images, and random access into parquet would dominate otherwise
        self._states = self._load_column(dataset, features, state_key, ndim=2)
        self.state_dim = self._states.shape[1]
        if self.state_dim > self.action_dim:
            raise ValueError(f"{state_key!r}: state width {self.state_dim} exceeds the action width {self.action_dim}")
        where = f"dataset {getattr(dataset, 'root', '')}".strip()
        if layout is None:
            layout = robot_layout.resolve_layout(self.state_dim, where=where)
        if layout.state_dim != self.state_dim:
            raise ValueError(
                f"{where}: {state_key!r} is {self.state_dim} wide, the robot spec's state_columns lay out "
                f"{layout.state_dim} columns"
            )
        self.layout = layout
        robot_layout.check_fps(getattr(dataset, "info", None) or {}, where)
        actions = self._load_column(dataset, features, action_key, ndim=2)
        if layout.action_columns is not None:  # the spec's action_columns: reorder into the state's column order
            need = max(c for c in layout.action_columns if c is not None) + 1
            if actions.shape[1] < need:
                raise ValueError(
                    f"{action_key!r}: the spec's action_columns need {need} columns, found {actions.shape}"
                )
            actions = layout.actions_to_state_order(actions)[:, : self.state_dim]
        if actions.shape[1] < self.state_dim or actions.shape[1] > self.action_dim:
            raise ValueError(
                f"{action_key!r}: expected width in [{self.state_dim}, {self.action_dim}] (state layout, padded), "
                f"found shape {actions.shape}"
            )
        self._actions = np.zeros((len(actions), self.action_dim), np.float32)
        self._actions[:, : actions.shape[1]] = actions
        self._delta_mask = self.layout.delta_mask() if action_mode == "delta" else None

        self._wrench = None
        self.wrench_channels = WRENCH_DIM + (self.state_dim if wrench_with_state else 0)
        self._with_state = bool(wrench_with_state)
        # The default key absent: a dataset without wrench (force route off); a key named on purpose must exist.
        if wrench_key == DEFAULT_WRENCH_KEY and wrench_key not in features:
            if future_samples:
                raise robot_layout.NoWrenchError(
                    f"{where} has no wrench stream {wrench_key!r} (features: {sorted(features)}): B1 forecasts the "
                    "wrench and B2 adapts to it, so these stages need one; z_T and z_M train without it"
                )
            log.info("%s has no wrench stream %r: force windows are zero and invalid (force route off)",
                     where, wrench_key)  # fmt: skip
            wrench_key = None
        self.wrench_key = wrench_key
        if wrench_key is not None:
            w = self._load_column(dataset, features, wrench_key, ndim=4,
                                  hint=" (a dataset without wrench: set DataConfig.wrench_key=None)")  # fmt: skip
            if w.shape[1:] != (SAMPLES_PER_FRAME, 2, WRENCH_DIM):
                raise ValueError(
                    f"{wrench_key!r}: expected shape (N, {SAMPLES_PER_FRAME}, 2, {WRENCH_DIM}), found {w.shape}"
                )
            self._wrench = w
        self.limits = validate.check_columns(dataset, states=self._states, actions=actions, wrench=self._wrench,
                                             state_key=state_key, action_key=action_key, wrench_key=wrench_key,
                                             limits=limits)  # fmt: skip

        self.cameras: dict[str, str | None] = {}
        for slot, key in camera_map_pairs(camera_map):
            if slot not in CAMERA_SLOTS:
                raise KeyError(f"camera_map: unknown slot {slot!r}; slots are {CAMERA_SLOTS}")
            self.cameras[slot] = key
        for slot in CAMERA_SLOTS:
            self.cameras.setdefault(slot, None)
        self.with_images = bool(with_images)
        if self.with_images:
            aliases = set(getattr(dataset, "image_keys", None) or ())  # the reader may rename cameras
            absent = {s: k for s, k in self.cameras.items() if k is not None and k not in set(features) | aliases}
            if absent:
                avail = [
                    k for k, f in features.items() if isinstance(f, Mapping) and f.get("dtype") in ("video", "image")
                ]
                raise ValueError(_camera_error(self.cameras, absent, avail or sorted(aliases)))

        n = int(dataset.num_frames)
        if len(self._states) != n or len(self._actions) != n:
            raise ValueError(f"columns have {len(self._states)} / {len(self._actions)} rows, dataset has {n} frames")
        self.labels = labels if labels is not None else labels_lib.NoLabels(n)
        if len(self.labels) != n:
            raise ValueError(f"label source has {len(self.labels)} frames, the dataset has {n}")

        self.episodes = select_episodes(dataset, splits=splits, families=families)
        if not self.episodes:
            raise ValueError(f"no episodes with split in {splits} and family in {families}")
        frames, eps, starts, stops = [], [], [], []
        for ep in self.episodes:
            a, b = (int(v) for v in dataset.episode_bounds(ep))
            frames.append(np.arange(a, b))
            eps.append(np.full(b - a, ep))
            starts.append(np.full(b - a, a))
            stops.append(np.full(b - a, b))
        self._frames = np.concatenate(frames).astype(np.int64)
        self._eps = np.concatenate(eps).astype(np.int64)
        self._starts = np.concatenate(starts).astype(np.int64)
        self._stops = np.concatenate(stops).astype(np.int64)
        self.row_label_kinds = None if row_label_kinds is None else tuple(int(k) for k in row_label_kinds)
        self.rows_before_label_filter = len(self._frames)  # anchor frames of the split before `row_label_kinds`
        if self.row_label_kinds is not None:
            self._keep_labeled_rows(labels, splits, families)
        self._task_text = {ep: self._episode_task(ep) for ep in self.episodes}
        self._atomic = {ep for ep in self.episodes if dataset.episode_meta(ep).get("family") == "atomic"}
        self._subtasks = self._subtask_table()
        self._check_texts(where)

    # ---------------------------------------------------------------- construction helpers
    def _keep_labeled_rows(self, labels, splits, families) -> None:
        """Drop the anchor frames where no arm's label kind is in `row_label_kinds`."""
        bad = [k for k in self.row_label_kinds if not 0 <= k < NUM_LABEL_KINDS]
        if bad or not self.row_label_kinds:
            raise ValueError(
                f"row_label_kinds must be a non-empty set of label kinds in [0, {NUM_LABEL_KINDS}), "
                f"got {self.row_label_kinds}"
            )
        if labels is None:
            raise ValueError(
                f"row_label_kinds={self.row_label_kinds} keeps rows by their FK label, but no labels were given "
                "(write the sidecar with `python -m amc_jax.labels`)"
            )
        column = getattr(self.labels, "column", None)
        if column is not None:
            kinds = np.asarray(column("label_kind"))[self._frames]
        else:
            kinds = np.stack([np.asarray(self.labels.get(int(f))["label_kind"]) for f in self._frames])
        keep = np.isin(kinds, self.row_label_kinds).any(axis=-1)
        if not keep.any():
            raise ValueError(
                f"no frame of the episodes with split in {splits} and family in {families} has an arm label kind in "
                f"{self.row_label_kinds} (kinds: 0 none, 1 single, 2 dual, 3 drop, 4 hold): the FK labels found no "
                "atomic motion in this data (see the label counts `python -m amc_jax.labels` prints)"
            )
        for name in ("_frames", "_eps", "_starts", "_stops"):
            setattr(self, name, getattr(self, name)[keep])

    @staticmethod
    def _load_column(dataset, features: Mapping, key: str, ndim: int, hint: str = "") -> np.ndarray:
        if key not in features:
            raise KeyError(f"dataset has no feature {key!r}; features: {sorted(features)}{hint}")
        col = np.asarray(dataset.column(key), dtype=np.float32)
        if col.ndim != ndim:
            expect = _feature_shape(features, key)
            raise ValueError(f"{key!r}: expected a {ndim}-D column (N, *{expect}), found shape {col.shape}")
        return col

    def _episode_task(self, ep: int) -> str:
        meta = self.dataset.episode_meta(ep)
        tasks = meta.get("tasks", meta.get("task"))
        if isinstance(tasks, list | tuple):
            tasks = tasks[0] if tasks else ""
        return str(tasks or "")

    def _subtask_table(self):
        """Per-frame subtask text as (index array, strings), if the dataset exposes them; else None (read lazily).

        A `subtask_index` column without `meta/subtasks.parquet` (LeRobot's `aggregate_datasets` drops the table)
        warns, naming the file: every prompt then falls back to the episode task text."""
        ds = self.dataset
        names = getattr(ds, "subtasks", None)
        if names is None:
            return None
        try:
            idx = np.asarray(ds.column("subtask_index"), dtype=np.int64)
        except (KeyError, ValueError):
            return None
        root = getattr(ds, "root", None)
        table = f"{root}/meta/subtasks.parquet" if root is not None else "meta/subtasks.parquet"
        if not len(names):
            if self.prompt_source != "task":
                log.warning(
                    "the data has a subtask_index column but %s is missing: the subtask texts are unknown, so every "
                    "prompt is the episode task text (restore the table, or set data.prompt_source='task' to say so)",
                    table,
                )
            return idx, []
        sel = idx[self._frames]
        bad = np.flatnonzero((sel < 0) | (sel >= len(names)))
        if len(bad):
            f = int(self._frames[bad[0]])
            raise ValueError(
                f"frame {f} (episode {int(self._eps[bad[0]])}) has subtask_index {int(idx[f])}, but {table} holds "
                f"{len(names)} subtasks ({len(bad)} frames out of range)"
            )
        return idx, [str(s) for s in names]

    def _check_texts(self, where: str) -> None:
        """Unknown task indices are an error; frames whose prompt text is empty are counted in a warning."""
        ds = self.dataset
        tasks = getattr(ds, "tasks", None)
        root = getattr(ds, "root", None)
        if tasks is not None and "task_index" in (getattr(ds, "features", None) or {}):
            t = np.asarray(ds.column("task_index"), dtype=np.int64)[self._frames]
            bad = np.flatnonzero((t < 0) | (t >= len(tasks)))
            if len(bad):
                raise ValueError(
                    f"{where}: frame {int(self._frames[bad[0]])} has task_index {int(t[bad[0]])}, but "
                    f"{root}/meta/tasks.parquet holds {len(tasks)} tasks ({len(bad)} frames out of range)"
                )
        if self.prompt_source == "label" or self._subtasks is None:
            return
        idx, names = self._subtasks
        empty_sub = np.ones(len(self._frames), bool) if not names else ~np.array([bool(n.strip()) for n in names])[
            idx[self._frames]]  # fmt: skip
        empty_task = np.array([not self._task_text[int(e)].strip() for e in self._eps])
        both = empty_task & (empty_sub | (self.prompt_source == "task"))
        if both.any():
            log.warning(
                "%s: %d of %d frames have an empty prompt (no subtask text in %s/meta/subtasks.parquet and no "
                "episode task in %s/meta/tasks.parquet): the model sees only the state there",
                where, int(both.sum()), len(both), root, root,
            )  # fmt: skip

    # ---------------------------------------------------------------- access
    def __len__(self) -> int:
        return len(self._frames)

    def __repr__(self) -> str:
        return (
            f"LeRobotSource({len(self)} frames, {len(self.episodes)} episodes, action_mode={self.action_mode!r}, "
            f"prompt_source={self.prompt_source!r}, images={self.with_images}, row_label_kinds={self.row_label_kinds})"
        )

    @property
    def frames(self) -> np.ndarray:
        """Global frame index of each source index."""
        return self._frames

    @property
    def raw_states(self) -> np.ndarray:
        """The whole (N, state_dim) state column, unnormalized."""
        return self._states

    @property
    def raw_actions(self) -> np.ndarray:
        """The whole (N, action_dim) action column (zero-padded to action_dim), unnormalized."""
        return self._actions

    @property
    def delta_mask(self) -> np.ndarray | None:
        return self._delta_mask

    def prompt(self, i: int) -> str:
        f, ep = int(self._frames[i]), int(self._eps[i])
        if self.prompt_source == "label":
            text = label_prompt(self.labels.get(f), name_holding_arms=self.name_holding_arms)
            if text:
                return text
            return self._subtask_or_task(f, ep)
        return self._subtask_or_task(f, ep)

    def _subtask_or_task(self, f: int, ep: int) -> str:
        task = self._task_text[ep]
        if self.prompt_source == "task" and ep not in self._atomic:
            return task  # atomic episodes keep their atomic prompt: their task text names no motion
        if self._subtasks is not None:
            idx, names = self._subtasks
            k = int(idx[f])
            text = names[k] if 0 <= k < len(names) else ""
        else:
            text = str(self.dataset.frame(f, keys=["subtask"]).get("subtask", "") or "")
        return text if text.strip() else task

    def __getitem__(self, i: int) -> dict:
        i = int(i)
        if not 0 <= i < len(self):
            raise IndexError(f"source index {i} out of range [0, {len(self)})")
        f, ep, a, b = (int(v[i]) for v in (self._frames, self._eps, self._starts, self._stops))
        out: dict = {"frame_index": np.int32(f), "episode_index": np.int32(ep)}

        images, masks = {}, {}
        for slot, key in self.cameras.items():
            present = self.with_images and key is not None
            masks[slot] = np.bool_(present)
            if present:
                img = np.asarray(self.dataset.images(key, [f])[0])
                if img.ndim != 3 or img.shape[-1] != 3 or img.dtype != np.uint8:
                    raise ValueError(f"{key!r}: expected a uint8 (h, w, 3) image, found {img.dtype} {img.shape}")
                images[slot] = img
        out["image"], out["image_mask"] = images, masks

        state = np.zeros(self.action_dim, np.float32)
        state[: self.state_dim] = self._states[f]
        out["state"] = state
        out["prompt"] = self.prompt(i)

        chunk, is_pad = chunks.action_chunks(self._actions, self._states, np.array([f]), a, b, self.horizon,
                                             self._delta_mask)  # fmt: skip
        out["actions"], out["action_is_pad"] = chunk[0], is_pad[0]
        out.update(self.labels.get(f))

        if self._wrench is not None:
            ws, vs = chunks.slow_window(self._wrench, self._states, f, a, self.slow_samples, self._with_state)
            fast = [
                chunks.fast_window(self._wrench, self._states, f, b, o, self.fast_samples, self._with_state)
                for o in self.rtc_offsets
            ]
            out["wrench_slow"], out["slow_valid"] = ws, vs
            out["wrench_fast_all"] = np.stack([x for x, _ in fast])
            out["fast_valid_all"] = np.stack([v for _, v in fast])
            if self.future_samples:
                out["wrench_future"], out["future_valid"] = chunks.future_window(
                    self._wrench, self._states, f, b, self.future_samples, self._with_state
                )
        return out


def label_prompt(label: dict, *, name_holding_arms: bool = False) -> str:
    """Templated atomic prompt from one frame's FK label, in the simulation's wording (amc_jax.atoms.atom_prompt).

    Arms with a single or dual label are named (right first; a dual arm names both atoms in atom order, as the
    simulation's atomic episodes and the steering protocol word a pair, whatever their FK probability order); "" when
    no arm carries a usable label (none / drop). An arm that holds is named when no arm moves, and with
    `name_holding_arms` also beside a moving arm ("move the right arm up and hold the left arm still"), as the
    authors' template names every annotated arm; without it the prompt says nothing of the holding arm, whose hold
    target z_T then has to read from the state alone.
    """
    kind, atom_idx = np.asarray(label["label_kind"]), np.asarray(label["label_atoms"])
    kinds = [int(k) for k in kind]
    moving = any(k in (LabelKind.SINGLE, LabelKind.DUAL) for k in kinds)
    parts = []
    for arm, name in enumerate(ARMS):
        if kinds[arm] in (LabelKind.SINGLE, LabelKind.DUAL):
            parts += [atom_prompt({name: int(k)}) for k in sorted(int(k) for k in atom_idx[arm] if k >= 0)]
        elif kinds[arm] == LabelKind.HOLD and (name_holding_arms or not moving):
            parts.append(atom_prompt({name: HOLD}))
    return " and ".join(parts)

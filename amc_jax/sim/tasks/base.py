"""Task interface of the built-in simulation: a randomized layout, scene objects, a scripted expert, progress.

A task family (atomic, fruit, plug, vase) is a `Task` subclass. `SimEnv` samples a `Layout` from the task with a
seeded generator, builds the scene (robot + table + cameras + `Task.add_objects`), and either runs the task's
scripted expert (data generation) or a policy (closed-loop evaluation). `Task.progress` reads physics only.

Action and state layout (SPEC): [q_L(7), g_L, q_R(7), g_R], g in [0, 1] with 1 = fully open.
"""

from __future__ import annotations

import abc
import dataclasses
import json
import os
import sys
from collections.abc import Iterator
from typing import Any

# Headless Linux: offscreen EGL (stack.md). MuJoCo fixes its GL backend when first imported, so set it first.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from amc_jax.sim import vocab

SPLITS = ("train", "ood")


@dataclasses.dataclass(frozen=True)
class Layout:
    """JSON-able description of one randomized scene instance.

    params holds task-specific values (object poses, colours, order, atomic commands); it must contain only
    JSON types (numbers, strings, lists, dicts, bools, None) so that a layout can be stored with an episode.
    """

    family: str
    split: str
    seed: int
    params: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.split not in SPLITS:
            raise ValueError(f"Layout.split must be one of {SPLITS}, got {self.split!r}")
        if self.family not in vocab.FAMILIES:
            raise ValueError(f"Layout.family must be one of {vocab.FAMILIES}, got {self.family!r}")

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True, default=_json_default)

    @classmethod
    def from_json(cls, text: str) -> Layout:
        d = json.loads(text)
        return cls(family=d["family"], split=d["split"], seed=int(d["seed"]), params=d.get("params", {}))


def _json_default(x: Any):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"Layout params must be JSON-able; got {type(x).__name__}")


class Task(abc.ABC):
    """One task family. Subclasses set `family` and `max_points` and implement the abstract methods.

    max_steps bounds an episode (30 Hz steps) for both the expert and closed-loop evaluation.
    """

    family: str = ""
    max_points: float = 1.0
    max_steps: int = 600

    @abc.abstractmethod
    def sample_layout(self, rng: np.random.Generator, split: str) -> Layout:
        """A random layout of this family; split "ood" draws from the held-out region (never seen in train)."""

    def add_objects(self, spec: mujoco.MjSpec, layout: Layout) -> None:  # noqa: B027 - optional hook
        """Add this layout's bodies, geoms and sites to spec.worldbody (world frame: table top at TABLE_TOP_Z)."""

    def initial_qpos(self, robot_q: np.ndarray, layout: Layout) -> np.ndarray:
        """Robot start configuration (16-D state layout, grippers in [0, 1]); default: the home pose unchanged."""
        return robot_q

    @abc.abstractmethod
    def expert(self, env, layout: Layout, rng: np.random.Generator) -> Iterator[tuple[str, np.ndarray]]:
        """Yield (subtask_text, action16) once per 30 Hz step; reads live state from env (a `SimEnv`, which imports
        this module, hence no annotation) between yields."""

    @abc.abstractmethod
    def progress(self, env, layout: Layout) -> float:
        """Points earned so far (0 .. max_points), from the physics state only."""

    def classify_split(self, layout: Layout) -> str | None:
        """Which region ("train" / "ood") the layout's params fall in, judged from params alone (not layout.split).

        Tests use it to check that OOD layouts never occur in the train split; None = not implemented.
        A family that defines a static `is_ood_layout(layout) -> bool` predicate gets this for free.
        """
        predicate = getattr(self, "is_ood_layout", None)
        if predicate is None:
            return None
        return "ood" if predicate(layout) else "train"

    def task_text(self, layout: Layout) -> str:
        return vocab.TASK_TEXT[self.family]

    def for_episode(self, index: int) -> Task:
        """The task that generates the index-th episode of this family in a dataset (the generator numbers them);
        default: this task. A family whose episodes follow a schedule (atomic: balanced atom coverage) returns a
        task bound to that episode's entry."""
        del index
        return self

    def success(self, env, layout: Layout) -> bool:
        return self.progress(env, layout) >= self.max_points - 1e-9

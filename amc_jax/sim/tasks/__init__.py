"""Task families of the built-in simulation; `make_task(name)` finds a family by name.

Each family lives in `amc_jax/sim/tasks/<family>.py` and defines one `Task` subclass whose `family` attribute is the
module's name; it is found by import, so a family module needs no registration call.
"""

from __future__ import annotations

import importlib
import inspect

from amc_jax.sim import vocab
from amc_jax.sim.tasks.base import SPLITS
from amc_jax.sim.tasks.base import Layout
from amc_jax.sim.tasks.base import Task

__all__ = ["SPLITS", "Layout", "Task", "make_task", "available_families"]


def make_task(name: str | Task) -> Task:
    """A fresh task object for family `name` ("atomic", "fruit", "plug", "vase")."""
    if isinstance(name, Task):
        return name
    if name not in vocab.FAMILIES:
        raise ValueError(f"unknown task family {name!r}; known: {vocab.FAMILIES}")
    try:
        module = importlib.import_module(f"amc_jax.sim.tasks.{name}")
    except ModuleNotFoundError as e:
        if e.name == f"amc_jax.sim.tasks.{name}":
            raise ValueError(f"task family {name!r} is not implemented yet (no amc_jax/sim/tasks/{name}.py)") from e
        raise
    classes = [
        obj
        for obj in vars(module).values()
        if inspect.isclass(obj) and issubclass(obj, Task) and not inspect.isabstract(obj) and obj.family == name
    ]
    if len(classes) != 1:
        raise ValueError(f"amc_jax.sim.tasks.{name} must define exactly one Task subclass with family={name!r}")
    return classes[0]()


def available_families() -> tuple[str, ...]:
    """Families whose module imports (used by the generator's --task all)."""
    out = []
    for name in vocab.FAMILIES:
        try:
            make_task(name)
        except ValueError:
            continue
        out.append(name)
    return tuple(out)

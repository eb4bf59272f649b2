"""A tiny example config (for tests and docs only): nested frozen dataclasses, get_config(arg), validation.

Self-contained for the example's sake; real configs import their dataclass types from amc_jax (see the
amc_jax.config docstring: classes defined in a config file do not unpickle in spawned workers).

python -m <entry point> --config _example.py:tiny --set optim.lr_peak=1e-4 --set mesh_shape=1,8
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from amc_jax.config import parse_arg


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr_peak: float = 2.5e-5
    lr_min: float = 2.5e-6
    warmup_steps: int = 1000
    schedule: Literal["cosine", "constant"] = "cosine"

    def __post_init__(self):
        if not 0 < self.lr_min <= self.lr_peak:
            raise ValueError(f"need 0 < lr_min <= lr_peak, got lr_min={self.lr_min}, lr_peak={self.lr_peak}")


@dataclasses.dataclass(frozen=True)
class LossConfig:
    two_way_weight: float = 0.10
    top2_weight: float = 0.10
    dct_modes: int = 3
    hinge_free_deg: float | None = 20.0


@dataclasses.dataclass(frozen=True)
class ExampleConfig:
    name: str = "example"
    steps: int = 25_000
    batch_size: int = 256
    use_images: bool = False
    mesh_shape: tuple[int, ...] = (1, -1)
    optim: OptimConfig = OptimConfig()
    loss: LossConfig = LossConfig()
    init_from: str | None = None

    def __post_init__(self):
        if self.steps < 0:
            raise ValueError(f"steps must be >= 0, got {self.steps}")


def get_config(arg: str | None = None) -> ExampleConfig:
    a = parse_arg(arg, variant="full", steps=0, images=False)
    cfg = ExampleConfig(use_images=a.images)
    if a.variant == "tiny":
        cfg = dataclasses.replace(cfg, steps=10, batch_size=2, optim=OptimConfig(warmup_steps=2))
    elif a.variant != "full":
        raise ValueError(f"unknown variant {a.variant!r}; expected 'full' or 'tiny'")
    if a.steps:
        cfg = dataclasses.replace(cfg, steps=a.steps)
    return cfg

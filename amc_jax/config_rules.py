"""Numeric rules of the training configs, in one table: every numeric field that has a valid range has a rule here.

`check(cfg)` walks a config dataclass tree (TrainConfig with its `data`, `loss` and `optim` sections, or a
DataConfig alone) and raises `amc_jax.config.FieldError` naming the dotted key of the first value that breaks a rule:

- every float anywhere in the tree is finite (a nan / inf learning rate, weight, angle or margin never makes sense);
- per-field bounds (`RULES`, by class name so this module imports none of the config classes);
- rules spanning fields (`CROSS`): min_lr <= peak_lr, warmup_steps < num_steps, loss.free_angle_deg <= the
  model's theta_max, ...

TrainConfig and DataConfig call it first thing in `__post_init__`, so a bad value fails at construction, which is
before any data or model work, and every `--set` override goes through it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

from amc_jax.config import FieldError

__all__ = ["Bound", "CROSS", "RULES", "check"]


@dataclasses.dataclass(frozen=True)
class Bound:
    """lo <= v <= hi (strict with lo_open / hi_open); None is allowed when the field is Optional."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def ok(self, v) -> bool:
        if self.lo is not None and not (v > self.lo if self.lo_open else v >= self.lo):
            return False
        return self.hi is None or (v < self.hi if self.hi_open else v <= self.hi)

    def text(self) -> str:
        if self.lo is not None and self.hi is not None:
            return f"in {'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"
        if self.lo is not None:
            return f"{'>' if self.lo_open else '>='} {self.lo:g}"
        return f"{'<' if self.hi_open else '<='} {self.hi:g}"


AT_LEAST_1 = Bound(1)
NON_NEG = Bound(0)
POSITIVE = Bound(0, lo_open=True)
UNIT = Bound(0, 1)
UNIT_OPEN = Bound(0, 1, hi_open=True)
ANGLE_DEG = Bound(0, 180)

RULES: dict[str, dict[str, Bound]] = {
    "TrainConfig": {
        "batch_size": AT_LEAST_1,
        "num_steps": AT_LEAST_1,
        "peak_lr": POSITIVE,
        "min_lr": NON_NEG,
        "warmup_steps": NON_NEG,
        "log_interval": AT_LEAST_1,
        "save_interval": AT_LEAST_1,
        "keep_checkpoints": AT_LEAST_1,
        "seed": Bound(0, 2**31 - 2),  # the data pipeline also uses seed + 1
        "fsdp": AT_LEAST_1,
        "ema_decay": UNIT_OPEN,
        "cf_from_frac": UNIT,
        "stabilize_from_frac": UNIT,
        "xla_opt_level": Bound(0, 3),
        "min_fsdp_bytes": NON_NEG,
        "num_processes": AT_LEAST_1,
        "process_id": NON_NEG,
        "guidance": POSITIVE,
    },
    "DataConfig": {
        "action_horizon": AT_LEAST_1,
        "action_dim": AT_LEAST_1,
        "max_token_len": AT_LEAST_1,
        "wrench_channels": Bound(6),
        "future_samples": NON_NEG,
        "dct_k": AT_LEAST_1,
        "num_workers": NON_NEG,
        "worker_buffer_size": AT_LEAST_1,
        "read_threads": NON_NEG,
        "read_buffer": NON_NEG,
        "fake_len": AT_LEAST_1,
        "prompt_dropout": UNIT,
    },
    "LossConfig": {
        "tau": POSITIVE,
        "w_two_way": NON_NEG,
        "w_top2": NON_NEG,
        "w_teacher": NON_NEG,
        "hold_row_weight": NON_NEG,
        "w_top5": NON_NEG,
        "w_cone": NON_NEG,
        "free_angle_deg": ANGLE_DEG,
        "w_cf": NON_NEG,
        "cf_margin": NON_NEG,
        "b1_beta": POSITIVE,
        "b1_channels": Bound(1, 6),
        "w_b2_nf_hinge": NON_NEG,
        "b2_nf_margin": NON_NEG,
    },
    "OptimConfig": {
        "b1": UNIT_OPEN,
        "b2": UNIT_OPEN,
        "eps": POSITIVE,
        "weight_decay": NON_NEG,
        "clip_norm": POSITIVE,
    },
}


# A cross rule returns (the keys involved, primary first; the message) or None.
Broken = tuple[tuple[str, ...], str] | None


def _train_cross(c) -> Broken:
    # The free cone sits inside the hard cap of each spherical update (the hinges are 0 inside free_angle_deg).
    bound = min(c.model.theta_max_deg, c.model.force_theta_max_deg)
    if c.loss.free_angle_deg > bound:
        msg = (f"loss.free_angle_deg={c.loss.free_angle_deg:g} must be <= the updates' bound "
               f"min(model.theta_max_deg, model.force_theta_max_deg)={bound:g}")  # fmt: skip
        return ("loss.free_angle_deg", "model.theta_max_deg", "model.force_theta_max_deg"), msg
    if c.min_lr > c.peak_lr:
        msg = f"min_lr={c.min_lr:g} must be <= peak_lr={c.peak_lr:g} (the schedule decays to min_lr)"
        return ("min_lr", "peak_lr"), msg
    if c.warmup_steps >= c.num_steps:
        return ("warmup_steps", "num_steps"), f"warmup_steps={c.warmup_steps} must be < num_steps={c.num_steps}"
    return None


def _data_cross(c) -> Broken:
    if c.dct_k > c.action_horizon:
        return ("dct_k", "action_horizon"), f"dct_k={c.dct_k} must be <= action_horizon={c.action_horizon}"
    for o in c.rtc_offsets:
        if not 0 <= o <= c.action_horizon:
            msg = f"RTC offset {o} outside [0, action_horizon={c.action_horizon}] (rtc_offsets)"
            return ("rtc_offsets", "action_horizon"), msg
    if len(c.image_size) != 2 or min(c.image_size) < 1:
        return ("image_size",), f"image_size must be (h, w) with sides >= 1, got {c.image_size}"
    return None


CROSS: dict[str, Callable[[Any], Broken]] = {
    "TrainConfig": _train_cross,
    "DataConfig": _data_cross,
}


def _non_finite(v) -> bool:
    if isinstance(v, float):
        return not math.isfinite(v)
    if isinstance(v, tuple | list):
        return any(_non_finite(x) for x in v)
    return False


def check(cfg: Any, prefix: str = "") -> None:
    """Raise FieldError (key relative to `cfg`, under `prefix`) for the first value of the tree that breaks a rule."""
    name = type(cfg).__name__
    rules = RULES.get(name, {})
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            check(v, f"{key}.")
            continue
        if _non_finite(v):
            raise FieldError(key, f"{key}={v} must be finite")
        rule = rules.get(f.name)
        if rule is not None and v is not None and not isinstance(v, bool) and not rule.ok(v):
            raise FieldError(key, f"{key}={v} must be {rule.text()}")
    cross = CROSS.get(name)
    bad = cross(cfg) if cross is not None else None
    if bad is not None:
        (key, *related), msg = bad
        raise FieldError(f"{prefix}{key}", f"{prefix}{msg}", tuple(f"{prefix}{k}" for k in related))

"""AdamW with per-stage warmup-cosine schedules and mask-based freezing (SPEC section 3, paper Sec. Training).

Paper schedules (peak -> minimum, warmup steps; the table is `amc_jax.training.stages.STAGES`): z_T / z_M 2.5e-5 ->
2.5e-6, 1000; B1 1e-4 -> 1e-5, 300; B2 5e-6 -> 1e-6, 200; cosine annealing over the stage's steps. AdamW constants
follow openpi's pi0.5 fine-tuning defaults (b1 0.9, b2 0.95, eps 1e-8, weight decay 1e-10, global-norm clip 1.0).

Freezing (stack.md "optax: freezing"): the optimizer is an `optax.multi_transform` over the labels "trainable" /
"frozen" with `optax.set_to_zero()` for frozen leaves, so frozen leaves carry no Adam moments and no weight decay
touches them (`chain(freeze, adamw)` would decay them; `optax.masked` alone would pass raw gradients through). The
gradient clip sits inside the trainable branch, so the global norm is that of the trainable gradients only.

Per-group learning rates (`OptimConfig.lr_scale`, issue 27): `(("amc/codebook", 10.0), ...)` multiplies the AdamW
update of every leaf whose "/"-joined path starts with the prefix, i.e. that group trains at k times the schedule's
rate (AdamW's update is linear in the rate; weight decay scales with it too, as it would with a separate optimizer).
The paper trains everything at one rate; at the tiny variant's few hundred z_T updates the codebooks barely leave
their draw while the heads move (experiments/grounding), which a separate codebook rate is the usual answer to.

Fused update (`OptimConfig.fused`, issue 29): the trainable branch (clip + AdamW) runs on one flat fp32 vector
(`optax.flatten`): the global norm is one reduction and the moment / parameter updates one elementwise pass instead
of one per parameter array. The same arithmetic (tests: equal to the per-array update), stored as two flat moment
vectors, so a checkpoint written with one setting does not restore with the other. A flat vector has no per-array
sharding: fused needs fsdp=1 (data parallel), which `TrainConfig` checks.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from amc_jax.typing import Params
from amc_jax.typing import PyTree

__all__ = [
    "OptimConfig",
    "ScheduleConfig",
    "count_state_leaves",
    "ema_update",
    "lr_scale_tree",
    "make_optimizer",
    "make_schedule",
]

TRAINABLE = "trainable"
FROZEN = "frozen"


@dataclasses.dataclass(frozen=True)
class ScheduleConfig:
    """Linear warmup from peak/(warmup+1) to `peak_lr`, then cosine decay to `min_lr` at `decay_steps`."""

    peak_lr: float = 2.5e-5
    min_lr: float = 2.5e-6
    warmup_steps: int = 1000
    decay_steps: int = 25_000  # usually the stage's number of steps

    def __post_init__(self):
        if not (self.peak_lr > 0 and self.min_lr >= 0):
            raise ValueError(f"need peak_lr > 0 and min_lr >= 0, got {self.peak_lr}, {self.min_lr}")
        if self.warmup_steps < 0 or self.decay_steps <= self.warmup_steps:
            raise ValueError(
                f"need 0 <= warmup_steps < decay_steps, got warmup_steps={self.warmup_steps}, "
                f"decay_steps={self.decay_steps}"
            )


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """AdamW constants (openpi pi0.5 defaults)."""

    b1: float = 0.9
    b2: float = 0.95
    eps: float = 1e-8
    weight_decay: float = 1e-10
    clip_norm: float = 1.0
    # (parameter path prefix, multiplier of the learning rate) pairs; the first matching prefix wins, a prefix that
    # matches no parameter is an error (a typo would silently train at the base rate)
    lr_scale: tuple[tuple[str, float], ...] = ()
    # the lr_scale factors hold for the first N updates, then every group trains at the schedule's rate (None:
    # always): a codebook held still while the heads first align to it (issue 27, experiments/grounding)
    lr_scale_steps: int | None = None
    # clip + AdamW over one flat vector of the trainable parameters (one fused pass; needs fsdp=1)
    fused: bool = False

    def __post_init__(self):
        if self.lr_scale_steps is not None and self.lr_scale_steps < 1:
            raise ValueError(f"optim.lr_scale_steps must be >= 1 or None, got {self.lr_scale_steps}")
        for item in self.lr_scale:
            if len(item) != 2 or not isinstance(item[0], str) or not item[0]:
                raise ValueError(f"optim.lr_scale items are (path prefix, factor) pairs, got {item!r}")
            if not (isinstance(item[1], int | float) and item[1] >= 0 and item[1] == item[1]):
                raise ValueError(f"optim.lr_scale factor of {item[0]!r} must be a number >= 0, got {item[1]!r}")


def make_schedule(cfg: ScheduleConfig) -> optax.Schedule:
    """Warmup-cosine learning-rate schedule (paper: cosine annealing with the per-stage warmup)."""
    return optax.warmup_cosine_decay_schedule(
        init_value=cfg.peak_lr / (cfg.warmup_steps + 1),
        peak_value=cfg.peak_lr,
        warmup_steps=cfg.warmup_steps,
        decay_steps=cfg.decay_steps,
        end_value=cfg.min_lr,
    )


def make_optimizer(
    schedule: optax.Schedule | float, mask: PyTree, cfg: OptimConfig = OptimConfig()
) -> optax.GradientTransformation:
    """AdamW over the leaves where `mask` is True; leaves where it is False are frozen and carry no state.

    `mask` is a pytree of Python bools with the structure of the parameters (e.g. `stages.trainable_mask`).
    The gradient-norm clip is applied to the trainable gradients only.
    """
    leaves = jax.tree.leaves(mask)
    if not leaves:
        raise ValueError("the trainable mask is empty (no parameters)")
    if not all(isinstance(m, bool | jnp.bool_) for m in leaves):
        raise TypeError("the trainable mask must hold Python bools (one per parameter leaf)")
    if not any(bool(m) for m in leaves):
        raise ValueError("the trainable mask selects no parameter: nothing would be trained")
    inner = optax.chain(
        optax.clip_by_global_norm(cfg.clip_norm),
        optax.adamw(schedule, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay),
    )
    if cfg.fused:
        # the frozen leaves reach the trainable branch as empty MaskedNodes, so the flat vector holds only the
        # trainable parameters (ravel_pytree promotes to their common dtype; the parameters are fp32 masters)
        inner = optax.flatten(inner)
    labels = jax.tree.map(lambda m: TRAINABLE if m else FROZEN, mask)
    tx = optax.multi_transform({TRAINABLE: inner, FROZEN: optax.set_to_zero()}, labels)
    if not cfg.lr_scale:
        return tx
    return optax.chain(tx, _scale_by_path(lr_scale_tree(mask, cfg.lr_scale), cfg.lr_scale_steps))


def _path_str(path) -> str:
    return "/".join(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))) for k in path)


def lr_scale_tree(like: PyTree, lr_scale: tuple[tuple[str, float], ...]) -> PyTree:
    """A tree of floats shaped like `like`: the factor of the first prefix of `lr_scale` each leaf's path starts
    with, else 1. Raises naming the prefixes that match no leaf."""
    used: set[str] = set()

    def factor(path, _):
        name = _path_str(path)
        for prefix, k in lr_scale:
            if name == prefix or name.startswith(prefix.rstrip("/") + "/"):
                used.add(prefix)
                return float(k)
        return 1.0

    tree = jax.tree_util.tree_map_with_path(factor, like)
    unused = [p for p, _ in lr_scale if p not in used]
    if unused:
        sample = sorted({_path_str(p).rsplit("/", 1)[0] for p, _ in jax.tree_util.tree_leaves_with_path(like)})[:12]
        raise ValueError(f"optim.lr_scale prefixes {unused} match no parameter; parameter groups include {sample}")
    return tree


class _ScaleState(NamedTuple):
    count: jax.Array  # updates applied so far (int32)


def _scale_by_path(scales: PyTree, until: int | None = None) -> optax.GradientTransformation:
    """Multiply each leaf's update by its factor; with `until`, only the first `until` updates (then factor 1)."""

    def update(updates, state, params=None):
        del params
        on = jnp.asarray(True) if until is None else state.count < until

        def scale(u, k):
            if k == 1.0:
                return u
            return u * jnp.where(on, jnp.asarray(k, u.dtype), jnp.asarray(1.0, u.dtype))

        return jax.tree.map(scale, updates, scales), _ScaleState(optax.safe_int32_increment(state.count))

    return optax.GradientTransformation(lambda params: _ScaleState(jnp.zeros([], jnp.int32)), update)


def count_state_leaves(opt_state: PyTree) -> int:
    """Number of array leaves in an optimizer state that have the size of a parameter (ignores scalar counters)."""
    return sum(1 for x in jax.tree.leaves(opt_state) if hasattr(x, "shape") and x.ndim > 0)


def ema_update(ema: Params, new: Params, decay: float | jax.Array) -> Params:
    """ema <- decay * ema + (1 - decay) * new, leaf-wise (the train step's EMA of the parameters)."""
    return jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, ema, new)

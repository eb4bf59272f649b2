"""FK-derived horizon labels from TCP poses: block scores and the gate of SPEC section 2, in pure jnp.

Paper Sec. "An Atomic Vocabulary Fixed by Forward Kinematics": labels come from the signed base-frame TCP
translation and the spatial rotation log of R_h R_0^T; a single atom when one component dominates, a weighted
Top-2 when two compatible components co-occur, else a normalized Top-5 mixture of the gate weights. The
concrete gate (SPEC section 2, the authors' defaults; every number lives in `LabelConfig`):

  blocks   the H-step horizon (H + 1 poses) is cut into `n_blocks` blocks of H / n_blocks steps;
  scores   per block the 12 signed components (atom order +x -x +y -y +z -z +rx -rx +ry -ry +rz -rz):
           translation velocity / trans_scale (m/s) and rotation rate / rot_scale (rad/s), with the block's
           rotation the spatial log of R_end R_start^T;
  evidence an active block (top score > active_threshold) gives softmax(top-2 scores / temperature) to its top
           two atoms; an inactive block gives 1 to hold; p = summed evidence / n_blocks, sorted p1 >= p2 >= ...;
  gate     single if p1 >= single_p1; dual if p1 + p2 >= dual_sum, p2 >= dual_p2, p3 <= dual_p3_max and the pair
           is neither opposite nor contains hold; otherwise drop (Top-5 mixture). A single or dual label is
           rejected (kind none) when an active block's top atom is the opposite of a chosen atom or fewer than
           min_active_frac of the blocks are active; no active block at all gives hold.

Outputs per horizon: kind (`amc_jax.conventions.LabelKind`: 0 none, 1 single, 2 dual, 3 drop, 4 hold), atoms
(2, -1 padded), weights over the 13 atoms (single one-hot, dual normalized (p1, p2), drop normalized Top-5, hold
one-hot, none zeros), the horizon displacement [dp (3), rotvec (3)], plus p and the active-block count.

Axis legend: `...` any leading axes (batch, arm); P = H + 1 poses; NB blocks; M = 13 atoms; C = 12 components.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array
from jaxtyping import ArrayLike
from jaxtyping import Bool
from jaxtyping import Float
from jaxtyping import Int

from amc_jax.atoms import HOLD
from amc_jax.atoms import NUM_ATOMS
from amc_jax.atoms import OPPOSITE
from amc_jax.conventions import LabelKind
from amc_jax.ops import so3_log

__all__ = [
    "LabelConfig",
    "HorizonLabels",
    "block_scores",
    "displacement",
    "gate",
    "label_poses",
]


@dataclasses.dataclass(frozen=True)
class LabelConfig:
    """Every threshold of the gate (SPEC section 2 defaults)."""

    horizon: int = 50  # H steps; a horizon has H + 1 poses
    n_blocks: int = 5
    fps: float = 30.0
    trans_scale: float = 0.02  # m/s giving score 1
    rot_scale: float = 0.075  # rad/s giving score 1
    active_threshold: float = 0.15  # a block is active when its top score exceeds this
    temperature: float = 0.10  # softmax over a block's top-2 scores
    single_p1: float = 0.65
    dual_sum: float = 0.75  # p1 + p2 >=
    dual_p2: float = 0.20  # p2 >=
    dual_p3_max: float = 0.12  # p3 <=
    min_active_frac: float = 0.5  # reject single/dual below this fraction of active blocks
    drop_top_k: int = 5
    # Slack on every probability comparison. p is a sum of per-block evidence, and a block with one clear atom
    # gives 1 - e^{-gap / T}, which is 1.0 in float32 but a hair below it in float64; without slack a label whose
    # p2 is "one full block" (exactly dual_p2 = 1 / n_blocks) would depend on the float precision.
    prob_tol: float = 1e-6
    # SPEC applies the active-fraction rule to single/dual only; True extends it to drop (kind none instead).
    inactive_rejects_drop: bool = False

    def __post_init__(self):
        if self.horizon <= 0 or self.n_blocks <= 0 or self.horizon % self.n_blocks:
            raise ValueError(f"horizon {self.horizon} must be a positive multiple of n_blocks {self.n_blocks}")
        for name in ("fps", "trans_scale", "rot_scale", "temperature"):
            if getattr(self, name) <= 0:
                raise ValueError(f"LabelConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 1 <= self.drop_top_k <= NUM_ATOMS:
            raise ValueError(f"drop_top_k must lie in [1, {NUM_ATOMS}], got {self.drop_top_k}")

    @property
    def block_len(self) -> int:
        return self.horizon // self.n_blocks

    @property
    def block_dt(self) -> float:
        return self.block_len / self.fps

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


class HorizonLabels(NamedTuple):
    kind: Int[Array, "..."]
    atoms: Int[Array, "... 2"]
    weights: Float[Array, "... M"]
    displacement: Float[Array, "... 6"]
    probs: Float[Array, "... M"]
    n_active: Int[Array, "..."]


def _check_poses(pos, rot, cfg: LabelConfig) -> None:
    p = cfg.horizon + 1
    if pos.shape[-2:] != (p, 3) or rot.shape[-3:] != (p, 3, 3) or pos.shape[:-2] != rot.shape[:-3]:
        raise ValueError(
            f"expected TCP positions (..., {p}, 3) and rotations (..., {p}, 3, 3) for a {cfg.horizon}-step horizon "
            f"(H + 1 poses), got {tuple(pos.shape)} and {tuple(rot.shape)}"
        )


def _rel_rotvec(r_end: Float[ArrayLike, "... 3 3"], r_start: Float[ArrayLike, "... 3 3"]) -> Float[Array, "... 3"]:
    # spatial (base-frame) increment: log(R_end R_start^T)
    return so3_log(r_end @ jnp.swapaxes(r_start, -1, -2))


def block_scores(
    pos: Float[ArrayLike, "... P 3"], rot: Float[ArrayLike, "... P 3 3"], cfg: LabelConfig = LabelConfig()
) -> Float[Array, "... NB C"]:
    """Signed component scores per block: [v / trans_scale, w / rot_scale] as (+x, -x, ..., +rz, -rz)."""
    _check_poses(pos, rot, cfg)
    edges = np.arange(0, cfg.horizon + 1, cfg.block_len)
    p0, p1 = pos[..., edges[:-1], :], pos[..., edges[1:], :]
    r0, r1 = rot[..., edges[:-1], :, :], rot[..., edges[1:], :, :]
    v = (p1 - p0) / (cfg.block_dt * cfg.trans_scale)
    w = _rel_rotvec(r1, r0) / (cfg.block_dt * cfg.rot_scale)
    comp = jnp.concatenate([v, w], axis=-1)  # (..., NB, 6): x y z rx ry rz
    return jnp.stack([comp, -comp], axis=-1).reshape(comp.shape[:-1] + (12,))


def displacement(pos: Float[ArrayLike, "... P 3"], rot: Float[ArrayLike, "... P 3 3"]) -> Float[Array, "... 6"]:
    """Horizon displacement [p_H - p_0, log(R_H R_0^T)] in the base frame."""
    return jnp.concatenate([pos[..., -1, :] - pos[..., 0, :], _rel_rotvec(rot[..., -1, :, :], rot[..., 0, :, :])], -1)


def _onehot(i, n=NUM_ATOMS, dtype=jnp.float32):
    return jax.nn.one_hot(i, n, dtype=dtype)


def gate(scores: Float[ArrayLike, "... NB C"], cfg: LabelConfig = LabelConfig()):
    """The SPEC section 2 gate on block scores; returns (kind, atoms, weights, probs, n_active). Branch-free."""
    scores = jnp.asarray(scores)
    if scores.shape[-2:] != (cfg.n_blocks, 12):
        raise ValueError(f"scores must be (..., {cfg.n_blocks}, 12), got {tuple(scores.shape)}")
    dtype = scores.dtype if jnp.issubdtype(scores.dtype, jnp.floating) else jnp.float32
    scores = scores.astype(dtype)
    # stable descending order: ties go to the lower atom index (numpy reference does the same)
    top2 = jnp.argsort(-scores, axis=-1, stable=True)[..., :2]  # (..., NB, 2)
    top2_val = jnp.take_along_axis(scores, top2, axis=-1)
    active = top2_val[..., 0] > cfg.active_threshold  # (..., NB)
    w2 = jax.nn.softmax(top2_val / cfg.temperature, axis=-1)
    ev_active = jnp.sum(_onehot(top2, dtype=dtype) * w2[..., None], axis=-2)  # (..., NB, M)
    ev = jnp.where(active[..., None], ev_active, _onehot(HOLD, dtype=dtype))
    probs = jnp.sum(ev, axis=-2) / cfg.n_blocks  # (..., M)

    order = jnp.argsort(-probs, axis=-1, stable=True)
    ps = jnp.take_along_axis(probs, order, axis=-1)
    a1, a2 = order[..., 0], order[..., 1]
    p1, p2, p3 = ps[..., 0], ps[..., 1], ps[..., 2]
    n_active = jnp.sum(active, axis=-1).astype(jnp.int32)

    opposite = jnp.asarray(OPPOSITE)
    block_top = top2[..., 0]  # (..., NB)

    def opposed(a) -> Bool[Array, "..."]:
        opp = opposite[a]  # -1 for hold: never matches an atom index
        return jnp.any(active & (block_top == opp[..., None]), axis=-1)

    enough = n_active >= cfg.min_active_frac * cfg.n_blocks
    tol = cfg.prob_tol
    is_single = p1 >= cfg.single_p1 - tol
    pair_ok = (a1 != HOLD) & (a2 != HOLD) & (opposite[a1] != a2)
    is_dual = (
        (~is_single)
        & (p1 + p2 >= cfg.dual_sum - tol)
        & (p2 >= cfg.dual_p2 - tol)
        & (p3 <= cfg.dual_p3_max + tol)
        & pair_ok
    )
    reject_single = opposed(a1) | ~enough
    reject_dual = opposed(a1) | opposed(a2) | ~enough
    drop_kind = LabelKind.NONE if cfg.inactive_rejects_drop else LabelKind.DROP
    drop_kind = jnp.where(enough, LabelKind.DROP, drop_kind)

    single_kind = jnp.where(a1 == HOLD, LabelKind.HOLD, LabelKind.SINGLE)
    kind = jnp.where(
        is_single,
        jnp.where(reject_single, LabelKind.NONE, single_kind),
        jnp.where(is_dual, jnp.where(reject_dual, LabelKind.NONE, LabelKind.DUAL), drop_kind),
    )
    kind = jnp.where(n_active == 0, LabelKind.HOLD, kind).astype(jnp.int32)

    neg = jnp.full_like(a1, -1)
    kk = kind[..., None]
    atoms = jnp.select(
        [kk == LabelKind.SINGLE, kk == LabelKind.DUAL, kk == LabelKind.HOLD],
        [jnp.stack([a1, neg], -1), jnp.stack([a1, a2], -1), jnp.stack([jnp.full_like(a1, HOLD), neg], -1)],
        jnp.stack([neg, neg], -1),
    ).astype(jnp.int32)

    oh1, oh2 = _onehot(a1, dtype=dtype), _onehot(a2, dtype=dtype)
    w_dual = (p1[..., None] * oh1 + p2[..., None] * oh2) / jnp.maximum(p1 + p2, 1e-12)[..., None]
    k = cfg.drop_top_k
    topk = jnp.sum(_onehot(order[..., :k], dtype=dtype) * ps[..., :k, None], axis=-2)
    w_drop = topk / jnp.maximum(jnp.sum(ps[..., :k], axis=-1), 1e-12)[..., None]
    weights = jnp.select(
        [kk == LabelKind.SINGLE, kk == LabelKind.DUAL, kk == LabelKind.DROP, kk == LabelKind.HOLD],
        [oh1, w_dual, w_drop, jnp.broadcast_to(_onehot(HOLD, dtype=dtype), oh1.shape)],
        jnp.zeros_like(oh1),
    )
    return kind, atoms, weights, probs, n_active


def label_poses(
    pos: Float[ArrayLike, "... P 3"], rot: Float[ArrayLike, "... P 3 3"], cfg: LabelConfig = LabelConfig()
) -> HorizonLabels:
    """Labels of horizons given directly as TCP poses in the base frame (H + 1 poses each)."""
    pos, rot = jnp.asarray(pos), jnp.asarray(rot)
    kind, atoms, weights, probs, n_active = gate(block_scores(pos, rot, cfg), cfg)
    return HorizonLabels(kind, atoms, weights, displacement(pos, rot), probs, n_active)

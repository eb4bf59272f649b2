"""Joint-space horizons -> FK-derived atomic labels per arm: MJX FK and the SPEC section 2 gate in one jit.

`Labeler(robot, cfg)(x)` takes horizons x (..., H + 1, D) with D the robot's state dim ([q_L, g_L, q_R, g_R]),
its arm-joint dim or its qpos dim, runs FK on every pose (base frame, TCP offset of the spec) and labels each arm
(`amc_jax.labels.gate`). Output fields have the arm axis after the leading axes, in [right, left] order.

Compilation: inputs are converted to qpos first, then one executable per padded batch bucket
(`amc_jax.kinematics.fk_bucket`, here from 16 rows); the mjx.Model is a closure constant of that executable.
Under an outer jit the traced shape is used as is.

Axis legend: `...` leading axes; P = H + 1 poses; D input dim; A arms; M atoms (13).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array
from jaxtyping import ArrayLike
from jaxtyping import Float

from amc_jax.kinematics import Robot
from amc_jax.kinematics import fk_bucket
from amc_jax.kinematics.robot import is_traced
from amc_jax.labels.gate import HorizonLabels
from amc_jax.labels.gate import LabelConfig
from amc_jax.labels.gate import label_poses

__all__ = ["Labeler", "shared_labeler"]

_BUCKET_MIN = 16


class Labeler:
    def __init__(self, robot: Robot, cfg: LabelConfig | None = None):
        self.robot = robot
        self.cfg = LabelConfig() if cfg is None else cfg
        self.trace_count = 0
        self._jit = jax.jit(self._rows)

    def poses(self, x: Float[ArrayLike, "... P D"]) -> tuple[Float[Array, "... A P 3"], Float[Array, "... A P 3 3"]]:
        """Base-frame TCP poses per arm along each horizon."""
        pos, rot = self.robot.fk(x)  # (..., P, A, 3), (..., P, A, 3, 3)
        return jnp.moveaxis(pos, -2, -3), jnp.moveaxis(rot, -3, -4)

    def _rows(self, x: Float[ArrayLike, "N P D"]) -> HorizonLabels:
        self.trace_count += 1
        pos, rot = self.poses(x)
        return label_poses(pos, rot, self.cfg)

    def __call__(self, x: Float[ArrayLike, "... P D"]) -> HorizonLabels:
        x = jnp.asarray(x)
        p = self.cfg.horizon + 1
        if x.ndim < 2 or x.shape[-2] != p:
            raise ValueError(
                f"horizons must be (..., {p}, D) for a {self.cfg.horizon}-step horizon, got {tuple(x.shape)}"
            )
        # state / arm-joint / qpos inputs all become qpos here, so they share one executable per bucket
        x = self.robot.qpos_from_any(x)
        lead = x.shape[:-2]
        flat = x.reshape((-1,) + x.shape[-2:])
        n = flat.shape[0]
        if is_traced(flat):
            out = self._rows(flat)
        else:
            nb = fk_bucket(n, minimum=_BUCKET_MIN)
            if nb != n:
                flat = jnp.concatenate([flat, jnp.broadcast_to(flat[:1], (nb - n,) + flat.shape[1:])], axis=0)
            out = jax.tree.map(lambda a: a[:n], self._jit(flat))
        return jax.tree.map(lambda a: a.reshape(lead + a.shape[1:]), out)


@functools.lru_cache(maxsize=16)
def shared_labeler(robot: Robot, cfg: LabelConfig) -> Labeler:
    """One Labeler per (robot instance, config), so callers in one process share its compiled executables."""
    return Labeler(robot, cfg)

"""Execution noise for scripted demonstrations (DART: Laskey et al. 2017, "DART: Noise Injection for Robust
Imitation Learning").

A scripted expert tracks its own commanded path, so clean demonstrations only ever visit states on that path: a
policy that drifts a few milliradians off it meets states no demonstration shows, and nothing teaches it the way
back (experiments/closed_loop, "Why every policy sits at 0%"). DART records the expert's CLEAN command while the
robot EXECUTES the command plus noise: the recorded state is off the path, the recorded action is still the path,
so the chunk label from a perturbed state (action - state at the anchor, in delta mode) points back onto it.

The noise is an Ornstein-Uhlenbeck process per arm joint (grippers untouched: a gripper command is a decision, not
a trajectory to track), started at zero, with stationary standard deviation `sigma` (rad) and correlation time
`tau_steps` control steps; temporally correlated noise moves the position-servoed arm, where white noise of the same
size is filtered away by the servo in one step.

Axis legend: 16 = state / action dims [q_L(7), g_L, q_R(7), g_R].
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from jaxtyping import Float

from amc_jax.sim import scene as sc

ARM_JOINT_DIMS = np.array([i for i in range(sc.STATE_DIM) if i not in (7, 15)])  # all but the two grippers


@dataclasses.dataclass(frozen=True)
class ExecutionNoise:
    """OU execution noise on the arm joints: x_{t+1} = a x_t + sqrt(1 - a^2) sigma eps, a = exp(-1 / tau_steps)."""

    sigma: float  # stationary standard deviation per arm joint (rad)
    tau_steps: float = 15.0  # correlation time (control steps; 30 Hz)

    def __post_init__(self):
        if not (math.isfinite(self.sigma) and self.sigma >= 0.0):
            raise ValueError(f"execution noise sigma must be a finite number >= 0 (rad), got {self.sigma}")
        if not (math.isfinite(self.tau_steps) and self.tau_steps > 0.0):
            raise ValueError(f"execution noise tau_steps must be > 0 control steps, got {self.tau_steps}")

    def to_json(self) -> dict:
        return {"kind": "ou", "sigma_rad": float(self.sigma), "tau_steps": float(self.tau_steps)}

    def process(self, seed: int) -> "NoiseProcess":
        return NoiseProcess(self, np.random.default_rng(seed))


class NoiseProcess:
    """One draw of the noise; `next()` returns the offset (16,) to add to the command of the next control step."""

    def __init__(self, noise: ExecutionNoise, rng: np.random.Generator):
        self.a = math.exp(-1.0 / noise.tau_steps)
        self.scale = noise.sigma * math.sqrt(1.0 - self.a * self.a)
        self.rng = rng
        self.x = np.zeros(len(ARM_JOINT_DIMS))

    def next(self) -> Float[np.ndarray, "16"]:
        self.x = self.a * self.x + self.scale * self.rng.standard_normal(len(self.x))
        out = np.zeros(sc.STATE_DIM)
        out[ARM_JOINT_DIMS] = self.x
        return out

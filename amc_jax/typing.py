"""jaxtyping aliases and the axis legend used in every shape annotation.

Axis legend:
  B batch            S sequence (tokens)       T query tokens      D model width
  F MLP hidden       N query heads             K kv heads          Hd head dim
  V vocab            P image patches           H action horizon    A action dim (32)
  Z latent width (512)  M atoms (13)           Q qpos dim (nq)     J joints of one arm
  W wrench samples (120 Hz)                    L layers (depth)    C channels
"""

from __future__ import annotations

import jax
from jaxtyping import Array
from jaxtyping import Bool
from jaxtyping import Float
from jaxtyping import Int
from jaxtyping import PRNGKeyArray

PRNGKey = PRNGKeyArray
Params = dict  # nested dict of arrays ("pure dict" layout, openpi-compatible)
PyTree = object

__all__ = ["Array", "Bool", "Float", "Int", "PRNGKey", "Params", "PyTree", "jax"]

"""jaxtyping aliases and the axis legend used in every shape annotation.

Axis legend:
  B batch            S sequence (tokens)       T query tokens      D model width
  F MLP hidden       N query heads             K kv heads          Hd head dim
  V vocab            P image patches           H action horizon    A action dim (32)
  Z latent width (512)  M atoms (13)           Q qpos dim (nq)     J joints of one arm
  W wrench samples (120 Hz)                    L layers (depth)    C channels
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import jax
import jaxtyping
from jaxtyping import Array
from jaxtyping import ArrayLike
from jaxtyping import Bool
from jaxtyping import Float
from jaxtyping import Int
from jaxtyping import PRNGKeyArray

PRNGKey = PRNGKeyArray
Params = dict  # nested dict of arrays ("pure dict" layout, openpi-compatible)
PyTree = object

__all__ = ["Array", "ArrayLike", "Bool", "Float", "Int", "PRNGKey", "Params", "PyTree", "jax", "unchecked"]


@contextlib.contextmanager
def unchecked() -> Iterator[None]:
    """Runtime shape / type checks off inside the block.

    The test suite checks every annotation at run time (jaxtyping's import hook with beartype, pyproject.toml); a
    test of a function's own bad-input error (its ValueError and message, what a caller sees without the hook)
    calls it inside this block, so the annotation does not answer first.
    """
    before = jaxtyping.config.jaxtyping_disable
    jaxtyping.config.update("jaxtyping_disable", True)
    try:
        yield
    finally:
        jaxtyping.config.update("jaxtyping_disable", before)

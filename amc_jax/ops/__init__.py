"""Pure AMC math, batched over leading axes; each function cites its equation label in shared/paper/amc.tex.

so3: rotation-vector maps for FK labels; dct: the DCT-II low-pass flow target of eq. (zt).
"""

from amc_jax.ops.dct import dct_basis
from amc_jax.ops.dct import dct_coeffs
from amc_jax.ops.dct import dct_lowpass
from amc_jax.ops.so3 import hat
from amc_jax.ops.so3 import matrix_to_quat
from amc_jax.ops.so3 import quat_to_rotvec
from amc_jax.ops.so3 import so3_exp
from amc_jax.ops.so3 import so3_log
from amc_jax.ops.so3 import vee

__all__ = [
    "dct_basis",
    "dct_coeffs",
    "dct_lowpass",
    "hat",
    "matrix_to_quat",
    "quat_to_rotvec",
    "so3_exp",
    "so3_log",
    "vee",
]

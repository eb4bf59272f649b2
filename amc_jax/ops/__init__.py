"""Pure AMC math, batched over leading axes; each function cites its equation label in shared/paper/amc.tex.

sphere: eq. (spherical-update), tangent basis, free-cone hinge; losses: eq. (twoway), eq. (top2-cosine),
eq. (counterfactual); dct: the DCT-II low-pass flow target of eq. (zt); flow: openpi-convention flow matching and
the one RTC-clamped Euler sampler; so3: rotation-vector maps for the FK labels.
"""

from amc_jax.ops.dct import dct_basis
from amc_jax.ops.dct import dct_coeffs
from amc_jax.ops.dct import dct_lowpass
from amc_jax.ops.flow import euler_integrate
from amc_jax.ops.flow import euler_step
from amc_jax.ops.flow import guided_velocity
from amc_jax.ops.flow import interpolate
from amc_jax.ops.flow import masked_flow_loss
from amc_jax.ops.flow import rtc_clamp_mask
from amc_jax.ops.flow import sample_time
from amc_jax.ops.flow import velocity_target
from amc_jax.ops.losses import cf_hinge
from amc_jax.ops.losses import masked_logsumexp
from amc_jax.ops.losses import mixture_target
from amc_jax.ops.losses import two_way_loss
from amc_jax.ops.losses import weighted_cosine_loss
from amc_jax.ops.so3 import hat
from amc_jax.ops.so3 import matrix_to_quat
from amc_jax.ops.so3 import quat_to_rotvec
from amc_jax.ops.so3 import so3_exp
from amc_jax.ops.so3 import so3_log
from amc_jax.ops.so3 import vee
from amc_jax.ops.sphere import CAP_ANGLE
from amc_jax.ops.sphere import FREE_ANGLE
from amc_jax.ops.sphere import free_cone_hinge
from amc_jax.ops.sphere import geodesic_angle
from amc_jax.ops.sphere import safe_norm
from amc_jax.ops.sphere import safe_normalize
from amc_jax.ops.sphere import spherical_update
from amc_jax.ops.sphere import tangent_basis

__all__ = [
    "CAP_ANGLE",
    "FREE_ANGLE",
    "cf_hinge",
    "dct_basis",
    "dct_coeffs",
    "dct_lowpass",
    "euler_integrate",
    "euler_step",
    "free_cone_hinge",
    "geodesic_angle",
    "guided_velocity",
    "hat",
    "interpolate",
    "masked_flow_loss",
    "masked_logsumexp",
    "matrix_to_quat",
    "mixture_target",
    "quat_to_rotvec",
    "rtc_clamp_mask",
    "safe_norm",
    "safe_normalize",
    "sample_time",
    "so3_exp",
    "so3_log",
    "spherical_update",
    "tangent_basis",
    "two_way_loss",
    "vee",
    "velocity_target",
    "weighted_cosine_loss",
]

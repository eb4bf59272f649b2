"""Robot kinematics: specs, the built-in robot, MJX forward kinematics (see WORKSPACE.md, SPEC section 1).

Arm axes are ordered [right, left]; state vectors follow the SPEC layout [q_L, g_L, q_R, g_R].
"""

from amc_jax.kinematics.builtin import builtin_robot_xml
from amc_jax.kinematics.builtin import builtin_spec
from amc_jax.kinematics.spec import ArmSpec
from amc_jax.kinematics.spec import RobotSpec
from amc_jax.kinematics.spec import SpecError

__all__ = ["ArmSpec", "RobotSpec", "SpecError", "builtin_robot_xml", "builtin_spec"]

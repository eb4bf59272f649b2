"""Robot kinematics: specs, the built-in robot, MJX forward kinematics (see WORKSPACE.md, SPEC section 1).

Arm axes are ordered [right, left]; state vectors follow the SPEC layout [q_L, g_L, q_R, g_R].
"""

from amc_jax.kinematics.builtin import builtin_robot_xml
from amc_jax.kinematics.builtin import builtin_spec
from amc_jax.kinematics.robot import Robot
from amc_jax.kinematics.robot import fk_bucket
from amc_jax.kinematics.robot import load_model
from amc_jax.kinematics.spec import ArmSpec
from amc_jax.kinematics.spec import RobotSpec
from amc_jax.kinematics.spec import SpecError
from amc_jax.kinematics.spec import load_spec_and_model

__all__ = [
    "ArmSpec",
    "Robot",
    "RobotSpec",
    "SpecError",
    "builtin_robot_xml",
    "builtin_spec",
    "fk_bucket",
    "load_model",
    "load_spec_and_model",
]

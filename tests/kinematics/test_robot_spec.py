"""RobotSpec / Robot validation: errors name what the model file contains; spec files (JSON, Python) load."""

import json

import pytest

from amc_jax.kinematics import ArmSpec
from amc_jax.kinematics import Robot
from amc_jax.kinematics import RobotSpec
from amc_jax.kinematics import SpecError
from amc_jax.kinematics import builtin_robot_xml
from amc_jax.kinematics import builtin_spec
from amc_jax.kinematics import load_model
from amc_jax.kinematics import load_spec_and_model


@pytest.fixture(scope="module")
def model():
    return load_model(builtin_robot_xml())[0]


def _arm(name="right", n=7, **kw):
    kw.setdefault("tcp_body", f"{name}_link7")
    return ArmSpec(name, joints=tuple(f"{name}_joint{i}" for i in range(1, n + 1)), **kw)


def test_unknown_joint_names_the_model_joints(model):
    spec = RobotSpec(arms=(_arm(n=8),))
    with pytest.raises(SpecError) as e:
        Robot(model, spec)
    msg = str(e.value)
    assert "unknown joint 'right_joint8' for arm 'right'" in msg
    assert "right_joint7" in msg and "left_finger_joint2" in msg


def test_wrong_dof():
    with pytest.raises(SpecError, match=r"arm 'left' lists 6 joints .* expects 7"):
        RobotSpec(arms=(_arm("right"), _arm("left", n=6)), expected_dof=7)


def test_missing_link_names_bodies(model):
    with pytest.raises(SpecError) as e:
        Robot(model, RobotSpec(arms=(_arm(tcp_body="right_link8"),)))
    assert "missing link" in str(e.value) and "right_link8" in str(e.value) and "right_hand" in str(e.value)
    with pytest.raises(SpecError, match="base body 'torso' not in the model; the model has bodies: world, base"):
        Robot(model, RobotSpec(arms=(_arm(),), base_body="torso"))


def test_joint_off_the_tcp_chain(model):
    spec = RobotSpec(arms=(ArmSpec("right", joints=("right_joint1", "left_joint2"), tcp_body="right_link7"),))
    with pytest.raises(SpecError, match="'left_joint2' of arm 'right' does not move its TCP body 'right_link7'"):
        Robot(model, spec)


def test_chain_joints_missing_from_spec_or_out_of_order(model):
    # a 6-joint spec on the 7-joint chain: the error lists the chain the model has
    with pytest.raises(SpecError) as e:
        Robot(model, RobotSpec(arms=(_arm(n=6),)))
    msg = str(e.value)
    assert "arm 'right' lists 6 joints, but its chain from 'base' to 'right_link7' has 7" in msg
    assert "missing from the spec: ['right_joint7']" in msg
    shuffled = ArmSpec("right", joints=tuple(f"right_joint{i}" for i in (2, 1, 3, 4, 5, 6, 7)), tcp_body="right_link7")
    with pytest.raises(SpecError, match="proximal to distal"):
        Robot(model, RobotSpec(arms=(shuffled,)))
    # a TCP body further up the chain is fine with the joints above it
    Robot(model, RobotSpec(arms=(_arm(n=5, tcp_body="right_link5"),)))


def test_unknown_gripper_joint_and_actuator(model):
    with pytest.raises(SpecError, match="unknown gripper joint 'right_finger' for arm 'right'"):
        Robot(model, RobotSpec(arms=(_arm(gripper_joints=("right_finger",)),)))
    with pytest.raises(SpecError, match="unknown gripper actuator 'right_grip' .* right_gripper"):
        Robot(model, RobotSpec(arms=(_arm(gripper_actuator="right_grip"),)))


def test_bad_arm_names_and_duplicates():
    with pytest.raises(SpecError, match="must be one of"):
        ArmSpec("middle", joints=("a",), tcp_body="b")
    with pytest.raises(SpecError, match="distinct"):
        RobotSpec(arms=(_arm(), _arm()))
    with pytest.raises(SpecError, match="more than one arm"):
        RobotSpec(arms=(_arm("right"), ArmSpec("left", joints=("right_joint1",), tcp_body="left_link7")))
    with pytest.raises(SpecError, match="one or two arms"):
        RobotSpec(arms=())


def test_arm_order_normalised_and_state_dim_checked(model):
    spec = RobotSpec(arms=(_arm("left"), _arm("right")))
    assert spec.arm_names == ("right", "left") and spec.state_order == ("left", "right")
    robot = Robot(model, spec)  # no grippers: state = [q_L, q_R]
    assert spec.state_dim == 14
    with pytest.raises(SpecError, match="last dim 16 matches neither"):
        robot.qpos_from_any(__import__("numpy").zeros((2, 16)))


def test_json_and_python_spec_files(tmp_path):
    spec = builtin_spec()
    d = spec.to_dict()
    d["model"] = str(builtin_robot_xml())
    (tmp_path / "r.json").write_text(json.dumps(d))
    s2, m2 = load_spec_and_model(tmp_path / "r.json")
    assert s2 == spec and m2 == builtin_robot_xml()
    assert RobotSpec.from_json(json.dumps(spec.to_dict())) == spec
    (tmp_path / "r.py").write_text(
        "from amc_jax.kinematics import builtin_spec, builtin_robot_xml\nSPEC = builtin_spec()\n"
        "MODEL = builtin_robot_xml()\n"
    )
    s3, m3 = load_spec_and_model(tmp_path / "r.py")
    assert s3 == spec and m3 == builtin_robot_xml()
    robot = Robot.from_spec_arg(str(tmp_path / "r.json"))
    assert robot.model_hash == Robot.builtin().model_hash and len(robot.model_hash) == 64
    with pytest.raises(SpecError, match="unknown robot spec keys \\['armz'\\]"):
        RobotSpec.from_dict({"arms": [], "armz": 1})
    with pytest.raises(SpecError, match="does not exist"):
        load_spec_and_model(tmp_path / "nope.json")
    (tmp_path / "nomodel.json").write_text(json.dumps(spec.to_dict()))
    with pytest.raises(SpecError, match="names no model file"):
        Robot.from_spec_arg(str(tmp_path / "nomodel.json"))


def test_missing_model_file_and_compile_error(tmp_path):
    with pytest.raises(SpecError, match="does not exist"):
        load_model(tmp_path / "none.xml")
    (tmp_path / "bad.xml").write_text("<mujoco><worldbody><body><geom type='nonsense'/></body></worldbody></mujoco>")
    with pytest.raises(SpecError, match="MuJoCo could not compile"):
        load_model(tmp_path / "bad.xml")

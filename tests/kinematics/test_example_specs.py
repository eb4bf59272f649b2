"""The example robot specs (`examples/robots/`) on their test models, and the spec rules that guard a user's own.

References are independent of the MJCF: the Panda against Franka's published (modified, Craig) DH table in float64
numpy; the ALOHA-like arms against the ViperX link offsets summed by hand; the built-in example against
`builtin_spec()` / `StateLayout.builtin()`.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from amc_jax.conventions import StateLayout
from amc_jax.kinematics import ArmSpec
from amc_jax.kinematics import Robot
from amc_jax.kinematics import RobotSpec
from amc_jax.kinematics import SpecError
from amc_jax.kinematics import builtin_spec
from tests.kinematics.third_party import spec_path
from tests.kinematics.third_party import write_model


@pytest.fixture(scope="module")
def robots(tmp_path_factory):
    d = tmp_path_factory.mktemp("models")
    return {n: Robot.from_spec_arg(str(spec_path(n)), model=write_model(d, n)) for n in ("aloha", "panda", "iiwa")}


def _dh(alpha, a, d, theta):
    ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
    return np.array([[ct, -st, 0, a], [st * ca, ct * ca, -sa, -d * sa], [st * sa, ct * sa, ca, d * ca], [0, 0, 0, 1]])


def panda_reference(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Franka Panda TCP from its published modified-DH table, flange 0.107 m, hand -45 deg about z, TCP 0.1034 m."""
    table = [(0, 0, 0.333), (-np.pi / 2, 0, 0), (np.pi / 2, 0, 0.316), (np.pi / 2, 0.0825, 0),
             (-np.pi / 2, -0.0825, 0.384), (np.pi / 2, 0, 0), (np.pi / 2, 0.088, 0)]  # fmt: skip
    t = np.eye(4)
    for (alpha, a, d), th in zip(table, q, strict=True):
        t = t @ _dh(alpha, a, d, th)
    t = t @ _dh(0, 0, 0.107, -np.pi / 4)
    return t[:3, :3] @ np.array([0, 0, 0.1034]) + t[:3, 3], t[:3, :3]


def test_panda_fk_matches_the_published_dh_table(robots):
    r = robots["panda"]
    rng = np.random.default_rng(0)
    states = np.zeros((6, 8))
    states[:, :7] = rng.uniform(-1.5, 1.5, (6, 7))
    states[:, 7] = rng.uniform(0, 1, 6)
    pos, rot = (np.asarray(x, np.float64) for x in r.fk(states.astype(np.float32)))
    assert pos.shape == (6, 1, 3)  # one arm
    for i, s in enumerate(states):
        p_ref, r_ref = panda_reference(s[:7])
        np.testing.assert_allclose(pos[i, 0], p_ref, atol=2e-5)
        np.testing.assert_allclose(rot[i, 0], r_ref, atol=2e-5)
    # the gripper column drives both fingers over (closed, open) = (0, 0.04)
    q = np.asarray(r.qpos_from_state(np.r_[np.zeros(7), 0.25]))
    np.testing.assert_allclose(q[7:], [0.01, 0.01], atol=1e-7)


def test_aloha_arms_face_each_other_but_share_their_own_frames(robots):
    r = robots["aloha"]
    lay = r.layout
    assert lay.state_dim == 14 and lay.present == (True, True)
    assert lay.joint_dims("left").tolist() == list(range(6)) and lay.gripper_dim("left") == 6
    assert lay.joint_dims("right").tolist() == list(range(7, 13)) and lay.gripper_dim("right") == 13
    s = np.zeros(14)
    reach = (0.05955 + 0.2 + 0.1 + 0.069744 + 0.1, 0.0, 0.079 + 0.04805 + 0.3)  # the link offsets + the 0.1 m TCP
    p0, _ = r.fk_numpy(np.asarray(r.qpos_from_state(s), np.float64))
    np.testing.assert_allclose(p0, [reach, reach], atol=1e-9)  # [right, left], each in its own base frame
    # turning each waist by +0.3 rad swings each TCP toward +y of ITS base (in the world they move opposite ways)
    s[[0, 7]] = 0.3
    p1, _ = r.fk_numpy(np.asarray(r.qpos_from_state(s), np.float64))
    expect = [reach[0] * np.cos(0.3), reach[0] * np.sin(0.3), reach[2]]
    np.testing.assert_allclose(p1, [expect, expect], atol=1e-9)
    # mirrored fingers: each finger joint over its own (closed, open) range
    s[[6, 13]] = 1.0
    q = np.asarray(r.qpos_from_state(s))
    names = [r.model.joint(i).name for i in range(r.model.njnt)]
    at = {n: q[r.model.jnt_qposadr[i]] for i, n in enumerate(names)}
    assert at["left/left_finger"] == pytest.approx(0.057) and at["left/right_finger"] == pytest.approx(-0.057)
    np.testing.assert_allclose(np.asarray(r.state_from_qpos(q)), s, atol=1e-6)


def test_iiwa_without_gripper_has_a_7d_state(robots):
    r = robots["iiwa"]
    lay = r.layout
    assert lay.state_dim == 7 and not lay.has_gripper("right") and lay.arms == ("right",)
    s = np.random.default_rng(1).uniform(-1, 1, 7)
    np.testing.assert_allclose(np.asarray(r.state_from_qpos(r.qpos_from_state(s))), s, atol=1e-6)
    p, _ = r.fk_numpy(np.zeros(7))
    np.testing.assert_allclose(p[0], [0, 0, 0.1575 + 0.2025 + 0.2045 + 0.2155 + 0.1845 + 0.2155 + 0.081 + 0.126])


def test_builtin_example_is_the_builtin_spec_bit_for_bit():
    spec = RobotSpec.from_file(spec_path("builtin"))
    assert spec.layout() == builtin_spec().layout()
    lay, ref = spec.layout(), StateLayout.builtin()
    assert (lay.arm_joints, lay.grippers, lay.state_dim) == (ref.arm_joints, ref.grippers, ref.state_dim)
    assert ref.arm_joint_dims.tolist() == list(range(7)) + list(range(8, 15))
    assert StateLayout.from_dict(lay.to_dict()) == lay


def _panda_dict() -> dict:
    return json.loads(spec_path("panda").read_text())


def test_column_map_errors_name_the_field():
    d = _panda_dict()
    d["state_columns"][2] = "panda_joint_3"
    with pytest.raises(SpecError, match=r"state_columns\[2\] = 'panda_joint_3' is neither a joint"):
        RobotSpec.from_dict(d)
    d = _panda_dict()
    d["state_columns"][2] = "panda_joint2"
    with pytest.raises(SpecError, match="state_columns: 'panda_joint2' appears twice"):
        RobotSpec.from_dict(d)
    d = _panda_dict()
    d["state_columns"] = d["state_columns"][:7]
    with pytest.raises(SpecError, match=r"does not place \['panda.gripper'\]"):
        RobotSpec.from_dict(d)
    d = _panda_dict()
    d["action_columns"] = ["panda.gripper", *d["state_columns"][:7]]
    lay = RobotSpec.from_dict(d).layout()
    raw = np.arange(8.0)[None]  # action vector [g, q1..q7]
    np.testing.assert_array_equal(lay.actions_to_state_order(raw), [[1, 2, 3, 4, 5, 6, 7, 0]])
    # a spec that lays out 8 columns on a 9-wide dataset
    from amc_jax.data.robot_layout import resolve_layout

    with pytest.raises(ValueError, match="the state is 9 wide, but the robot spec .* lays out 8 columns"):
        resolve_layout(9, robot=str(spec_path("panda")))


def test_tcp_offset_and_tool_axis_rules(caplog):
    with pytest.raises(SpecError, match=r"tcp_offset is missing, and the default .* does not apply to tool_axis '\+x'"):
        ArmSpec("a", joints=("j",), tcp_body="b", role="right", tool_axis="+x")
    with pytest.raises(SpecError, match=r"points against or across tool_axis '\+x'"):
        ArmSpec("a", joints=("j",), tcp_body="b", role="right", tool_axis="+x", tcp_offset=(0, 0, 0.2))
    with pytest.raises(SpecError, match="role must be one of"):
        ArmSpec("panda", joints=("j",), tcp_body="b")
    d = _panda_dict()
    del d["arms"][0]["tcp_offset"]
    RobotSpec.from_dict(d)
    assert "gives no tcp_offset" in caplog.text  # accepted, but never silently
    with pytest.raises(SpecError, match="one per finger joint"):
        ArmSpec("a", joints=("j",), tcp_body="b", role="right", gripper_joints=("f1", "f2"),
                gripper_range=[[0, 1], [0, 1], [0, 1]])  # fmt: skip
    with pytest.raises(SpecError, match="roles must be distinct"):
        RobotSpec(arms=(ArmSpec("a", ("j1",), "b", role="right"), ArmSpec("c", ("j2",), "d", role="right")))


def test_unknown_base_body_of_an_arm(tmp_path):
    d = _panda_dict()
    d["arms"][0]["base_body"] = "table"
    spec = RobotSpec.from_dict(d)
    with pytest.raises(SpecError, match="base_body 'table' of arm 'panda' is not in the model"):
        Robot.from_file(write_model(tmp_path, "panda"), spec)


def test_example_models_generator_writes_a_model_for_every_example_spec(tmp_path, capsys):
    """`python tools/example_robot_models.py --out DIR` (the README's way to get the example specs' models): one
    model per example spec, each loading with its spec, joint limits included."""
    import importlib.util

    from amc_jax.kinematics import Robot
    from amc_jax.kinematics import RobotSpec
    from tests.kinematics.third_party import REPO

    spec = importlib.util.spec_from_file_location("erm", REPO / "tools" / "example_robot_models.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    assert tool.main(["--out", str(tmp_path)]) == 0
    shipped = {p.stem for p in (REPO / "examples" / "robots").glob("*.json")} - {"builtin"}
    assert shipped == set(tool.NAMES) and "wrote" in capsys.readouterr().out
    for name in tool.NAMES:
        robot = Robot.from_file(tmp_path / f"{name}.xml", RobotSpec.from_file(spec_path(name)))
        lo, hi, _ = robot.state_limits()
        assert np.isfinite(lo[list(robot.layout.joint_dims(robot.layout.arms[0]))]).all()
    assert "tools/example_robot_models.py" in (REPO / "README.md").read_text()

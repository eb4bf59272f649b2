"""MJX FK of `Robot` against MuJoCo's C `mj_kinematics` (+ float64 TCP math) and against hand-written chains.

Robots: the built-in dual Panda-like arm (also checked against the Panda's modified-DH chain in numpy), a
6-DoF single arm written here whose base body sits on a moving torso joint (so the base-frame conversion is
exercised), and a tiny URDF with a mesh visual MuJoCo cannot load and a fixed tool link (checked against a
numpy URDF chain).
"""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from amc_jax.kinematics import ArmSpec
from amc_jax.kinematics import Robot
from amc_jax.kinematics import RobotSpec
from amc_jax.kinematics import fk_bucket

SIX_DOF_XML = """
<mujoco model="six">
  <worldbody>
    <body name="cart" pos="0.3 -0.2 0.1">
      <joint name="torso_yaw" type="hinge" axis="0 0 1" range="-1 1"/>
      <geom type="box" size="0.1 0.1 0.05"/>
      <body name="mount" pos="0.05 0.02 0.3" euler="0.2 -0.1 0.7">
        <geom type="sphere" size="0.05"/>
        <body name="l1" pos="0 0 0.09">
          <joint name="j1" axis="0 0 1" range="-3 3"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.1" size="0.04"/>
          <body name="l2" pos="0 0.13 0" quat="0.7071068 0 0.7071068 0">
            <joint name="j2" axis="0 1 0" range="-3 3"/>
            <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.04"/>
            <body name="l3" pos="0.42 -0.1 0">
              <joint name="j3" axis="0 1 0" range="-3 3"/>
              <geom type="capsule" fromto="0 0 0 0.39 0 0" size="0.03"/>
              <body name="l4" pos="0.39 0 0.01" euler="0.3 0 0">
                <joint name="j4" axis="0 1 0" range="-3 3"/>
                <geom type="cylinder" size="0.03 0.03" contype="0" conaffinity="0"/>
                <body name="l5" pos="0 0.09 0">
                  <joint name="j5" axis="0 0 1" range="-3 3"/>
                  <geom type="box" size="0.03 0.03 0.03"/>
                  <body name="wrist" pos="0 0 0.09" euler="0 0.4 0">
                    <joint name="j6" axis="1 0 0" range="-3 3"/>
                    <geom type="cylinder" size="0.03 0.02"/>
                    <body name="finger" pos="0 0 0.05">
                      <joint name="grip" type="slide" axis="0 1 0" range="0 0.03"/>
                      <geom type="box" size="0.01 0.01 0.02"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""

# Tiny URDF: 3 revolute joints with rpy origins, a fixed tool link, a mesh visual whose file does not exist.
TINY_URDF = """<?xml version="1.0"?>
<robot name="tiny">
  <link name="world_base">
    <inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><geometry><mesh filename="package://nowhere/base.stl"/></geometry></visual>
    <collision><geometry><box size="0.1 0.1 0.1"/></geometry></collision>
  </link>
  <link name="a">
    <inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><geometry><mesh filename="package://nowhere/a.stl"/></geometry></visual>
  </link>
  <link name="b">
    <inertial><mass value="0.5"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>
    <collision><geometry><cylinder radius="0.02" length="0.3"/></geometry></collision>
  </link>
  <link name="c">
    <inertial><mass value="0.3"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <link name="tool0"/>
  <joint name="q1" type="revolute">
    <parent link="world_base"/><child link="a"/>
    <origin xyz="0 0 0.2" rpy="0 0 0.3"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="10" velocity="1"/>
  </joint>
  <joint name="q2" type="revolute">
    <parent link="a"/><child link="b"/>
    <origin xyz="0.05 0 0.1" rpy="1.5707963 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="10" velocity="1"/>
  </joint>
  <joint name="q3" type="revolute">
    <parent link="b"/><child link="c"/>
    <origin xyz="0.3 0.02 0" rpy="0 0.4 -0.2"/><axis xyz="0 0.6 0.8"/>
    <limit lower="-3" upper="3" effort="10" velocity="1"/>
  </joint>
  <joint name="tool_fixed" type="fixed">
    <parent link="c"/><child link="tool0"/>
    <origin xyz="0.1 0 0.05" rpy="0.1 0.2 0.3"/>
  </joint>
</robot>
"""
URDF_JOINTS = (  # (xyz, rpy, axis) of q1..q3, then the fixed tool joint
    ((0, 0, 0.2), (0, 0, 0.3), (0, 0, 1)),
    ((0.05, 0, 0.1), (1.5707963, 0, 0), (0, 0, 1)),
    ((0.3, 0.02, 0), (0, 0.4, -0.2), (0, 0.6, 0.8)),
)
URDF_TOOL = ((0.1, 0, 0.05), (0.1, 0.2, 0.3))


def _rand_qpos(m, rng, n):
    lo, hi = m.jnt_range.T.copy()
    free = ~m.jnt_limited.astype(bool)
    lo[free], hi[free] = -math.pi, math.pi
    q = rng.uniform(lo, hi, size=(n, m.njnt))
    out = np.tile(m.qpos0, (n, 1))
    out[:, m.jnt_qposadr] = q
    return out


@pytest.fixture(scope="module")
def builtin():
    return Robot.builtin()


@pytest.fixture(scope="module")
def six(tmp_path_factory):
    path = tmp_path_factory.mktemp("six") / "six.xml"
    path.write_text(SIX_DOF_XML)
    spec = RobotSpec(
        arms=(
            ArmSpec(
                "right",
                joints=("j1", "j2", "j3", "j4", "j5", "j6"),
                tcp_body="wrist",
                tcp_offset=(0.01, -0.02, 0.15),
                gripper_joints=("grip",),
            ),
        ),
        base_body="mount",
    )
    return Robot.from_file(path, spec)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tmp_path_factory.mktemp("tiny") / "tiny.urdf"
    path.write_text(TINY_URDF)
    spec = RobotSpec(arms=(ArmSpec("left", joints=("q1", "q2", "q3"), tcp_body="tool0"),), base_body="world_base")
    return Robot.from_file(path, spec)


def test_builtin_fk_matches_c_api(builtin):
    rng = np.random.default_rng(1)
    q = _rand_qpos(builtin.model, rng, 60).reshape(4, 15, -1)
    pos, rot = builtin.fk(q)
    assert pos.shape == (4, 15, 2, 3) and rot.shape == (4, 15, 2, 3, 3)
    pref, rref = builtin.fk_numpy(q)
    np.testing.assert_allclose(np.asarray(pos), pref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(rot), rref, atol=1e-5)


def _panda_dh_tcp(q, mount):
    from amc_jax.kinematics.assets.make_amc_dual_arm import PANDA_DH

    def rx(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])

    def rz(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def tr(x, y, z):
        t = np.eye(4)
        t[:3, 3] = (x, y, z)
        return t

    t = tr(*mount)
    for (a, d, alpha), qi in zip(PANDA_DH, q):
        t = t @ rx(alpha) @ tr(a, 0, 0) @ rz(qi) @ tr(0, 0, d)
    return (t @ tr(0, 0, 0.20))[:3, 3], t[:3, :3]


def test_builtin_is_panda_modified_dh(builtin):
    rng = np.random.default_rng(2)
    q = _rand_qpos(builtin.model, rng, 8)
    pos, rot = builtin.fk(q)
    for k, (arm, y) in enumerate((("right", -0.25), ("left", 0.25))):
        idx = builtin.arm_qpos_indices(arm)
        for i in range(len(q)):
            p_ref, r_ref = _panda_dh_tcp(q[i, idx], (0.12, y, 0.78))
            np.testing.assert_allclose(np.asarray(pos[i, k]), p_ref, atol=1e-5)
            np.testing.assert_allclose(np.asarray(rot[i, k]), r_ref, atol=1e-5)


def test_six_dof_moving_base_matches_c_api(six):
    rng = np.random.default_rng(3)
    q = _rand_qpos(six.model, rng, 40)
    pos, rot = six.fk(q)
    assert pos.shape == (40, 1, 3)
    pref, rref = six.fk_numpy(q)
    np.testing.assert_allclose(np.asarray(pos), pref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(rot), rref, atol=1e-5)
    # the torso joint moves the base with the arm, so base-frame TCP does not depend on it
    q2 = q.copy()
    q2[:, six.model.joint("torso_yaw").qposadr[0]] += 0.5
    pos2, rot2 = six.fk(q2)
    np.testing.assert_allclose(np.asarray(pos2), np.asarray(pos), atol=1e-5)
    np.testing.assert_allclose(np.asarray(rot2), np.asarray(rot), atol=1e-5)
    # and a world-frame TCP would: the conversion is doing something
    d = mujoco.MjData(six.model)
    d.qpos[:] = q2[0]
    mujoco.mj_kinematics(six.model, d)
    assert np.abs(d.body("wrist").xpos - np.asarray(pos[0, 0])).max() > 0.05


def _urdf_chain(q):
    def tf(xyz, rpy):
        t = np.eye(4)
        t[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()  # URDF rpy: fixed-axis roll, pitch, yaw
        t[:3, 3] = xyz
        return t

    t = np.eye(4)
    for (xyz, rpy, axis), qi in zip(URDF_JOINTS, q):
        rot = np.eye(4)
        ax = np.asarray(axis, float) / np.linalg.norm(axis)
        rot[:3, :3] = Rotation.from_rotvec(ax * qi).as_matrix()
        t = t @ tf(xyz, rpy) @ rot
    return t @ tf(*URDF_TOOL)


def test_urdf_with_missing_mesh_and_fixed_tool_link(tiny):
    rng = np.random.default_rng(4)
    q = _rand_qpos(tiny.model, rng, 16)
    pos, rot = tiny.fk(q)
    pref, rref = tiny.fk_numpy(q)
    np.testing.assert_allclose(np.asarray(pos), pref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(rot), rref, atol=1e-5)
    adr = [tiny.model.joint(n).qposadr[0] for n in ("q1", "q2", "q3")]
    for i in range(len(q)):
        t = _urdf_chain(q[i, adr])
        np.testing.assert_allclose(np.asarray(pos[i, 0]), t[:3, :3] @ np.array([0, 0, 0.2]) + t[:3, 3], atol=1e-5)
        np.testing.assert_allclose(np.asarray(rot[i, 0]), t[:3, :3], atol=1e-5)


def test_state_layout_roundtrip_and_fk_from_state(builtin):
    spec = builtin.spec
    sl = spec.state_slices()
    # SPEC layout [q_L(7), g_L, q_R(7), g_R]
    assert sl["left"] == (slice(0, 7), slice(7, 8)) and sl["right"] == (slice(8, 15), slice(15, 16))
    assert builtin.arm_joint_slices() == {"left": slice(0, 7), "right": slice(8, 15)}
    rng = np.random.default_rng(5)
    q = _rand_qpos(builtin.model, rng, 6)
    g = rng.uniform(0, 1, size=(6, 2))
    for k, arm in enumerate(("left", "right")):
        for j in (1, 2):
            q[:, builtin.model.joint(f"{arm}_finger_joint{j}").qposadr[0]] = 0.04 * g[:, k]
    state = np.asarray(builtin.state_from_qpos(q))
    np.testing.assert_allclose(state[:, 0:7], q[:, builtin.arm_qpos_indices("left")], atol=1e-6)
    np.testing.assert_allclose(state[:, 8:15], q[:, builtin.arm_qpos_indices("right")], atol=1e-6)
    np.testing.assert_allclose(state[:, [7, 15]], g, atol=1e-5)
    np.testing.assert_allclose(np.asarray(builtin.qpos_from_state(state)), q, atol=1e-6)
    arm_only = np.concatenate([state[:, 0:7], state[:, 8:15]], axis=-1)
    p_state, r_state = builtin.fk(state)
    p_arm, _ = builtin.fk(arm_only)
    pref, rref = builtin.fk_numpy(q)
    np.testing.assert_allclose(np.asarray(p_state), pref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(p_arm), pref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(r_state), rref, atol=1e-5)


def test_single_arm_state_layout(six):
    assert six.spec.state_dim == 7 and six.spec.state_slices() == {"right": (slice(0, 6), slice(6, 7))}
    s = np.linspace(-0.5, 0.5, 7)[None]
    s[0, 6] = 0.5
    qpos = np.asarray(six.qpos_from_state(s))
    assert qpos[0, six.model.joint("grip").qposadr[0]] == pytest.approx(0.015)
    assert qpos[0, six.model.joint("torso_yaw").qposadr[0]] == 0.0
    np.testing.assert_allclose(np.asarray(six.state_from_qpos(qpos)), s, atol=1e-6)


def test_bucketing_compiles_once_per_bucket(builtin):
    assert [fk_bucket(n) for n in (1, 64, 65, 128, 129, 4096, 4097, 9000)] == [64, 64, 128, 128, 256, 4096, 8192, 12288]
    r = builtin
    r.fk(np.tile(r.model.qpos0, (3, 1)))  # compiles the 64 bucket unless an earlier test did
    before = r.trace_count
    for shape in ((1,), (2, 7), (5, 3, 4), (64,)):  # all in the 64 bucket: no new trace
        pos, _ = r.fk(np.tile(r.model.qpos0, shape + (1,)))
        assert pos.shape == shape + (2, 3)
    assert r.trace_count == before


def test_fk_under_outer_jit(builtin):
    rng = np.random.default_rng(6)
    q = jnp.asarray(_rand_qpos(builtin.model, rng, 12).reshape(3, 4, -1), dtype=jnp.float32)
    p_eager, r_eager = builtin.fk(q)
    p_jit, r_jit = jax.jit(builtin.fk)(q)
    np.testing.assert_allclose(np.asarray(p_jit), np.asarray(p_eager), atol=1e-6)
    np.testing.assert_allclose(np.asarray(r_jit), np.asarray(r_eager), atol=1e-6)

"""The built-in robot MJCF: loads in MuJoCo and MJX, carries the names WORKSPACE.md fixes, and behaves.

Reference for every number: MuJoCo's C API on the same XML.
"""

import contextlib
import io

import mujoco
import numpy as np
import pytest

from amc_jax.kinematics import builtin_robot_xml
from amc_jax.kinematics import builtin_spec

READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_path(str(builtin_robot_xml()))


def _set_arms(m, d, q, g=1.0):
    for arm in ("right", "left"):
        for i in range(7):
            d.joint(f"{arm}_joint{i + 1}").qpos = q[i]
            d.actuator(f"{arm}_act{i + 1}").ctrl = q[i]
        d.actuator(f"{arm}_gripper").ctrl = g


def test_names_fixed_by_workspace(model):
    m = model
    names = {
        mujoco.mjtObj.mjOBJ_BODY: ["base", "right_link7", "left_link7"],
        mujoco.mjtObj.mjOBJ_SITE: ["right_ft_site", "left_ft_site"],
        mujoco.mjtObj.mjOBJ_SENSOR: ["right_ft_force", "right_ft_torque", "left_ft_force", "left_ft_torque"],
        mujoco.mjtObj.mjOBJ_CAMERA: ["base_cam", "right_wrist_cam", "left_wrist_cam"],
    }
    for arm in ("right", "left"):
        names.setdefault(mujoco.mjtObj.mjOBJ_JOINT, []).extend(
            [f"{arm}_joint{i}" for i in range(1, 8)] + [f"{arm}_finger_joint1", f"{arm}_finger_joint2"]
        )
        names.setdefault(mujoco.mjtObj.mjOBJ_ACTUATOR, []).extend(
            [f"{arm}_act{i}" for i in range(1, 8)] + [f"{arm}_gripper"]
        )
    for obj, lst in names.items():
        for n in lst:
            assert mujoco.mj_name2id(m, obj, n) >= 0, f"missing {obj} {n}"
    # the F/T site's body sits between link7 and the hand
    ft_body = m.site_bodyid[m.site("right_ft_site").id]
    assert m.body_parentid[ft_body] == m.body("right_link7").id
    assert m.body_parentid[m.body("right_hand").id] == ft_body


def test_panda_limits_and_ready_pose_tcp(model):
    m = model
    lo, hi = m.jnt_range[m.joint("right_joint4").id]
    assert lo == pytest.approx(-3.0718) and hi == pytest.approx(-0.0698)
    d = mujoco.MjData(m)
    _set_arms(m, d, READY)
    mujoco.mj_forward(m, d)
    for arm, y in (("right", -0.25), ("left", 0.25)):
        b = d.body(f"{arm}_link7")
        tcp = b.xpos + b.xmat.reshape(3, 3)[:, 2] * 0.20
        # Panda ready pose: flange 0.307 m in front of link0 and pointing down.
        np.testing.assert_allclose(tcp[:2], [0.12 + 0.307, y], atol=2e-3)
        np.testing.assert_allclose(b.xmat.reshape(3, 3)[:, 2], [0, 0, -1], atol=2e-3)
        # the fingertip pad centre is the TCP at any opening
        for g in (0.0, 0.04):
            d.joint(f"{arm}_finger_joint1").qpos = g
            mujoco.mj_kinematics(m, d)
            pad = d.geom(f"{arm}_pad1").xpos
            z_link7 = d.body(f"{arm}_link7").xmat.reshape(3, 3)[:, 2]
            along = (pad - d.body(f"{arm}_link7").xpos) @ z_link7
            assert along == pytest.approx(0.20, abs=1e-6)


def test_holds_pose_gripper_tracks_and_ft_reads_hand_weight(model):
    m = model
    d = mujoco.MjData(m)
    _set_arms(m, d, READY, g=1.0)
    mujoco.mj_forward(m, d)
    q_adr = [m.joint(f"right_joint{i}").qposadr[0] for i in range(1, 8)]
    for g in (1.0, 0.5, 0.0):
        for arm in ("right", "left"):
            d.actuator(f"{arm}_gripper").ctrl = g
        for _ in range(400):  # 0.8 s
            mujoco.mj_step(m, d)
        for k in (1, 2):
            assert d.joint(f"right_finger_joint{k}").qpos[0] == pytest.approx(0.04 * g, abs=1e-3)
    assert np.abs(d.qpos[q_adr] - READY).max() < 1e-3
    f = d.sensor("right_ft_force").data
    hand_weight = m.body_subtreemass[m.body("right_ft_link").id] * -m.opt.gravity[2]
    assert np.linalg.norm(f) == pytest.approx(hand_weight, rel=1e-3)
    assert hand_weight > 5.0


def test_position_actuators_track_steps_under_gravity(model):
    # steps of up to 0.6 rad on every joint, fingers opening or closing: settle within 1.5 s, no chatter at the
    # force limits (which over-damped wrist actuators showed)
    m = model
    rng = np.random.default_rng(0)
    lo, hi = m.jnt_range[:7].T
    for trial in range(3):
        d = mujoco.MjData(m)
        _set_arms(m, d, READY, g=float(trial % 2))
        target = np.clip(READY + rng.uniform(-0.6, 0.6, 7), lo + 0.05, hi - 0.05)
        for arm in ("right", "left"):
            for i in range(7):
                d.actuator(f"{arm}_act{i + 1}").ctrl = target[i]
        for _ in range(750):
            mujoco.mj_step(m, d)
        for arm in ("right", "left"):
            q = np.array([d.joint(f"{arm}_joint{i}").qpos[0] for i in range(1, 8)])
            assert np.abs(q - target).max() < 1e-3, (arm, q - target)
        assert np.abs(d.qvel).max() < 1e-3


def test_mjx_put_model_accepts_full_model(model):
    # the full model (with its collision geoms), not just the collision-free FK copy Robot uses
    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx

    mx = mjx.put_model(model)
    assert mx.nq == model.nq and mx.ngeom == model.ngeom


def test_builtin_spec_matches_model(model):
    spec = builtin_spec()
    assert spec.arm_names == ("right", "left")
    assert spec.state_dim == 16
    for a in spec.arms:
        for j in a.joints + a.gripper_joints:
            assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j) >= 0

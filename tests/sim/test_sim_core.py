"""Scene, IK and environment: FK/Jacobian vs finite differences and MuJoCo sites, IK accuracy and limits,
wrench at rest vs the supported weight, determinism by seed, and the step API's shape contract."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from amc_jax.sim import scene as sc
from amc_jax.sim.control import ArmIK
from amc_jax.sim.control import interpolate_pose
from amc_jax.sim.control import rotation_exp
from amc_jax.sim.control import rotation_log
from amc_jax.sim.env import SimEnv


@pytest.fixture(scope="module")
def robot():
    model, info = sc.build_scene(None, None)
    return model, info, ArmIK(model, info)


def _random_q(rng, ids, scale=0.5):
    lo, hi = ids.joint_range[:, 0] + 0.05, ids.joint_range[:, 1] - 0.05
    return np.clip(sc.HOME_Q["right"] + rng.uniform(-scale, scale, 7), lo, hi)


def test_scene_has_table_cameras_and_timestep(robot):
    model, info, _ = robot
    assert model.opt.timestep == pytest.approx(sc.TIMESTEP)
    assert set(info.cameras) == {"base", "left_wrist", "right_wrist"}
    top = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table_top")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert data.geom_xpos[top][2] + model.geom_size[top][2] == pytest.approx(sc.TABLE_TOP_Z)


def test_rotation_log_exp_roundtrip_vs_scipy():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    for _ in range(20):
        w = rng.normal(size=3) * rng.uniform(0, 3.0)
        R = Rotation.from_rotvec(w).as_matrix()
        np.testing.assert_allclose(rotation_exp(w), R, atol=1e-12)
        np.testing.assert_allclose(rotation_log(R), Rotation.from_matrix(R).as_rotvec(), atol=1e-9)


def test_home_pose_fk(robot):
    _, _, ik = robot
    for arm in sc.ARMS:
        p, R = ik.fk(arm, sc.HOME_Q[arm])
        np.testing.assert_allclose(p, sc.HOME_TCP[arm], atol=1e-5)
        np.testing.assert_allclose(R, sc.HOME_R, atol=1e-6)


def test_fk_tcp_is_the_tcp_site(robot):
    """The TCP (0.20 m along link7 z) coincides with the MJCF's {arm}_tcp_site (kinematics helper's pad centre)."""
    model, info, ik = robot
    rng = np.random.default_rng(1)
    data = mujoco.MjData(model)
    for arm in sc.ARMS:
        ids = info.arms[arm]
        for _ in range(5):
            q = _random_q(rng, ids)
            p, _ = ik.fk(arm, q)
            data.qpos[ids.qpos_adr] = q
            mujoco.mj_kinematics(model, data)
            np.testing.assert_allclose(p, data.site_xpos[ids.tcp_site], atol=1e-9)


def test_jacobian_matches_finite_differences(robot):
    _, info, ik = robot
    rng = np.random.default_rng(2)
    h = 1e-6
    for arm in sc.ARMS:
        q = _random_q(rng, info.arms[arm])
        J = ik.jacobian(arm, q)
        p0, R0 = ik.fk(arm, q)
        num = np.zeros((6, 7))
        for j in range(7):
            dq = np.zeros(7)
            dq[j] = h
            pp, Rp = ik.fk(arm, q + dq)
            pm, Rm = ik.fk(arm, q - dq)
            num[:3, j] = (pp - pm) / (2 * h)
            num[3:, j] = (rotation_log(Rp @ R0.T) - rotation_log(Rm @ R0.T)) / (2 * h)
        np.testing.assert_allclose(J, num, atol=1e-6)


def test_ik_reaches_reachable_targets_within_limits(robot):
    _, info, ik = robot
    rng = np.random.default_rng(3)
    ok = 0
    n = 12
    for i in range(n):
        arm = sc.ARMS[i % 2]
        ids = info.arms[arm]
        q_true = _random_q(rng, ids, scale=0.4)
        p, R = ik.fk(arm, q_true)
        q = ik.solve(arm, p, R, sc.HOME_Q[arm])
        assert np.all(q >= ids.joint_range[:, 0]) and np.all(q <= ids.joint_range[:, 1])
        p2, R2 = ik.fk(arm, q)
        perr, rerr = np.linalg.norm(p2 - p), np.linalg.norm(rotation_log(R2 @ R.T))
        assert (perr, rerr) == pytest.approx(ik.last_error, abs=1e-12)
        ok += perr < 1e-3 and rerr < 1e-2
    assert ok >= n - 1


def test_ik_does_not_depend_on_the_other_arm():
    """Bit-identical Jacobians and IK solutions whatever the other arm's joints were left at (mj_jac works relative
    to the root subtree's centre of mass, which includes the other arm): layout sampling reuses one ArmIK."""
    model, info = sc.build_scene(None, None)
    ik = ArmIK(model, info)
    rng = np.random.default_rng(0)
    target = ik.fk("right", _random_q(rng, info.arms["right"], scale=0.3))
    outs = []
    for other in (sc.HOME_Q["left"], _random_q(rng, info.arms["left"], scale=0.6)):
        ik.fk("left", other)
        outs.append((ik.jacobian("right", sc.HOME_Q["right"]), ik.solve("right", *target, sc.HOME_Q["right"])))
    np.testing.assert_array_equal(outs[0][0], outs[1][0])
    np.testing.assert_array_equal(outs[0][1], outs[1][1])


def test_ik_unreachable_target_stays_in_limits(robot):
    _, info, ik = robot
    ids = info.arms["left"]
    q = ik.solve("left", np.array([2.0, 0.3, 1.0]), None, sc.HOME_Q["left"])
    assert np.all(q >= ids.joint_range[:, 0]) and np.all(q <= ids.joint_range[:, 1])
    assert ik.last_error[0] > 0.5
    with pytest.raises(ValueError, match="arm"):
        ik.solve("middle", np.zeros(3))
    with pytest.raises(ValueError, match="target_pos"):
        ik.solve("left", np.zeros(2))


def test_interpolate_pose_line_and_slerp():
    p0, p1 = np.zeros(3), np.array([0.3, -0.1, 0.2])
    R0, R1 = np.eye(3), rotation_exp(np.array([0.0, 0.0, 1.2]))
    poses = interpolate_pose(p0, R0, p1, R1, 4)
    assert len(poses) == 4
    np.testing.assert_allclose(poses[-1][0], p1)
    np.testing.assert_allclose(poses[-1][1], R1, atol=1e-12)
    np.testing.assert_allclose(poses[1][0], 0.5 * p1)
    np.testing.assert_allclose(rotation_log(poses[1][1]), [0, 0, 0.6], atol=1e-12)
    with pytest.raises(ValueError):
        interpolate_pose(p0, R0, p1, R1, 0)


def _subtree(model, root):
    def below(b):
        while b > 0:
            if b == root:
                return True
            b = model.body_parentid[b]
        return False

    return [b for b in range(model.nbody) if below(b)]


def test_wrench_at_rest_is_the_supported_weight(atomic_env):
    """At rest the F/T sensor carries exactly the weight of the bodies below it (disc + hand + fingers):
    R_site F = -M g and R_site tau = -(c - p_site) x (M g) (MuJoCo reports the parent's wrench on the child)."""
    env = atomic_env
    env.reset()
    for _ in range(15):
        obs = env.step_action(env.last_action, render=False)
    m, d = env.model, env.data
    g = m.opt.gravity
    for k, arm in enumerate(sc.ARMS):
        ids = env.info.arms[arm]
        bodies = _subtree(m, ids.ft_body)
        names = {m.body(b).name for b in bodies}
        assert {f"{arm}_hand", f"{arm}_finger1", f"{arm}_finger2"} <= names
        M = sum(m.body_mass[b] for b in bodies)
        c = sum(m.body_mass[b] * d.xipos[b] for b in bodies) / M
        site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"{arm}_ft_site")
        Rs, ps = d.site_xmat[site].reshape(3, 3), d.site_xpos[site]
        for s in range(4):
            f, tau = obs["wrench"][s, k, :3], obs["wrench"][s, k, 3:]
            np.testing.assert_allclose(Rs @ f, -M * g, rtol=0.02, atol=0.02 * M * 9.81)
            np.testing.assert_allclose(Rs @ tau, -np.cross(c - ps, M * g), atol=0.02 * M * 9.81 * 0.05)
        assert np.linalg.norm(obs["wrench"][0, k, :3]) == pytest.approx(M * 9.81, rel=0.02)


def test_reset_is_deterministic_and_seeds_differ():
    a = SimEnv.make("atomic", seed=11, image_size=(24, 32))
    b = SimEnv.make("atomic", seed=11, image_size=(24, 32))
    c = SimEnv.make("atomic", seed=12, image_size=(24, 32), render=False)
    try:
        oa, ob = a.reset(), b.reset()
        np.testing.assert_array_equal(oa["state"], ob["state"])
        np.testing.assert_array_equal(oa["wrench"], ob["wrench"])
        for key in sc.CAMERAS:
            assert oa["images"][key].shape == (24, 32, 3) and oa["images"][key].dtype == np.uint8
            np.testing.assert_array_equal(oa["images"][key], ob["images"][key])
        assert a.layout == b.layout and a.layout != c.layout
        for (ta, xa), (tb, xb) in zip(
            a.task.expert(a, a.layout, a.rng_expert), b.task.expert(b, b.layout, b.rng_expert)
        ):
            assert ta == tb
            np.testing.assert_array_equal(xa, xb)
            sa, sb = a.step_action(xa, render=False), b.step_action(xb, render=False)
            np.testing.assert_array_equal(sa["state"], sb["state"])
            np.testing.assert_array_equal(sa["wrench"], sb["wrench"])
            if a.steps >= 8:
                break
        # a second reset replays the same start exactly
        np.testing.assert_array_equal(a.reset()["state"], oa["state"])
        # reset(task, seed, split) rebuilds the layout of that seed
        c.reset("atomic", 11, "train")
        assert c.layout == a.layout
        np.testing.assert_array_equal(c.observe()["state"], oa["state"])
    finally:
        a.close()
        b.close()
        c.close()


def test_step_api_shape_contract(atomic_env):
    env = atomic_env
    obs0 = env.reset()
    assert obs0["state"].shape == (16,) and obs0["wrench"].shape == (4, 2, 6) and obs0["images"] == {}
    chunk = np.tile(np.pad(obs0["state"], (0, 16)), (5, 1))
    obs, progress, done = env.step(chunk)
    assert set(obs) == {"state", "images", "wrench", "time"}
    assert obs["state"].shape == (16,) and obs["wrench"].shape == (4, 2, 6)
    assert isinstance(progress, float) and 0.0 <= progress <= 1.0 and isinstance(done, bool)
    assert env.steps == 5 and obs["time"] == pytest.approx(5 / 30)
    obs, _, _ = env.step(chunk[:3, :16])
    assert env.steps == 8
    for bad in (np.zeros((2, 7)), np.zeros((0, 16)), np.zeros((2, 3, 16))):
        with pytest.raises(ValueError, match="action_chunk"):
            env.step(bad)
    with pytest.raises(ValueError, match="non-finite"):
        env.step_action(np.full(16, np.nan))
    with pytest.raises(ValueError, match="split"):
        SimEnv.make("atomic", 0, split="test")
    with pytest.raises(ValueError, match="unknown task family"):
        SimEnv.make("juggling", 0)


def test_state_layout_and_gripper(atomic_env):
    env = atomic_env
    obs = env.reset()
    s = obs["state"]
    np.testing.assert_array_equal(s[0:7], env.arm_q("left"))
    np.testing.assert_array_equal(s[8:15], env.arm_q("right"))
    np.testing.assert_allclose(s[[7, 15]], [env.layout.params["gripper"][a] for a in ("left", "right")], atol=0.02)
    a = s.copy()
    a[7], a[15] = 1.0, 0.0  # open left, close right
    for _ in range(20):
        obs = env.step_action(a, render=False)
    assert obs["state"][7] > 0.97 and obs["state"][15] < 0.03
    assert env.gripper_opening("left") == pytest.approx(obs["state"][7] * 2 * 0.04, abs=1e-6)

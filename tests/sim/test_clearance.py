"""Path clearance (amc_jax.sim.clearance) against an independent reference: MuJoCo's pairwise signed distance
(`mj_geomDistance`) between every arm geom and every other colliding geom, on the original model."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from amc_jax.sim import scene as sc
from amc_jax.sim.clearance import Clearance
from amc_jax.sim.control import ArmIK


@pytest.fixture(scope="module")
def robot():
    model, info = sc.build_scene(None, None)
    return model, info, ArmIK(model, info), Clearance(model, info, margin=0.01)


def _owner(model, g):
    b = int(model.geom_bodyid[g])
    while b > 0:
        name = model.body(b).name
        for arm in sc.ARMS:
            if name == f"{arm}_link0":
                return arm
        b = int(model.body_parentid[b])
    return "obstacle"


def _min_distance(model, q):
    """Smallest signed distance between geoms of different owners (an arm vs the other arm or an obstacle), at most
    0.05 m (mj_geomDistance's search bound)."""
    data = mujoco.MjData(model)
    for arm, qa in q.items():
        data.qpos[model.jnt_qposadr[[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{arm}_joint{i}")
                                     for i in range(1, 8)]]] = qa  # fmt: skip
    mujoco.mj_kinematics(model, data)
    live = [g for g in range(model.ngeom) if model.geom_contype[g] or model.geom_conaffinity[g]]
    owner = {g: _owner(model, g) for g in live}
    best = np.inf
    fromto = np.zeros(6)
    for i, g1 in enumerate(live):
        for g2 in live[i + 1 :]:
            a, b = owner[g1], owner[g2]
            if a == b or "obstacle" not in (a, b) and {a, b} != {"right", "left"}:
                continue
            b1, b2 = int(model.geom_bodyid[g1]), int(model.geom_bodyid[g2])
            if model.body_parentid[b1] == b2 or model.body_parentid[b2] == b1:
                continue  # a link mounted on its parent (link0 on the shelf): MuJoCo's parent filter, as in the sim
            best = min(best, mujoco.mj_geomDistance(model, data, g1, g2, 0.05, fromto))
    return best


def _pose(ik, arm, p, R=sc.HOME_R):
    q = ik.solve(arm, np.asarray(p, float), R, sc.HOME_Q[arm], max_iters=300)
    assert ik.last_error[0] < 1e-3
    return q


def test_home_is_clear_and_matches_the_reference(robot):
    model, _, _, clear = robot
    q = {arm: sc.HOME_Q[arm] for arm in sc.ARMS}
    clear.set_pose(q)
    assert clear.contacts() == [] and _min_distance(model, q) > 0.01


@pytest.mark.parametrize("height", [0.005, 0.03, 0.06, 0.12])
def test_table_clearance_follows_the_signed_distance(robot, height):
    """The right TCP lowered towards the table: reported iff some pair is closer than the margin."""
    model, _, ik, clear = robot
    q = {"right": _pose(ik, "right", [0.5, -0.3, sc.TABLE_TOP_Z + height]), "left": sc.HOME_Q["left"]}
    clear.set_pose(q)
    got = clear.contacts()
    ref = _min_distance(model, q)
    assert bool(got) == (ref < clear.margin), (got, ref)
    assert all({a, b} == {"right", "obstacle"} for a, b, _ in got)
    if got:
        assert min(d for _, _, d in got) == pytest.approx(ref, abs=1e-6)


def test_the_two_arms_see_each_other(robot):
    model, _, ik, clear = robot
    far = {"right": _pose(ik, "right", [0.55, -0.2, 1.0]), "left": _pose(ik, "left", [0.55, 0.2, 1.0])}
    near = {"right": _pose(ik, "right", [0.55, -0.02, 1.0]), "left": _pose(ik, "left", [0.55, 0.02, 1.0])}
    clear.set_pose(far)
    assert clear.contacts() == []
    clear.set_pose(near)
    got = clear.contacts()
    assert got and any({a, b} == {"right", "left"} for a, b, _ in got)
    assert _min_distance(model, near) < 0
    # a path that goes from far to near and back is not clear; the far pose held is
    path = {arm: np.stack([far[arm], near[arm], far[arm]]) for arm in sc.ARMS}
    assert not clear.path_clear(path, stride=1)
    assert clear.path_clear({arm: np.stack([far[arm]] * 4) for arm in sc.ARMS}, stride=2)


def test_objects_of_a_task_scene_are_obstacles():
    from amc_jax.sim.tasks import make_task
    from amc_jax.sim.tasks.atomic import scene_anchors

    task = make_task("fruit")
    lay = task.sample_layout(np.random.default_rng(0), "train")
    model, info = sc.build_scene(task, lay)
    ik, clear = ArmIK(model, info), Clearance(model, info)
    anchors = scene_anchors(model)
    assert len(anchors) > 0 and np.all(anchors[:, 2] > sc.TABLE_TOP_Z)
    fruit = [a for a in anchors if a[1] < -0.05 and a[2] < sc.TABLE_TOP_Z + 0.08]  # a fruit on the right side
    assert fruit
    top = fruit[0]
    for dz, touching in ((0.0, True), (0.15, False)):
        q = {"right": _pose(ik, "right", top + [0, 0, dz]), "left": sc.HOME_Q["left"]}
        clear.set_pose(q)
        assert bool(clear.contacts()) == touching
        assert (_min_distance(model, q) < clear.margin) == touching


def test_bad_arguments():
    model, info = sc.build_scene(None, None)
    with pytest.raises(ValueError, match="margin"):
        Clearance(model, info, margin=-1.0)
    clear = Clearance(model, info)
    with pytest.raises(ValueError, match="equal lengths"):
        clear.path_clear({"right": np.zeros((3, 7)), "left": np.zeros((2, 7))})

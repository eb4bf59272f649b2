"""Atomic-motion family: FK of the recorded states shows the commanded atom(s) at rates above the SPEC label gate,
prompts come from amc_jax.atoms, pairs are compatible, the expert reaches its commanded displacement, and OOD
start poses never occur in the train split."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from amc_jax import atoms
from amc_jax.sim import scene as sc
from amc_jax.sim.control import rotation_log
from amc_jax.sim.env import SimEnv
from amc_jax.sim.env import seed_streams
from amc_jax.sim.tasks import make_task
from amc_jax.sim.tasks.atomic import AtomicTask
from amc_jax.sim.tasks.atomic import episode_mode
from amc_jax.sim.tasks.atomic import episode_prompt

GATE_LIN, GATE_ANG = 0.02, 0.075  # SPEC section 2 normalizers (m/s, rad/s)


def _tcp_from_state(model, data, ids, q):
    """Independent FK: MuJoCo C kinematics on a fresh MjData, TCP = the MJCF's tcp site, frame = link7."""
    data.qpos[ids.qpos_adr] = q
    mujoco.mj_kinematics(model, data)
    return data.site_xpos[ids.tcp_site].copy(), data.xmat[ids.link7].reshape(3, 3).copy()


def _run(seed, split="train"):
    env = SimEnv.make("atomic", seed, split=split, render=False)
    states = [env.observe()["state"]]
    for _, a in env.task.expert(env, env.layout, env.rng_expert):
        states.append(env.step_action(a, render=False)["state"])
    return env, np.stack(states)


@pytest.mark.parametrize("seed", range(6))
def test_fk_of_recorded_state_shows_commanded_atoms(seed):
    env, states = _run(seed)
    model, info = env.model, env.info
    data = mujoco.MjData(model)
    cmds = env.layout.params["commands"]
    state_q = {"left": states[:, 0:7], "right": states[:, 8:15]}
    steps = env.layout.params["steps"]
    for arm in sc.ARMS:
        ids = info.arms[arm]
        p0, R0 = _tcp_from_state(model, data, ids, state_q[arm][0])
        p1, R1 = _tcp_from_state(model, data, ids, state_q[arm][-1])
        dp, dr = p1 - p0, rotation_log(R1 @ R0.T)
        if arm not in cmds:  # a holding arm stays put
            assert np.linalg.norm(dp) < 0.005 and np.linalg.norm(dr) < np.deg2rad(1.0)
            continue
        moved = set()
        for k in cmds[arm]:
            kind, axis, sign = atoms.SIGNED_COMPONENTS[k]
            moved.add((kind, axis))
            # the dominant sign of the commanded axis is the commanded sign, over the whole episode ...
            assert sign * (dp if kind == 0 else dr)[axis] > 0.05
            # ... and over a 50-step horizon in the middle of the motion the rate clears the label gate by 2x
            t0 = min(5, steps - 50)
            a0 = _tcp_from_state(model, data, ids, state_q[arm][t0])
            a1 = _tcp_from_state(model, data, ids, state_q[arm][t0 + 50])
            rate = (a1[0] - a0[0]) if kind == 0 else rotation_log(a1[1] @ a0[1].T)
            rate = sign * rate[axis] / (50 / 30)
            assert rate > 2 * (GATE_LIN if kind == 0 else GATE_ANG)
        # components that were not commanded stay small relative to the commanded ones
        for kind in (0, 1):
            for axis in range(3):
                if (kind, axis) not in moved:
                    v = (dp if kind == 0 else dr)[axis]
                    assert abs(v) < (0.02 if kind == 0 else 0.08), (arm, kind, axis, v)
    assert env.normalized_progress() > 0.97


def test_hold_episode_holds():
    task = AtomicTask()
    for seed in range(200):
        lay = task.sample_layout(seed_streams(seed)["layout"], "train")
        if lay.params["mode"] == "hold":
            break
    else:
        pytest.fail("no hold layout in 200 seeds")
    env, states = _run(seed)
    assert env.layout.params["prompt"] == "hold the right arm still and hold the left arm still"
    assert np.abs(states - states[0]).max() < 1e-3
    assert env.normalized_progress() == pytest.approx(1.0)


@pytest.mark.parametrize("mixed_pairs", [True, False])
def test_layout_distribution_prompts_and_pairs(mixed_pairs):
    task = make_task("atomic") if mixed_pairs else AtomicTask(mixed_pairs=False)
    assert task.mixed_pairs == mixed_pairs  # the default covers every compatible pair (SPEC section 2)
    modes = set()
    for seed in range(40):
        lay = task.sample_layout(np.random.default_rng(seed), "train")
        p = lay.params
        modes.add(p["mode"])
        assert p["mode"] == episode_mode(p["commands"])
        for ks in p["commands"].values():
            assert len(ks) in (1, 2)
            if len(ks) == 2:
                assert atoms.compatible(*ks)
                if not mixed_pairs:
                    # the option: both translations or both rotations (balanced under the SPEC gate at any speed)
                    assert atoms.SIGNED_COMPONENTS[ks[0]][0] == atoms.SIGNED_COMPONENTS[ks[1]][0]
        assert p["prompt"] == episode_prompt(p["commands"])
        if p["mode"] == "single":
            ((arm, (k,)),) = p["commands"].items()
            assert p["prompt"] == atoms.atom_prompt({arm: k})
        if p["mode"] == "both":
            assert p["prompt"] == atoms.atom_prompt({a: ks[0] for a, ks in p["commands"].items()})
        assert lay == type(lay).from_json(lay.to_json())
    assert modes >= {"single", "both", "single_pair", "both_pair"}


def test_ood_start_poses_never_in_train_split():
    task = make_task("atomic")
    train = [task.sample_layout(np.random.default_rng(s), "train") for s in range(50)]
    ood = [task.sample_layout(np.random.default_rng(1000 + s), "ood") for s in range(15)]
    assert all(task.classify_split(lay) == "train" for lay in train)
    assert all(task.classify_split(lay) == "ood" for lay in ood)
    assert all(lay.split == "ood" for lay in ood) and all(lay.split == "train" for lay in train)


def test_closed_loop_step_reports_progress_and_done():
    """The expert's actions fed through the evaluation API in 10-step chunks: progress rises, done at success."""
    env = SimEnv.make("atomic", 4, render=False)
    actions = np.stack([a for _, a in env.task.expert(env, env.layout, env.rng_expert)])
    env.reset()
    progress, done, seen = 0.0, False, []
    for k in range(0, len(actions), 10):
        obs, progress, done = env.step(actions[k : k + 10])
        seen.append(progress)
        if done:
            break
    assert done and progress >= 0.95 and env.task.success(env, env.layout)
    assert all(b >= a - 0.02 for a, b in zip(seen, seen[1:]))
    assert seen[0] < 0.5


def test_mixed_pairs_option():
    task = AtomicTask(mixed_pairs=True)
    mixed = 0
    for seed in range(60):
        for ks in task.sample_layout(np.random.default_rng(seed), "train").params["commands"].values():
            if len(ks) == 2:
                assert atoms.compatible(*ks)
                mixed += atoms.SIGNED_COMPONENTS[ks[0]][0] != atoms.SIGNED_COMPONENTS[ks[1]][0]
    assert mixed > 0


def _start_tcp(task, lay):
    from amc_jax.sim.tasks.atomic import _robot_ik

    ik = _robot_ik()
    return {arm: ik.fk(arm, np.asarray(lay.params["start_q"][arm])) for arm in sc.ARMS}


def test_start_poses_spread_over_the_workspace():
    """Scheduled episodes start anywhere in the workspace box (not near home): per arm the start TCPs span most
    of each axis, many lie far from the home TCP, and the wrist is tilted and yawed."""
    from amc_jax.sim.tasks import atomic as at

    task = AtomicTask()
    starts = {arm: [] for arm in sc.ARMS}
    tilts = []
    for i in range(24):
        lay = task.for_episode(i).sample_layout(np.random.default_rng(100 + i), "train")
        assert lay.params["episode_index"] == i
        for arm, (p, R) in _start_tcp(task, lay).items():
            starts[arm].append(p)
            tilts.append(at.tilt(R))
            assert at._inside(arm, p)
    box = np.array([np.subtract(*at.WORKSPACE_X[::-1]), 0.6, np.subtract(*at.WORKSPACE_Z[::-1])])
    for arm, ps in starts.items():
        ps = np.array(ps)
        assert np.all(np.ptp(ps, axis=0) > 0.5 * box), (arm, np.ptp(ps, axis=0))
        far = np.linalg.norm(ps - sc.HOME_TCP[arm], axis=1) > 0.15
        assert far.mean() > 0.5, (arm, far.mean())
    assert max(tilts) <= at.TILT_TRAIN[1] + 0.02 and np.mean(tilts) > 0.05


def test_schedule_commands_and_scene_per_episode():
    from amc_jax.sim.tasks import atomic_schedule

    task = AtomicTask()
    for i in (0, 1, 5):
        lay = task.for_episode(i).sample_layout(np.random.default_rng(i), "train")
        p = lay.params
        assert p["commands"] == atomic_schedule.episode_commands(i)
        assert p["prompt"] == episode_prompt(p["commands"])
        fam = atomic_schedule.episode_scene(i)
        assert (p["scene"] or {}).get("family") == fam
        if fam is not None:
            assert (
                p["scene"]["split"] == "train"
                and make_task(fam).classify_split(
                    type(lay)(p["scene"]["family"], p["scene"]["split"], p["scene"]["seed"], p["scene"]["params"])
                )
                == "train"
            )
    with pytest.raises(ValueError, match="episode_index"):
        AtomicTask(episode_index=-1)


def test_scene_episode_runs_clear_of_the_task_objects():
    """An atomic episode among the fruit objects: the objects are in the scene, an arm starts hovering over one,
    and the whole expert run touches no object (no contact with a robot geom; every object stays where it was)."""
    task = AtomicTask().for_episode(1)  # schedule: fruit scene
    env = SimEnv.make(task, 7, render=False)
    m, d = env.model, env.data
    scene = env.layout.params["scene"]
    assert scene["family"] == "fruit"
    robot_model, _ = sc.build_scene(None, None)
    assert m.nbody > robot_model.nbody  # the fruit and boxes were added
    robot_root = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{arm}_link0") for arm in sc.ARMS}

    def is_robot(body):
        while body > 0:
            if body in robot_root:
                return True
            body = int(m.body_parentid[body])
        return False

    free = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    assert free
    q_free0 = np.concatenate([d.qpos[m.jnt_qposadr[j] : m.jnt_qposadr[j] + 3] for j in free])
    for _, a in env.task.expert(env, env.layout, env.rng_expert):
        env.step_action(a, render=False)
        for c in d.contact[: d.ncon]:
            b1, b2 = int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])
            assert not (is_robot(b1) or is_robot(b2)), (m.body(b1).name, m.body(b2).name)
    q_free1 = np.concatenate([d.qpos[m.jnt_qposadr[j] : m.jnt_qposadr[j] + 3] for j in free])
    np.testing.assert_allclose(q_free1, q_free0, atol=2e-3)
    assert env.normalized_progress() > 0.97
    env.close()

"""End to end: joint-space horizons -> MJX FK -> gate, against MuJoCo C FK + the float64 numpy gate.

Known motions of the built-in robot, from its ready pose (TCP pointing down, so link7's z is the base -z):
  * joint 7 turning at +0.3 rad/s spins the TCP about its own axis: no translation, rotation about -z: "-rz";
  * a joint path from differential IK (C Jacobian) moving the TCP +x at 5 cm/s with fixed orientation: "+x";
the other arm stands still: "hold".
"""

import jax
import mujoco
import numpy as np
import pytest
from _labels_reference import ref_label

from amc_jax.atoms import ATOM_INDEX
from amc_jax.atoms import HOLD
from amc_jax.conventions import LabelKind
from amc_jax.kinematics import Robot
from amc_jax.labels import LabelConfig
from amc_jax.labels import Labeler
from amc_jax.labels.labeler import shared_labeler

READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
CFG = LabelConfig()


@pytest.fixture(scope="module")
def robot():
    return Robot.builtin()


@pytest.fixture(scope="module")
def labeler(robot):
    return shared_labeler(robot, CFG)


def _ready_state():
    s = np.zeros(16)
    s[0:7], s[8:15] = READY, READY
    s[7] = s[15] = 1.0
    return s


def _ik_path(robot, arm, velocity, steps=50, fps=30.0):
    """Joint path (steps + 1, 16 state) moving `arm`'s TCP at `velocity` (m/s) with fixed orientation."""
    m = robot.model
    d = mujoco.MjData(m)
    state = _ready_state()
    qpos = np.asarray(robot.qpos_from_state(state[None]))[0].astype(np.float64)
    adr = robot.arm_qpos_indices(arm)
    dofs = np.array([m.jnt_dofadr[m.jnt_qposadr.tolist().index(a)] for a in adr])
    body = m.body(f"{arm}_link7").id

    def tcp(q):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        r = d.xmat[body].reshape(3, 3)
        return d.xpos[body] + r @ np.array([0, 0, 0.2]), r

    p0, r0 = tcp(qpos)
    path = [qpos.copy()]
    for k in range(1, steps + 1):
        target = p0 + np.asarray(velocity) * k / fps
        for _ in range(3):  # Newton steps on [position, orientation] error
            p, r = tcp(qpos)
            mujoco.mj_comPos(m, d)
            jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
            mujoco.mj_jac(m, d, jp, jr, p, body)
            j = np.concatenate([jp[:, dofs], jr[:, dofs]])
            from scipy.spatial.transform import Rotation

            err = np.concatenate([target - p, Rotation.from_matrix(r0 @ r.T).as_rotvec()])
            qpos[adr] += np.linalg.lstsq(j, err, rcond=None)[0]
        path.append(qpos.copy())
    return np.asarray(robot.state_from_qpos(np.asarray(path, np.float32)))


def test_joint7_spin_is_minus_rz_and_static_arm_holds(robot, labeler):
    h = np.tile(_ready_state(), (51, 1))
    h[:, 8 + 6] += 0.3 * np.arange(51) / 30.0  # right arm joint 7
    out = jax.tree.map(np.asarray, labeler(h[None]))
    assert out.kind.shape == (1, 2)
    assert out.kind[0, 0] == LabelKind.SINGLE and out.atoms[0, 0, 0] == ATOM_INDEX["-rz"]
    assert out.kind[0, 1] == LabelKind.HOLD and out.atoms[0, 1, 0] == HOLD
    np.testing.assert_allclose(out.displacement[0, 0], [0, 0, 0, 0, 0, -0.5], atol=2e-4)


def test_ik_translation_is_plus_x_and_matches_c_fk_reference(robot, labeler):
    h = _ik_path(robot, "right", (0.05, 0.0, 0.0))
    out = jax.tree.map(np.asarray, labeler(h[None]))
    assert out.kind[0, 0] == LabelKind.SINGLE and out.atoms[0, 0, 0] == ATOM_INDEX["+x"]
    assert out.kind[0, 1] == LabelKind.HOLD
    np.testing.assert_allclose(out.displacement[0, 0], [0.05 * 50 / 30, 0, 0, 0, 0, 0], atol=1e-4)
    # reference: C FK poses + numpy gate
    pos, rot = robot.fk_numpy(np.asarray(robot.qpos_from_state(h), np.float64))
    ref = ref_label(pos[:, 0], rot[:, 0], CFG)
    assert ref["kind"] == LabelKind.SINGLE and ref["atoms"] == [ATOM_INDEX["+x"], -1]
    np.testing.assert_allclose(out.displacement[0, 0], ref["displacement"], atol=2e-5)


def test_random_joint_motions_match_c_fk_and_numpy_gate(robot, labeler):
    rng = np.random.default_rng(11)
    n = 16
    base = np.tile(_ready_state(), (n, 1)) + rng.normal(0, 0.2, (n, 16)) * (np.arange(16) % 8 != 7)
    vel = rng.normal(0, 0.15, (n, 16)) * (np.arange(16) % 8 != 7)
    vel[::4] = 0.0  # some static arms
    vel[1::4, :8] = 0.0
    t = np.arange(51) / 30.0
    h = (base[:, None] + vel[:, None] * t[None, :, None]).astype(np.float32)
    out = jax.tree.map(np.asarray, labeler(h.reshape(4, 4, 51, 16)))
    assert out.kind.shape == (4, 4, 2) and out.weights.shape == (4, 4, 2, 13)
    pos, rot = robot.fk_numpy(np.asarray(robot.qpos_from_state(h), np.float64))
    checked = 0
    for i in range(n):
        j = np.unravel_index(i, (4, 4))
        for a in range(2):
            ref = ref_label(pos[i, :, a], rot[i, :, a], CFG)
            np.testing.assert_allclose(out.displacement[j][a], ref["displacement"], atol=5e-5)
            if min(ref["margin_p"], ref["margin_s"]) < 1e-3:
                continue
            checked += 1
            assert out.kind[j][a] == ref["kind"], (i, a)
            np.testing.assert_allclose(out.weights[j][a], ref["weights"], atol=1e-4)
    assert checked >= 20


def test_state_arm_joint_and_qpos_inputs_agree(robot, labeler):
    h = _ik_path(robot, "left", (0.0, 0.0, -0.04))
    out_state = jax.tree.map(np.asarray, labeler(h[None]))
    qpos = np.asarray(robot.qpos_from_state(h))
    out_qpos = jax.tree.map(np.asarray, labeler(qpos[None]))
    arm_only = np.concatenate([h[:, 0:7], h[:, 8:15]], axis=-1)
    out_arm = jax.tree.map(np.asarray, labeler(arm_only[None]))
    assert out_state.kind[0, 1] == LabelKind.SINGLE and out_state.atoms[0, 1, 0] == ATOM_INDEX["-z"]
    for o in (out_qpos, out_arm):
        np.testing.assert_array_equal(o.kind, out_state.kind)
        np.testing.assert_allclose(o.displacement, out_state.displacement, atol=1e-6)


def test_no_retrace_within_a_bucket_and_clear_errors(robot, labeler):
    lab = labeler
    h = np.tile(_ready_state(), (51, 1)).astype(np.float32)
    lab(h[None])  # compiles the 16 bucket unless an earlier test did
    before = lab.trace_count
    for b in (1, 5, 16, 9):  # all pad to the 16 bucket
        out = lab(np.broadcast_to(h, (b, 51, 16)))
        assert out.kind.shape == (b, 2)
        assert np.all(np.asarray(out.kind) == LabelKind.HOLD)
    lab(np.asarray(robot.qpos_from_state(h))[None])  # qpos input: same executable
    assert lab.trace_count == before
    assert isinstance(lab, Labeler)
    with pytest.raises(ValueError, match=r"\(\.\.\., 51, D\)"):
        lab(h[None, :50])
    with pytest.raises(ValueError, match="matches neither the state"):
        lab(h[None, :, :15])
    assert shared_labeler(robot, CFG) is shared_labeler(robot, CFG)

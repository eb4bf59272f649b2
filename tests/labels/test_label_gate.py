"""The horizon gate on TCP trajectories whose motion is known by construction, and against a float64 numpy
re-implementation (`_labels_reference.py`) on random inputs.

Trajectories are piecewise-constant twists, one per 10-step block: translation velocity v (m/s, base frame) and
spatial angular velocity w (rad/s), integrated exactly (R_{t+1} = exp(w dt) R_t), from a random start pose. A
block's score is then exactly v / 0.02 and w / 0.075.
"""

import math

import jax
import numpy as np
import pytest
from _labels_reference import ref_gate
from _labels_reference import ref_label
from scipy.spatial.transform import Rotation

from amc_jax.atoms import ATOM_INDEX
from amc_jax.atoms import HOLD
from amc_jax.atoms import OPPOSITE
from amc_jax.conventions import LabelKind
from amc_jax.labels import LabelConfig
from amc_jax.labels import block_scores
from amc_jax.labels import gate
from amc_jax.labels import label_poses

CFG = LabelConfig()
TS, RS = CFG.trans_scale, CFG.rot_scale
AXES = {"x": 0, "y": 1, "z": 2}


def twist_for(atom: str, score: float) -> np.ndarray:
    """6-vector [v, w] whose only nonzero block score is `score` on `atom`."""
    sign = 1.0 if atom[0] == "+" else -1.0
    tw = np.zeros(6)
    if atom[1] == "r":
        tw[3 + AXES[atom[2]]] = sign * score * RS
    else:
        tw[AXES[atom[1]]] = sign * score * TS
    return tw


def trajectory(block_twists, seed=0, cfg=CFG):
    """Poses (H + 1) from per-block twists (n_blocks, 6), starting at a random pose."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-0.5, 0.5, 3) + [0.5, 0, 1.0]
    r = Rotation.random(random_state=seed).as_matrix()
    dt = 1.0 / cfg.fps
    pos, rot = [p], [r]
    for b in range(cfg.n_blocks):
        v, w = np.asarray(block_twists[b][:3]), np.asarray(block_twists[b][3:])
        step = Rotation.from_rotvec(w * dt).as_matrix()
        for _ in range(cfg.block_len):
            p = p + v * dt
            r = step @ r
            pos.append(p)
            rot.append(r)
    return np.asarray(pos, np.float32), np.asarray(rot, np.float32)


_label_jit = jax.jit(label_poses, static_argnums=2)  # LabelConfig is frozen, hence hashable


def run(block_twists, cfg=CFG, seed=0):
    pos, rot = trajectory(block_twists, seed, cfg)
    out = _label_jit(pos, rot, cfg)
    return jax.tree.map(np.asarray, out), pos, rot


@pytest.mark.parametrize("atom", [a for a in ATOM_INDEX if a != "hold"])
def test_every_single_atom_and_sign(atom):
    k = ATOM_INDEX[atom]
    tw = twist_for(atom, 2.0)
    out, pos, rot = run([tw] * 5, seed=k)
    assert out.kind == LabelKind.SINGLE
    assert list(out.atoms) == [k, -1]
    np.testing.assert_array_equal(out.weights, np.eye(13)[k])
    # displacement: the constant twist over 50 / 30 s, signed, in the base frame
    np.testing.assert_allclose(out.displacement, tw * 50 / 30, atol=2e-5)
    assert out.n_active == 5


@pytest.mark.parametrize("pair", [("+x", "+z"), ("-y", "+rz"), ("+rx", "-ry"), ("-x", "+y")])
def test_compatible_dual(pair):
    a, b = pair
    tw = twist_for(a, 1.5) + twist_for(b, 1.5 - 0.02)  # a slightly stronger: p(a) = sigmoid(0.2) = 0.55
    out, *_ = run([tw] * 5)
    assert out.kind == LabelKind.DUAL
    assert list(out.atoms) == [ATOM_INDEX[a], ATOM_INDEX[b]]
    pa = 1.0 / (1.0 + math.exp(-0.02 / CFG.temperature))
    np.testing.assert_allclose(out.weights[[ATOM_INDEX[a], ATOM_INDEX[b]]], [pa, 1 - pa], atol=1e-4)
    assert out.weights.sum() == pytest.approx(1.0, abs=1e-6)


def test_opposite_pair_never_dual_and_opposing_block_rejects():
    fwd, back = twist_for("+x", 1.0), twist_for("-x", 1.0)
    out, *_ = run([fwd, fwd, fwd, back, back])  # p = 0.6 / 0.4 over an opposite pair: drop
    assert out.kind == LabelKind.DROP and list(out.atoms) == [-1, -1]
    np.testing.assert_allclose(out.weights[[0, 1]], [0.6, 0.4], atol=1e-4)
    out, *_ = run([fwd, fwd, fwd, fwd, back])  # p(+x) = 0.8 would be single, but block 5 goes -x
    assert out.kind == LabelKind.NONE and list(out.atoms) == [-1, -1] and out.weights.sum() == 0
    out, *_ = run([fwd, fwd, fwd, fwd, twist_for("+y", 1.0)])  # a non-opposite block does not reject
    assert out.kind == LabelKind.SINGLE and out.atoms[0] == 0
    # a dual whose atom is opposed by a block's top atom is rejected too
    diag = twist_for("+x", 1.0) + twist_for("+z", 1.0)
    opposing = twist_for("-z", 1.0) + twist_for("+x", 0.999)  # top -z, but only ~0.1 of evidence: p3 <= 0.12
    out, *_ = run([diag, diag, diag, diag, opposing])
    assert out.kind == LabelKind.NONE and out.probs[ATOM_INDEX["-z"]] == pytest.approx(0.1, abs=1e-3)
    out, *_ = run([diag, diag, diag, diag, diag])
    assert out.kind == LabelKind.DUAL


def test_hold_and_activity_threshold_both_sides():
    out, *_ = run([np.zeros(6)] * 5)
    assert out.kind == LabelKind.HOLD and list(out.atoms) == [HOLD, -1]
    np.testing.assert_array_equal(out.weights, np.eye(13)[HOLD])
    assert out.n_active == 0 and np.all(np.isfinite(out.displacement))
    for atom in ("+x", "-rz"):
        above, *_ = run([twist_for(atom, 0.1515)] * 5)
        below, *_ = run([twist_for(atom, 0.1485)] * 5)
        assert above.kind == LabelKind.SINGLE and above.atoms[0] == ATOM_INDEX[atom] and above.n_active == 5
        assert below.kind == LabelKind.HOLD and below.n_active == 0


def test_single_vs_dual_threshold_both_sides():
    # every block: +x and +y with score gap d -> p1 = sigmoid(d / T); p1 = 0.65 at d = T logit(0.65)
    d0 = CFG.temperature * math.log(0.65 / 0.35)
    for d, kind in ((d0 + 0.004, LabelKind.SINGLE), (d0 - 0.004, LabelKind.DUAL)):
        out, *_ = run([twist_for("+x", 1.0) + twist_for("+y", 1.0 - d)] * 5)
        assert out.kind == kind
        assert out.probs[0] == pytest.approx(1 / (1 + math.exp(-d / CFG.temperature)), abs=1e-4)


def test_dual_p3_threshold_both_sides():
    # 4 blocks split +x/+y evenly (0.4 each); block 5: +z top with weight w, +x second. p3 = p(+z) = w / 5.
    even = twist_for("+x", 1.0) + twist_for("+y", 1.0)
    for w, kind in ((0.59, LabelKind.DUAL), (0.61, LabelKind.DROP)):
        gap = CFG.temperature * math.log(w / (1 - w))
        last = twist_for("+z", 1.0) + twist_for("+x", 1.0 - gap)
        out, *_ = run([even, even, even, even, last])
        assert out.kind == kind, (w, out)
        assert out.probs[ATOM_INDEX["+z"]] == pytest.approx(w / 5, abs=1e-4)


def test_inactive_fraction_rules():
    fwd, still = twist_for("+x", 1.0), np.zeros(6)
    out, *_ = run([fwd, still, still, still, still])  # p(hold) = 0.8 >= 0.65, but 1 of 5 active: rejected
    assert out.kind == LabelKind.NONE and out.n_active == 1
    out, *_ = run([fwd, fwd, still, still, still])  # hold 0.6 + x 0.4: not single, dual has hold: drop
    assert out.kind == LabelKind.DROP
    np.testing.assert_allclose(out.weights[[0, HOLD]], [0.4, 0.6], atol=1e-4)
    strict = LabelConfig(inactive_rejects_drop=True)
    out, *_ = run([fwd, fwd, still, still, still], cfg=strict)
    assert out.kind == LabelKind.NONE
    out, *_ = run([fwd, fwd, fwd, fwd, still])  # 4 active, p(+x) = 0.8: single
    assert out.kind == LabelKind.SINGLE
    out, *_ = run([fwd, fwd, fwd, fwd, still], cfg=LabelConfig(min_active_frac=0.9))  # 4 / 5 < 0.9: rejected
    assert out.kind == LabelKind.NONE


def test_rotation_of_exactly_pi_and_degenerate_inputs_are_finite():
    cfg = CFG
    pos = np.zeros((cfg.horizon + 1, 3), np.float32)
    rot = np.tile(np.eye(3, dtype=np.float32), (cfg.horizon + 1, 1, 1))
    rot[10:] = np.diag([1.0, -1.0, -1.0])  # a jump of exactly pi about x inside block 1
    out = jax.tree.map(np.asarray, _label_jit(pos, rot, cfg))
    for leaf in out:
        assert np.all(np.isfinite(leaf))
    assert abs(out.displacement[3]) == pytest.approx(math.pi, abs=1e-5)
    # pi / (1/3 s) / 0.075 is a huge score on +-rx; the other blocks are still
    assert out.kind == LabelKind.NONE and out.n_active == 1

    # gradients of the continuous outputs stay finite at zero motion and at pi
    def f(p, r):
        out = label_poses(p, r, cfg)
        return out.displacement.sum() + out.probs[0]

    for args in ((pos, rot), (pos, np.tile(np.eye(3, dtype=np.float32), (cfg.horizon + 1, 1, 1)))):
        g = jax.jit(jax.grad(f, argnums=(0, 1)))(*args)
        assert all(np.all(np.isfinite(np.asarray(x))) for x in g)


def test_scores_are_exact_twists_over_scales():
    tw = np.array([[0.01, -0.02, 0.03, 0.05, -0.1, 0.2]] * 5) * np.arange(1, 6)[:, None]
    pos, rot = trajectory(tw, seed=3)
    s = np.asarray(block_scores(pos, rot, CFG))
    comp = tw / np.array([TS] * 3 + [RS] * 3)
    np.testing.assert_allclose(s[:, 0::2], comp, atol=2e-3)
    np.testing.assert_allclose(s[:, 1::2], -comp, atol=2e-3)


def _random_scores(rng, n):
    """Scores with the +/- structure of real ones: blocks inactive, single-dominant or two-component."""
    comp = rng.normal(0, 0.03, size=(n, 5, 6))
    mode = rng.integers(0, 4, size=(n, 5))
    for i in range(n):
        for b in range(5):
            c1, c2 = rng.choice(6, 2, replace=False)
            mag = rng.uniform(0.1, 3.0)
            if mode[i, b] >= 1:
                comp[i, b, c1] += rng.choice([-1, 1]) * mag
            if mode[i, b] >= 2:
                comp[i, b, c2] += rng.choice([-1, 1]) * mag * rng.uniform(0.8, 1.0)
    # each row reuses one block pattern now and then, so single/dual outcomes are common
    same = rng.random(n) < 0.5
    comp[same] = comp[same][:, :1]
    return np.stack([comp, -comp], axis=-1).reshape(n, 5, 12).astype(np.float32)


@pytest.mark.parametrize(
    "cfg", [CFG, LabelConfig(single_p1=0.55, dual_p3_max=0.2, temperature=0.3, inactive_rejects_drop=True)]
)
def test_gate_matches_numpy_reference_on_random_scores(cfg):
    rng = np.random.default_rng(7)
    scores = _random_scores(rng, 600)
    kind, atoms, weights, probs, n_active = jax.tree.map(np.asarray, jax.jit(gate, static_argnums=1)(scores, cfg))
    checked, kinds = 0, set()
    for i in range(len(scores)):
        ref = ref_gate(scores[i], cfg)
        np.testing.assert_allclose(probs[i], ref["probs"], atol=1e-5)
        assert n_active[i] == ref["n_active"]
        if ref["margin_p"] < 1e-6:  # same float32 scores on both sides: only the float32 sums can differ
            continue
        checked += 1
        kinds.add(ref["kind"])
        assert kind[i] == ref["kind"], (i, scores[i])
        assert list(atoms[i]) == ref["atoms"]
        np.testing.assert_allclose(weights[i], ref["weights"], atol=1e-5)
    assert checked > 450 and kinds == {0, 1, 2, 3, 4}, (checked, kinds)
    # invariants on every row, near-threshold ones included
    np.testing.assert_allclose(probs.sum(-1), 1.0, atol=1e-5)
    labeled = kind != LabelKind.NONE
    np.testing.assert_allclose(weights[labeled].sum(-1), 1.0, atol=1e-5)
    assert np.all(weights[~labeled] == 0) and np.all(atoms[~labeled] == -1)
    for k, n_atoms in ((LabelKind.SINGLE, 1), (LabelKind.DUAL, 2)):
        rows = np.flatnonzero(kind == k)
        assert np.all(atoms[rows, :n_atoms] >= 0) and np.all(atoms[rows, n_atoms:] == -1)
        for i in rows:
            assert set(np.flatnonzero(weights[i] > 0)) <= set(atoms[i, :n_atoms].tolist())
    hold = kind == LabelKind.HOLD
    assert np.all(atoms[hold] == [HOLD, -1]) and np.all(weights[hold, HOLD] == 1)
    assert np.all((weights[kind == LabelKind.DROP] > 0).sum(-1) <= cfg.drop_top_k)


def test_poses_match_numpy_reference_on_random_trajectories():
    rng = np.random.default_rng(8)
    n = 40
    tw = rng.normal(0, 1, size=(n, 5, 6)) * np.array([TS] * 3 + [RS] * 3)
    tw[: n // 2] = tw[: n // 2, :1] * rng.uniform(0.5, 3, size=(n // 2, 1, 1))  # constant twists: single/dual
    tw[:5] = 0.0
    poses = [trajectory(tw[i], seed=i) for i in range(n)]
    pos = np.stack([p for p, _ in poses]).reshape(4, 10, 51, 3)
    rot = np.stack([r for _, r in poses]).reshape(4, 10, 51, 3, 3)
    out = jax.tree.map(np.asarray, _label_jit(pos, rot, CFG))
    assert out.kind.shape == (4, 10) and out.weights.shape == (4, 10, 13) and out.displacement.shape == (4, 10, 6)
    kinds = set()
    for i in range(n):
        ref = ref_label(poses[i][0], poses[i][1], CFG)
        j = np.unravel_index(i, (4, 10))
        np.testing.assert_allclose(out.displacement[j], ref["displacement"], atol=2e-5)
        if min(ref["margin_p"], ref["margin_s"]) < 1e-3:
            continue
        kinds.add(ref["kind"])
        assert out.kind[j] == ref["kind"]
        np.testing.assert_allclose(out.weights[j], ref["weights"], atol=1e-4)
    assert {LabelKind.SINGLE, LabelKind.HOLD} <= kinds


def test_opposite_table_used_by_gate_is_the_atoms_one():
    # the gate's notion of opposite comes from amc_jax.atoms: a pair the table calls opposite never forms a dual,
    # while the same scores on a compatible pair do
    s = np.zeros((2, 12, 5, 12), np.float32)
    for a in range(12):
        b, c = int(OPPOSITE[a]), (a + 2) % 12
        s[0, a, :, a], s[0, a, :, b] = 1.0, 0.999
        s[1, a, :, a], s[1, a, :, c] = 1.0, 0.999
    kind = np.asarray(jax.jit(gate, static_argnums=1)(s, CFG)[0])
    assert np.all(kind[0] != LabelKind.DUAL) and np.all(kind[1] == LabelKind.DUAL)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"\(\.\.\., 51, 3\)"):
        label_poses(np.zeros((50, 3)), np.zeros((50, 3, 3)), CFG)
    with pytest.raises(ValueError, match="multiple of n_blocks"):
        LabelConfig(horizon=48, n_blocks=5)
    with pytest.raises(ValueError, match=r"\(\.\.\., 5, 12\)"):
        gate(np.zeros((4, 12)), CFG)

"""Steering / latent / force metrics on hand-built cases with known answers (a hair either side of 10 mm / 2 deg,
dual cases where one component fails, reversal pairing, rotation sign conventions, scipy rotation references)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from amc_jax.atoms import ATOM_INDEX as I
from amc_jax.eval import metrics as m
from amc_jax.typing import unchecked

HAIR_T = 1e-6  # 1 um
HAIR_R = np.deg2rad(1e-4)
THR_T, THR_R = 0.010, np.deg2rad(2.0)


def _disp(dp=(0, 0, 0), rv=(0, 0, 0)):
    return np.array([*dp, *rv], np.float64)


def _single(name):
    return np.array([I[name], -1])


def _dual(a, b):
    return np.array([I[a], I[b]])


@pytest.mark.parametrize("name,axis,sign", [("+x", 0, 1), ("-x", 0, -1), ("+y", 1, 1), ("-y", 1, -1),
                                            ("+z", 2, 1), ("-z", 2, -1)])  # fmt: skip
def test_absolute_translation_hair(name, axis, sign):
    for mag, want in ((THR_T + HAIR_T, True), (THR_T - HAIR_T, False), (THR_T, False)):
        dp = np.zeros(3)
        dp[axis] = sign * mag
        assert bool(m.absolute_success(_disp(dp), _single(name))) is want, (name, mag)
        # the opposite direction never passes
        assert not m.absolute_success(_disp(-dp), _single(name))


@pytest.mark.parametrize("name,axis,sign", [("+rx", 0, 1), ("-rx", 0, -1), ("+ry", 1, 1), ("-ry", 1, -1),
                                            ("+rz", 2, 1), ("-rz", 2, -1)])  # fmt: skip
def test_absolute_rotation_sign_convention(name, axis, sign):
    """Endpoint rotation built as R_H = R_axis(sign * angle) R_0 from an arbitrary start: spatial log of R_H R_0^T."""
    r0 = Rotation.from_euler("xyz", [0.3, -0.7, 1.1])
    for ang, want in ((THR_R + HAIR_R, True), (THR_R - HAIR_R, False)):
        e = np.zeros(3)
        e[axis] = sign * ang
        rh = Rotation.from_rotvec(e) * r0
        rv = (rh * r0.inv()).as_rotvec()
        assert bool(m.absolute_success(_disp(rv=rv), _single(name))) is want
        # a body-frame rotation of the same angle is a different spatial axis: does not count as this atom
        rh_body = r0 * Rotation.from_rotvec(e)
        rv_body = (rh_body * r0.inv()).as_rotvec()
        comp = m.signed_components(_disp(rv=rv_body), _single(name))[0]
        assert comp < THR_R


def test_translation_does_not_count_for_rotation_and_back():
    assert not m.absolute_success(_disp(dp=(0.05, 0, 0)), _single("+rx"))
    assert not m.absolute_success(_disp(rv=(0.5, 0, 0)), _single("+x"))


def test_dual_needs_both():
    atoms = _dual("+x", "+rz")
    assert m.absolute_success(_disp((THR_T + HAIR_T, 0, 0), (0, 0, THR_R + HAIR_R)), atoms)
    assert not m.absolute_success(_disp((THR_T + HAIR_T, 0, 0), (0, 0, THR_R - HAIR_R)), atoms)
    assert not m.absolute_success(_disp((THR_T - HAIR_T, 0, 0), (0, 0, THR_R + HAIR_R)), atoms)
    atoms = _dual("-y", "+z")
    assert m.absolute_success(_disp((0, -0.02, 0.02)), atoms)
    assert not m.absolute_success(_disp((0, -0.02, -0.02)), atoms)


def test_batched_shapes():
    disp = np.stack([_disp((0.02, 0, 0)), _disp((0.0, 0, 0)), _disp((0, 0, 0.03))])
    atoms = np.stack([_single("+x"), _single("+x"), _dual("+z", "+x")])
    np.testing.assert_array_equal(m.absolute_success(disp, atoms), [True, False, False])


def test_bad_atoms():
    with pytest.raises(ValueError, match="hold"):
        m.absolute_success(_disp(), np.array([I["hold"], -1]))
    with pytest.raises(ValueError, match="non-opposite"):
        m.absolute_success(_disp(), _dual("+x", "-x"))
    with pytest.raises(ValueError, match="non-opposite"):
        m.absolute_success(_disp(), _dual("+x", "+x"))
    with unchecked(), pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):  # the annotation would answer first
        m.absolute_success(_disp(), np.array([0]))
    with unchecked(), pytest.raises(ValueError, match="6"):
        m.absolute_success(np.zeros(5), _single("+x"))


def test_vs_empty_translation_hair():
    empty = _disp((0.030, -0.01, 0.0))
    atoms = _single("+x")
    assert m.vs_empty_success(_disp((0.040 + HAIR_T, 0, 0)), empty, atoms)
    assert not m.vs_empty_success(_disp((0.040 - HAIR_T, 0, 0)), empty, atoms)
    # absolute passes but relative to Empty it does not (the prior alone moves +x)
    assert m.absolute_success(_disp((0.035, 0, 0)), atoms)
    assert not m.vs_empty_success(_disp((0.035, 0, 0)), empty, atoms)


def test_vs_empty_rotation_composes_exactly():
    """Relative rotation log(R_p R_e^T) against scipy on full poses from a common start."""
    rng = np.random.default_rng(0)
    r0 = Rotation.from_rotvec(rng.normal(size=3))
    re = Rotation.from_rotvec([0.2, -0.3, 0.4]) * r0  # the Empty endpoint: a large unrelated rotation
    for ang, want in ((THR_R + 1e-4, True), (THR_R - 1e-4, False)):
        rp = Rotation.from_rotvec([0, ang, 0]) * re  # prompted = Empty rotated further about +y (spatial)
        d_p = _disp(rv=(rp * r0.inv()).as_rotvec())
        d_e = _disp(rv=(re * r0.inv()).as_rotvec())
        assert bool(m.vs_empty_success(d_p, d_e, _single("+ry"))) is want
        # a naive rotvec difference would be wrong here: check relative_disp against scipy
        np.testing.assert_allclose(m.relative_disp(d_p, d_e)[3:], (rp * re.inv()).as_rotvec(), atol=1e-12)


def test_pair_separation():
    a, b = _single("+z"), _single("-z")
    # ordered correctly, neither clears the threshold alone
    assert m.pair_separation(_disp((0, 0, 0.006)), _disp((0, 0, -0.0041)), a, b)
    assert not m.pair_separation(_disp((0, 0, 0.006)), _disp((0, 0, -0.0039)), a, b)
    # ordered wrongly
    assert not m.pair_separation(_disp((0, 0, -0.02)), _disp((0, 0, 0.02)), a, b)
    # symmetric use: b vs a with b's atoms
    assert m.pair_separation(_disp((0, 0, -0.02)), _disp((0, 0, 0.02)), b, a)
    # dual: both components must separate; slot order of the reversal free
    a2, b2 = _dual("+x", "-rz"), _dual("+rz", "-x")
    good_a, good_b = _disp((0.01, 0, 0), (0, 0, -0.02)), _disp((-0.001, 0, 0), (0, 0, 0.02))
    assert m.pair_separation(good_a, good_b, a2, b2)
    half_b = _disp((-0.001, 0, 0), (0, 0, -0.02 + THR_R - 1e-4))
    assert not m.pair_separation(good_a, half_b, a2, b2)


def test_pair_separation_needs_reversal():
    with pytest.raises(ValueError, match="reversal"):
        m.pair_separation(_disp(), _disp(), _single("+z"), _single("+x"))
    with pytest.raises(ValueError, match="reversal"):
        m.pair_separation(_disp(), _disp(), _dual("+x", "+z"), _dual("-x", "+z"))
    np.testing.assert_array_equal(m.reversed_mode(_dual("+x", "-rz")), _dual("-x", "+rz"))
    np.testing.assert_array_equal(m.reversed_mode(_single("+ry")), _single("-ry"))


def test_thresholds_configurable():
    assert m.absolute_success(_disp((0.006, 0, 0)), _single("+x"), trans_threshold=0.005)
    assert not m.absolute_success(_disp(rv=(0.03, 0, 0)), _single("+rx"), rot_threshold=0.05)


# --------------------------------------------------------------------------------------------------- latent
def test_latent_accuracies_and_angles():
    rng = np.random.default_rng(1)
    code = np.linalg.qr(rng.normal(size=(16, 13)))[0].T  # 13 orthonormal codes in 16-D
    target = rng.integers(0, 13, size=40)
    d = code[target] + 0.05 * rng.normal(size=(40, 16))
    assert m.nearest_code_accuracy(d, code, target) == 1.0
    wrong = (target + 1) % 13
    assert m.nearest_code_accuracy(d, code, wrong) == 0.0
    # dual: the normalized 0.6/0.4 mix of two codes has exactly those two as nearest
    pairs = np.stack([target, (target + 3) % 13], 1)
    mix = 0.6 * code[pairs[:, 0]] + 0.4 * code[pairs[:, 1]]
    assert m.top2_accuracy(mix, code, pairs) == 1.0
    assert m.top2_accuracy(mix, code, pairs[:, ::-1]) == 1.0
    half = pairs.copy()
    half[:20, 1] = (half[:20, 1] + 1) % 13
    assert m.top2_accuracy(mix, code, half) == pytest.approx(0.5)
    # angle between a code and a vector rotated 30 degrees off it inside a code plane
    v = np.cos(np.deg2rad(30)) * code[0] + np.sin(np.deg2rad(30)) * code[1]
    np.testing.assert_allclose(m.angles_deg(v[None] * 3.0, code[:1]), [30.0], atol=1e-9)
    # orthonormal codes are 90 degrees apart; a regular simplex has arccos(-1/(M-1))
    assert m.codebook_separation_deg(code) == pytest.approx(90.0)
    simplex = np.eye(4) - 0.25
    assert m.codebook_separation_deg(simplex) == pytest.approx(np.degrees(np.arccos(-1 / 3)))
    with unchecked(), pytest.raises(ValueError, match="share Z"):
        m.nearest_code_accuracy(d[:, :5], code, target)


def test_suffix_weighted_rmse_vs_brute_force():
    rng = np.random.default_rng(2)
    offsets = np.array([0, 10, 20, 30, 40, 40])
    err = rng.normal(size=(6, 50, 14))
    got = m.suffix_weighted_rmse(err, offsets)
    # brute force: pool every squared entry of every suffix step, each example weighted by 50 - i (= pooling steps)
    num = den = 0.0
    for e, o in zip(err, offsets):
        w = 50 - o
        num += w * np.mean(e[o:] ** 2)
        den += w
    assert got == pytest.approx(np.sqrt(num / den))
    pooled = np.concatenate([e[o:].ravel() for e, o in zip(err, offsets)])
    assert got == pytest.approx(np.sqrt(np.mean(pooled**2)))
    # the executed prefix never counts
    err2 = err.copy()
    err2[1, :10] = 1e6
    assert m.suffix_weighted_rmse(err2, offsets) == pytest.approx(got)
    with pytest.raises(ValueError, match="offsets"):
        m.suffix_weighted_rmse(err, np.array([0, 10, 20, 30, 40, 50]))

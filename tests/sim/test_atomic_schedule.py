"""The balanced atomic schedule (amc_jax.sim.tasks.atomic_schedule), checked by brute-force counting: the dual rounds
partition the compatible pairs into perfect matchings, each arm's cells come in equal counts over a full cycle, and
the quickstart's 24 episodes already command every atom of both arms as a single and inside a dual."""

from __future__ import annotations

import collections
import itertools

import pytest

from amc_jax import atoms
from amc_jax.sim.tasks import atomic_schedule as sch

MOTION = set(range(atoms.HOLD))
COMPATIBLE = {(a, b) for a, b in itertools.combinations(range(atoms.NUM_ATOMS), 2) if atoms.compatible(a, b)}


def test_dual_rounds_are_perfect_matchings_partitioning_the_compatible_pairs():
    assert len(COMPATIBLE) == 60  # 66 pairs of 12 motion atoms minus the 6 opposite pairs (SPEC section 2)
    rounds = sch.DUAL_ROUNDS
    assert len(rounds) == 10
    seen = []
    for rnd in rounds:
        assert sorted(k for pair in rnd for k in pair) == sorted(MOTION)  # every atom exactly once per round
        seen += [tuple(p) for p in rnd]
    assert len(seen) == len(set(seen)) == 60 and set(seen) == COMPATIBLE
    for arm in atoms.ARMS:
        assert sorted(sch.DUALS[arm]) == sorted(COMPATIBLE)
        assert sorted(sch.SINGLES[arm]) == sorted(MOTION)


def test_full_cycle_is_balanced_per_arm():
    n = 360  # a full cycle: singles take n / 2 episodes (a multiple of 12), duals n / 3 (a multiple of 60)
    for arm in atoms.ARMS:
        cells = collections.Counter(tuple(sch.arm_cell(i, arm)) for i in range(n))
        singles = {c: v for c, v in cells.items() if len(c) == 1}
        duals = {c: v for c, v in cells.items() if len(c) == 2}
        assert set(singles) == {(k,) for k in MOTION} and set(singles.values()) == {n // 2 // 12}
        assert set(duals) == COMPATIBLE and set(duals.values()) == {n // 3 // 60}
        assert cells[()] == n // 6  # holds while the other arm moves

    # the two arms never hold together, and every (right, left) kind combination occurs equally often
    def kind(c):
        return "H" if not c else "S" if len(c) == 1 else "D"

    kinds = collections.Counter((kind(sch.arm_cell(i, "right")), kind(sch.arm_cell(i, "left"))) for i in range(n))
    assert set(kinds) == {("S", "S"), ("S", "D"), ("D", "S"), ("D", "D"), ("S", "H"), ("H", "S")}
    assert set(kinds.values()) == {n // 6}
    scenes = collections.Counter(sch.episode_scene(i) for i in range(n))
    assert scenes[None] == n // 2 and all(scenes[f] == n // 6 for f in ("fruit", "plug", "vase"))


def test_quickstart_episodes_command_every_atom_of_both_arms():
    """24 atomic episodes (the quickstart's train split): each arm runs all 12 atoms as singles and in duals."""
    for arm in atoms.ARMS:
        cells = [sch.arm_cell(i, arm) for i in range(24)]
        assert {c[0] for c in cells if len(c) == 1} == MOTION
        assert {k for c in cells if len(c) == 2 for k in c} == MOTION
        assert any(not c for c in cells)


def test_mixed_pairs_option_and_errors():
    for i in range(60):
        for arm in atoms.ARMS:
            cell = sch.arm_cell(i, arm, mixed_pairs=False)
            if len(cell) == 2:
                assert not sch.is_mixed(cell) and atoms.compatible(*cell)
    assert any(sch.is_mixed(sch.arm_cell(i, "right")) for i in range(24))
    with pytest.raises(ValueError, match="episode index"):
        sch.arm_cell(-1, "right")
    with pytest.raises(ValueError, match="unknown arm"):
        sch.arm_cell(0, "middle")

"""experiments/grounding/phase_probe.py: the brute-force reader of a task episode's phase (issue 27).

Its k-nearest-neighbour vote is checked against a plain per-row version built on scipy's distances, and its text
template against the simulation's own subtask wording.
"""

from __future__ import annotations

import importlib.util
from collections import Counter
from pathlib import Path

import numpy as np
from scipy.spatial.distance import cdist

from amc_jax.sim import vocab

_PATH = Path(__file__).resolve().parents[2] / "experiments" / "grounding" / "phase_probe.py"
_spec = importlib.util.spec_from_file_location("phase_probe", _PATH)
phase_probe = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(phase_probe)


def _knn_reference(train_x, train_codes, query_x, k):
    out = []
    for d in cdist(query_x, train_x):
        order = np.argsort(d, kind="stable")[:k]
        votes = Counter(int(train_codes[j]) for j in order)
        top = max(votes.values())
        best = sorted(c for c, n in votes.items() if n == top)
        nearest = int(train_codes[order[0]])
        out.append(nearest if nearest in best else best[0])
    return np.array(out)


def test_knn_vote_matches_a_per_row_reference():
    rng = np.random.default_rng(0)
    for k in (1, 3, 5, 8):
        train_x = rng.normal(size=(300, 6))
        codes = rng.integers(0, 4, size=300)
        query = rng.normal(size=(700, 6))  # more than one slice of 512
        np.testing.assert_array_equal(phase_probe.knn_codes(train_x, codes, query, k),
                                      _knn_reference(train_x, codes, query, k))  # fmt: skip


def test_knn_reads_a_separable_code_exactly():
    # two well-apart clusters: every query is given its cluster's code, whatever k up to a cluster's size
    rng = np.random.default_rng(1)
    train_x = np.concatenate([rng.normal(0, 0.1, (20, 3)), rng.normal(5, 0.1, (20, 3))])
    codes = np.array([3] * 20 + [12] * 20)
    query = np.concatenate([rng.normal(0, 0.1, (10, 3)), rng.normal(5, 0.1, (10, 3))])
    for k in (1, 5, 19):
        assert phase_probe.knn_codes(train_x, codes, query, k).tolist() == [3] * 10 + [12] * 10


def test_template_blanks_objects_and_colours_only():
    for fruit in vocab.FRUITS:
        for color in vocab.BOX_COLORS:
            assert phase_probe.template(vocab.fruit_place(fruit, color)) == "place the <fruit> in the <colour> box"
        for arm in ("right", "left"):
            assert phase_probe.template(vocab.fruit_pick(fruit, arm)) == f"pick up the <fruit> with the {arm} arm"
    assert phase_probe.template("rotate the vase") == "rotate the vase"

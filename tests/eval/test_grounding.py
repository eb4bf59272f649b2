"""Grounding diagnostics (`amc_jax.eval.grounding`): by-hand accuracy and angles, hold rows apart, the oracle codes,
the two views' data configs, and the curve plot."""

from __future__ import annotations

import math

import numpy as np
import pytest

from amc_jax.atoms import HOLD
from amc_jax.eval import grounding as G
from amc_jax.eval.stats import wilson_interval

M, Z = 13, 6


def _case(seed=0, n=40):
    rs = np.random.default_rng(seed)
    cb = rs.standard_normal((2, M, Z))
    kind = rs.choice([0, 1, 2, 3, 4], size=(n, 2))
    atom = rs.integers(0, 12, size=(n, 2))
    w = np.zeros((n, 2, M))
    np.put_along_axis(w, atom[..., None], 1.0, axis=-1)
    # directions: the target code plus noise of varying size, so some rows are right and some wrong
    unit = cb / np.linalg.norm(cb, axis=-1, keepdims=True)
    tgt = np.where(kind == 4, HOLD, atom)
    d = np.stack([unit[a][tgt[:, a]] for a in range(2)], 1) + rs.normal(0, 1.0, (n, 2, Z)) * rs.random((n, 2, 1))
    return d, kind, w, cb, tgt


def test_report_by_hand():
    d, kind, w, cb, tgt = _case()
    rep = G.grounding_report(d, kind, w, cb)
    for a, arm in enumerate(("right", "left")):
        for name, k in (("single", 1), ("hold", 4)):
            hits, angles = [], []
            for i in range(len(d)):
                if kind[i, a] != k:
                    continue
                cos = [np.dot(d[i, a], cb[a, m]) / np.linalg.norm(d[i, a]) / np.linalg.norm(cb[a, m]) for m in range(M)]
                hits.append(int(np.argmax(cos)) == tgt[i, a])
                angles.append(math.degrees(math.acos(np.clip(cos[tgt[i, a]], -1, 1))))
            r = rep[arm]
            assert r[f"n_{name}"] == len(hits) > 0
            assert r[f"{name}_acc"] == pytest.approx(np.mean(hits))
            assert r[f"{name}_angle_deg"] == pytest.approx(np.mean(angles), rel=1e-9)
            assert r[f"{name}_acc_ci"] == pytest.approx(wilson_interval(int(sum(hits)), len(hits)))
    assert "nearest-code accuracy (held-out)" in G.summary_line(rep, "zt")


def test_empty_subset_is_nan():
    d, kind, w, cb, _ = _case()
    kind = np.where(kind == 4, 0, kind)
    rep = G.grounding_report(d, kind, w, cb)
    assert rep["right"]["n_hold"] == 0 and math.isnan(rep["right"]["hold_acc"])


def test_oracle_directions_are_the_label_codes():
    d, kind, w, cb, tgt = _case(1)
    o = G.oracle_directions(w, kind, cb, d)
    unit = cb / np.linalg.norm(cb, axis=-1, keepdims=True)
    for i in range(len(d)):
        for a in range(2):
            want = unit[a, tgt[i, a]] if kind[i, a] in (1, 4) else d[i, a]
            np.testing.assert_allclose(o[i, a], want)
    # fed back as directions, the oracle is always right
    rep = G.grounding_report(o, kind, w, cb)
    assert rep["right"]["single_acc"] == rep["left"]["hold_acc"] == 1.0


def test_view_configs():
    from amc_jax.data.loader import DataConfig

    base = DataConfig(dataset="x", augment=True)
    zt, zm = G.view_data_config(base, "zt"), G.view_data_config(base, "zm")
    assert (zt.prompt_source, zt.vision, zt.augment, zt.row_label_kinds) == ("label", False, False, (1, 4))
    assert (zm.prompt_source, zm.vision, zm.augment, zm.row_label_kinds) == ("subtask", True, False, (1, 4))
    with pytest.raises(ValueError, match="grounding view"):
        G.view_data_config(base, "b2")


def test_plot_curves(tmp_path):
    d, kind, w, cb, _ = _case()
    rep = G.grounding_report(d, kind, w, cb)
    curves = {"zt": [{"step": 0, "report": rep}, {"step": 60, "report": rep}], "zm": [{"step": 60, "report": rep}]}
    png = G.plot_curves(curves, tmp_path / "g.png")
    assert png.stat().st_size > 1000


def test_per_atom_against_a_loop():
    from amc_jax.atoms import ATOM_NAMES

    d, kind, w, cb, tgt = _case(seed=3, n=120)
    groups = np.arange(len(d)) // 10
    table = G.per_atom(d, kind, w, cb, groups)
    for a, arm in enumerate(("right", "left")):
        seen = {}
        for i in range(len(d)):
            if kind[i, a] != 1:
                continue
            cos = [np.dot(d[i, a], cb[a, m]) / np.linalg.norm(d[i, a]) / np.linalg.norm(cb[a, m]) for m in range(M)]
            seen.setdefault(int(tgt[i, a]), []).append((int(np.argmax(cos)), int(groups[i])))
        assert set(table[arm]) == {ATOM_NAMES[t] for t in seen}
        for t, rows in seen.items():
            r = table[arm][ATOM_NAMES[t]]
            preds = [p for p, _ in rows]
            assert r["n"] == len(rows) and r["acc"] == pytest.approx(np.mean([p == t for p in preds]))
            assert r["groups"] == len({g for _, g in rows})
            assert sum(c for _, c in r["predicted"]) == len(rows)
            top = max(set(preds), key=preds.count)
            assert r["predicted"][0][1] == preds.count(top)
    lines = G.per_atom_lines(table)
    assert len(lines) == 2 and lines[0].startswith("right: ") and "ep; read as" in lines[0]


def test_by_family_against_a_loop():
    """Accuracy per arm and episode family, with the Wilson interval in rows and, as an effective sample size, in
    episodes (rows of one episode are not independent)."""
    d, kind, w, cb, tgt = _case(seed=5, n=160)
    episodes = np.arange(len(d)) // 8
    families = np.where(episodes % 3 == 0, "atomic", "fruit")
    table = G.by_family(d, kind, w, cb, episodes, families)
    for a, arm in enumerate(("right", "left")):
        for fam in ("atomic", "fruit"):
            rows = [i for i in range(len(d)) if kind[i, a] == 1 and families[i] == fam]
            right = sum(
                int(np.argmax([np.dot(d[i, a], cb[a, m]) / np.linalg.norm(d[i, a]) / np.linalg.norm(cb[a, m])
                               for m in range(M)])) == tgt[i, a]
                for i in rows
            )  # fmt: skip
            n_ep = len({int(episodes[i]) for i in rows})
            r = table[arm][fam]
            assert (r["n"], r["episodes"]) == (len(rows), n_ep) and r["acc"] == pytest.approx(right / len(rows))
            assert r["ci_rows"] == pytest.approx(wilson_interval(right, len(rows)))
            assert r["ci_episodes"] == pytest.approx(wilson_interval(round(right / len(rows) * n_ep), n_ep))
            assert r["ci_episodes"][1] - r["ci_episodes"][0] > r["ci_rows"][1] - r["ci_rows"][0]  # fewer samples
    lines = G.family_lines(table)
    assert len(lines) == 2 and "rows [" in lines[0] and "episodes [" in lines[0]

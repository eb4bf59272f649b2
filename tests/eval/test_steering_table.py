"""Steering tables from hand-built intervention records: pairs counted once, slices, the Empty-endpoint reference,
Wilson intervals and the paired McNemar test between two policies on the same interventions (checked by counting
the discordant units by hand and against scipy)."""

import numpy as np
import pytest
from scipy import stats as sps

from amc_jax.atoms import ATOM_INDEX as I
from amc_jax.eval import steering_table as ST


def _rec(frame, arm, atoms, absolute, vs_empty, empty, pair=None, slice_="task"):
    r = {
        "frame": frame,
        "arm": arm,
        "atoms": list(atoms),
        "dual": atoms[1] >= 0,
        "absolute": absolute,
        "vs_empty": vs_empty,
        "absolute_empty": empty,
        "reversal_supported": pair is not None,
        "slice": slice_,
    }
    if pair is not None:
        r["pair_separation"] = pair
    return r


def _policy(rng, n_states=12, p=0.6):
    recs = []
    for f in range(n_states):
        sl = "atomic" if f % 3 == 0 else "task"
        ok = bool(rng.random() < p)
        # a reversal pair (+z / -z): both ends carry the same outcome, as the metric guarantees
        recs.append(_rec(f, "right", (I["+z"], -1), bool(rng.random() < p), bool(rng.random() < p),
                         bool(rng.random() < 0.5), ok, sl))  # fmt: skip
        recs.append(_rec(f, "right", (I["-z"], -1), bool(rng.random() < p), bool(rng.random() < p),
                         bool(rng.random() < 0.5), ok, sl))  # fmt: skip
        recs.append(_rec(f, "left", (I["+x"], -1), bool(rng.random() < p), False, bool(rng.random() < 0.5), None, sl))
        recs.append(_rec(f, "left", tuple(sorted((I["+x"], I["+z"]))), bool(rng.random() < p), True, False, None, sl))
    return recs


def test_rows_count_pairs_once_and_give_wilson_intervals():
    recs = _policy(np.random.default_rng(0))
    rows = {r["type"]: r for r in ST.type_rows(recs)}
    s = rows["Single"]
    single = [r for r in recs if not r["dual"]]
    assert s["n"] == 36 and s["n_pair_ends"] == 24 and s["n_pair"] == 12
    k = sum(r["absolute"] for r in single)
    assert s["absolute"] == pytest.approx(100 * k / 36)
    ref = sps.binomtest(k, 36).proportion_ci(method="wilson")
    assert s["absolute_ci"] == [pytest.approx(100 * ref.low), pytest.approx(100 * ref.high)]
    pairs = [r for r in single if r["atoms"][0] == I["+z"]]  # +z < -z in the atom order: the canonical end
    assert s["pair_sep"] == pytest.approx(100 * np.mean([r["pair_separation"] for r in pairs]))
    # the prompt-ignoring reference and its paired test against the prompted Absolute
    ke = sum(r["absolute_empty"] for r in single)
    assert s["empty_absolute"] == pytest.approx(100 * ke / 36)
    b10 = sum(r["absolute"] and not r["absolute_empty"] for r in single)
    b01 = sum(r["absolute_empty"] and not r["absolute"] for r in single)
    assert s["absolute_vs_empty_endpoint_p"] == pytest.approx(sps.binomtest(b10, b10 + b01).pvalue)
    d = rows["Dual"]
    assert d["n"] == 12 and d["n_pair"] == 0 and d["pair_sep"] is None and d["vs_empty"] == 100.0
    assert "| Dual | 12 |" in ST.markdown_rows(ST.type_rows(recs)) and "| - |" in ST.markdown_rows(ST.type_rows(recs))


def test_slices_partition_the_states():
    recs = _policy(np.random.default_rng(1))
    sl = ST.slice_rows(recs)
    for t in range(2):
        assert sl["atomic"][t]["n"] + sl["task"][t]["n"] == sl["all"][t]["n"]
        assert sl["atomic"][t]["n_pair"] + sl["task"][t]["n_pair"] == sl["all"][t]["n_pair"]
    assert sl["atomic"][0]["n"] == 4 * 3 and sl["all"] == ST.type_rows(recs)
    with pytest.raises(ValueError, match="slice"):
        ST._in_slice(recs, "ood")


def test_compare_is_mcnemar_on_matched_units():
    rng = np.random.default_rng(2)
    a, b = _policy(rng, p=0.8), _policy(rng, p=0.3)
    b = list(reversed(b))[:-4]  # another order, and one state (4 interventions, 1 pair) missing: pairing by key
    res = ST.compare(a, b)["all"]["Single"]
    ia = {ST.unit_key(r): r for r in a if not r["dual"]}
    ib = {ST.unit_key(r): r for r in b if not r["dual"]}
    keys = set(ia) & set(ib)
    assert res["absolute"]["n"] == len(keys) == 33
    b10 = sum(ia[k]["absolute"] and not ib[k]["absolute"] for k in keys)
    b01 = sum(ib[k]["absolute"] and not ia[k]["absolute"] for k in keys)
    assert (res["absolute"]["b10"], res["absolute"]["b01"]) == (b10, b01)
    assert res["absolute"]["p"] == pytest.approx(sps.binomtest(b10, b10 + b01).pvalue if b10 + b01 else 1.0)
    assert res["pair_sep"]["n"] == 11
    # a policy against itself: no discordant unit, p = 1
    same = ST.compare(a, a)["task"]["Dual"]["absolute"]
    assert same["b10"] == same["b01"] == 0 and same["p"] == 1.0
    with pytest.raises(ValueError, match="twice"):
        ST.compare(a + a[:1], a)

"""The latent analysis by episode family and by atom (amc_jax.eval.latent_breakdown) against a brute-force count of
the same records, with scipy's Wilson intervals in rows and in episodes; and the summary / markdown carry it."""

import numpy as np
import pytest
from scipy import stats as sps

from amc_jax.atoms import ARMS
from amc_jax.atoms import ATOM_NAMES
from amc_jax.eval import latent as lt
from amc_jax.eval import latent_breakdown as bd
from amc_jax.eval import metrics as M


def _wilson(k, n):
    ci = sps.binomtest(int(k), int(n)).proportion_ci(method="wilson")
    return [pytest.approx(ci.low), pytest.approx(ci.high)]


def _records(seed=0):
    """Direction records of 6 episodes (2 atomic, 2 fruit, 1 plug, 1 vase), through latent.direction_records."""
    rng = np.random.default_rng(seed)
    cb = rng.normal(size=(2, 13, 8))
    cb /= np.linalg.norm(cb, axis=-1, keepdims=True)
    n = 120
    ep = rng.integers(0, 6, size=n)
    fam_of = {0: "atomic", 1: "atomic", 2: "fruit", 3: "fruit", 4: "plug", 5: "vase"}
    kind = rng.choice([1, 2, 4], size=(n, 2), p=[0.6, 0.2, 0.2])
    w = np.zeros((n, 2, 13))
    for i in range(n):
        for a in range(2):
            picks = rng.choice(12, size=2, replace=False)
            w[i, a, picks] = [0.7, 0.3] if kind[i, a] == 2 else [1.0, 0.0]
    d = rng.normal(size=(n, 2, 8))
    near = ep < 3  # atomic episodes and one fruit episode read their atom
    for a in range(2):
        d[near, a] = cb[a, np.argmax(w[near, a], -1)] + 0.05 * rng.normal(size=(int(near.sum()), 8))
    frames = np.arange(1000, 1000 + n)
    data = {"d": d, "label_kind": kind, "label_weights": w, "frame_index": frames}
    meta = {int(f): {"episode": int(e), "family": fam_of[int(e)]} for f, e in zip(frames, ep)}
    return lt.direction_records(data, cb, frame_meta=meta), cb


def test_by_family_matches_a_brute_force_count():
    recs, _ = _records()
    got = bd.by_family(recs, "single")
    for arm in ("right", "left"):
        single = [r for r in recs if r["arm"] == arm and r["kind"] == "single"]
        fams = {r["family"] for r in single}
        assert list(got[arm])[0] == "atomic" and set(got[arm]) == fams | {bd.TASK}
        for fam in [*fams, bd.TASK]:
            rs = [r for r in single if (r["family"] != "atomic" if fam == bd.TASK else r["family"] == fam)]
            k, n = sum(r["hit"] for r in rs), len(rs)
            eps = len({r["episode"] for r in rs})
            c = got[arm][fam]
            assert (c["n"], c["episodes"]) == (n, eps)
            assert c["acc"] == pytest.approx(k / n)
            assert c["angle_deg"] == pytest.approx(np.mean([r["angle_deg"] for r in rs]))
            assert c["ci_rows"] == _wilson(k, n)
            assert c["ci_episodes"] == _wilson(round(k / n * eps), eps)
        assert got[arm]["atomic"]["acc"] > got[arm]["plug"]["acc"]  # the constructed difference shows
    dual = bd.by_family(recs, "dual")
    assert sum(c["n"] for f, c in dual["right"].items() if f != bd.TASK) == sum(
        1 for r in recs if r["arm"] == "right" and r["kind"] == "dual"
    )
    assert bd.by_family([{k: v for k, v in r.items() if k not in ("family", "episode")} for r in recs]) == {}


def test_per_atom_matches_a_brute_force_count():
    recs, cb = _records(1)
    got = bd.per_atom(recs)
    for arm in ("right", "left"):
        single = [r for r in recs if r["arm"] == arm and r["kind"] == "single"]
        assert sum(c["n"] for c in got[arm].values()) == len(single)
        for name, c in got[arm].items():
            t = ATOM_NAMES.index(name)
            rs = [r for r in single if r["atoms"][0] == t]
            # read-as recomputed from the cosines' argmax, counted by hand
            reads = {}
            for r in rs:
                p = ATOM_NAMES[int(np.argmax(r["cos"]))]
                reads[p] = reads.get(p, 0) + 1
            assert dict(c["read_as"]) == reads and c["read_as"][0][1] == max(reads.values())
            assert c["acc"] == pytest.approx(reads.get(name, 0) / len(rs))
            assert c["episodes"] == len({r["episode"] for r in rs})


def test_summary_and_markdown_carry_the_breakdown():
    recs, cb = _records(2)
    head = {"codebook_separation_deg": {arm: M.codebook_separation_deg(cb[a]) for a, arm in enumerate(ARMS)}}
    s = lt.summarize(head, recs)
    assert s["by_family"] == bd.by_family(recs, "single") and s["per_atom"] == bd.per_atom(recs)
    md = lt.markdown(s, {"split": "heldout", "episodes": 6, "per_kind": 900, "per_domain": 32})
    assert "#### By episode family, single" in md and "#### By atom, single" in md and f"| right | {bd.TASK} |" in md
    c = s["by_family"]["left"]["atomic"]
    assert f"| left | atomic | {c['n']} | {c['episodes']} | {100 * c['acc']:.1f} |" in md


def test_direction_hits_pairs_rows_by_arm_and_frame():
    """The (arm, frame) -> hit map the grounding experiments pair runs with: one entry per record of the kind, each
    single hit recomputed by brute force (the code nearest to d, cb @ d, is the labelled atom)."""
    recs, cb = _records()
    hits = bd.direction_hits(recs)
    singles = [r for r in recs if r.get("record") == "direction" and r["kind"] == "single"]
    assert len(hits) == len(singles) > 0 and {a for a, _ in hits} == set(ARMS)
    n_hit = 0
    for r in singles:
        nearest = int(np.argmax(r["cos"]))
        assert hits[(r["arm"], int(r["frame"]))] == (nearest == r["atoms"][0])
        n_hit += nearest == r["atoms"][0]
    assert 0 < n_hit < len(singles)  # both outcomes occur, so a constant map would fail
    duals = bd.direction_hits(recs, kind="dual")
    assert len(duals) == sum(r.get("record") == "direction" and r["kind"] == "dual" for r in recs) > 0
    assert not set(duals) & set(hits)  # one label kind per (arm, frame)

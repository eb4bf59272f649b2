"""Tier tables and experiments/sim_small/collect.py on synthetic records of every protocol: the filed tables are
rebuilt from the copied records alone (`--check` passes), a changed record or a hand-edited table fails the check,
and the cells are the numbers the records give (budget, Wilson interval, paired tests against the right AMC row)."""

import gzip
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as sps

from amc_jax.atoms import ATOM_INDEX as I
from amc_jax.eval import records as R
from amc_jax.eval import steering_table as ST

ROOT = Path(__file__).resolve().parents[2]


def _collect_module():
    spec = importlib.util.spec_from_file_location("collect", ROOT / "experiments" / "sim_small" / "collect.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _policy(updates, samples):
    return {"checkpoint": "/w/x", "route": "amc", "budget": {"updates": updates, "samples": samples, "complete": True}}


def _steering(rng, p):
    recs = []
    for f in range(16):
        sl = "atomic" if f % 4 == 0 else "task"
        for atoms in ((I["+z"], -1), (I["-z"], -1), tuple(sorted((I["+x"], I["+y"])))):
            pair = bool(rng.random() < p) if atoms[1] < 0 else None
            recs.append(
                {
                    "frame": f,
                    "arm": "right",
                    "atoms": list(atoms),
                    "dual": atoms[1] >= 0,
                    "slice": sl,
                    "family": "atomic" if sl == "atomic" else "plug",
                    "absolute": bool(rng.random() < p),
                    "vs_empty": bool(rng.random() < p),
                    "absolute_empty": bool(rng.random() < 0.5),
                    "reversal_supported": atoms[1] < 0,
                    **({} if pair is None else {"pair_separation": pair}),
                }
            )
    # both ends of a pair share the outcome
    for r in recs:
        if r["atoms"][0] == I["-z"]:
            r["pair_separation"] = next(x["pair_separation"] for x in recs if x["frame"] == r["frame"]
                                        and x["atoms"][0] == I["+z"])  # fmt: skip
    return recs


def _trials(rng, tasks, p):
    out = []
    for t in tasks:
        prim = "final" if t.startswith("fruit") else "milestone"
        s = 4.0 if t == "plug" else 5.0 if t == "vase" else 3.0
        for k in range(6):
            mil = float(rng.integers(0, int(s) + 1))
            fin = float(rng.integers(0, int(mil) + 1))
            out.append({"task": t, "trial": k, "seed": 1000 + k, "split": "train", "primary": prim,
                        "points_milestone": mil, "points_final": fin, "max_points": s, "progress_milestone": mil / s,
                        "progress_final": fin / s, "progress": (mil if prim == "milestone" else fin) / s,
                        "success": bool(fin == s or rng.random() < p), "steps": 100, "prompts": ["a"]})  # fmt: skip
    return out


def _results(tmp_path):
    rng = np.random.default_rng(0)
    res = tmp_path / "results"
    counts = {"clusters": 4, "states": 16, "states_atomic": 4, "states_task": 12, "pairs": 3, "pairs_single": 2,
              "pairs_dual": 1, "interventions": 48}  # fmt: skip
    for folder, p, b in (("steering", 0.8, (500, 4000)), ("steering_pi05", 0.4, (500, 4000)),
                         ("steering_rss", 0.5, (500, 4000))):  # fmt: skip
        R.write_records(res / folder, "steering", {"counts": counts, "policy": _policy(*b)}, _steering(rng, p))
    cl = {"closed_loop_amc": ("fruit", "fruit_ood", "plug", "vase"), "closed_loop_pi05": ("fruit", "fruit_ood",
          "plug", "vase"), "closed_loop_force": ("plug", "vase"), "closed_loop_force_off": ("plug", "vase"),
          "closed_loop_forcevla": ("plug", "vase")}  # fmt: skip
    for folder, tasks in cl.items():
        b = (1000, 10000) if "force" in folder else (500, 4000)
        R.write_records(res / folder, "closed_loop", {"policy": _policy(*b)}, _trials(rng, tasks, 0.3))
    dirs = [{"record": "direction", "frame": i, "arm": arm, "kind": kind, "hit": bool(rng.random() < 0.6),
             "angle_deg": float(rng.uniform(0, 90)), "atoms": [1], "weights": [1.0], "cos": [0.0] * 13}
            for i in range(30) for arm in ("right", "left") for kind in ("single", "dual")]  # fmt: skip
    mech = [
        {
            "record": "mechanism",
            "domain": d,
            "frame": i,
            "sq_h": 4.0,
            "sq_removed": float(rng.uniform(0, 1)),
            "sq_shuffled": float(rng.uniform(0, 1)),
            "count": 10,
        }
        for d in ("fruit", "plug")
        for i in range(4)
    ]
    R.write_records(res / "latent", "latent", {"split": "heldout", "episodes": 5, "per_kind": 900, "per_domain": 32,
                    "available": {"right": {"single": 30, "dual": 30}, "left": {"single": 30, "dual": 30}},
                    "codebook_separation_deg": {"right": 90.0, "left": 91.0}, "policy": _policy(500, 4000)},
                    dirs + mech)  # fmt: skip
    ex = [{"example": i, "frame": i, "episode": i % 3, "offset": [0, 10, 20, 30, 40][i % 5], "weight": 0,
           "joint_mse": {c: float(rng.uniform(0.1, 1)) for c in ("disabled", "shifted", "matched")},
           "tcp_mse": {c: float(rng.uniform(10, 100)) for c in ("disabled", "shifted", "matched")}}
          for i in range(10)]  # fmt: skip
    R.write_records(res / "force", "force", {"split": "heldout", "horizon": 50, "policy": _policy(1000, 10000)}, ex)
    (res / "run.log").write_text("log\n")
    return res


def test_records_roundtrip_and_schema_errors(tmp_path):
    R.write_records(tmp_path / "a", "force", {"x": np.float32(1.5), "t": (1, 2), "bad": float("nan")}, [{"v": 1}])
    head, recs = R.read_records(tmp_path / "a", "force")
    assert head["x"] == 1.5 and head["t"] == [1, 2] and head["bad"] is None and recs == [{"v": 1}]
    # equal content, equal bytes (gzip mtime 0)
    R.write_records(tmp_path / "b", "force", {"x": np.float32(1.5), "t": (1, 2), "bad": float("nan")}, [{"v": 1}])
    assert (tmp_path / "a" / R.FILENAME).read_bytes() == (tmp_path / "b" / R.FILENAME).read_bytes()
    with pytest.raises(R.RecordsError, match="expected 'latent'"):
        R.read_records(tmp_path / "a", "latent")
    with gzip.open(tmp_path / "c.jsonl.gz", "wt") as f:
        f.write(json.dumps({"schema": "amc_jax.eval.records/0", "protocol": "force"}) + "\n")
    with pytest.raises(R.RecordsError, match="schema"):
        R.read_records(tmp_path / "c.jsonl.gz")
    with pytest.raises(ValueError, match="unknown protocol"):
        R.write_records(tmp_path / "d", "bogus", {}, [])


def test_collect_rebuilds_every_table_from_the_records(tmp_path):
    col = _collect_module()
    res, root = _results(tmp_path), tmp_path / "experiments"
    done = col.collect(res, root, "t", "test machine", "synthetic")
    assert sorted(done) == ["closed_loop", "force_ablation", "latent", "steering"]
    assert col.check(root, "t") == []
    assert col.main(["--check", "--tier", "t", "--root", str(root)]) == 0
    st = (root / "steering/results/t/table.md").read_text()
    assert st.startswith("Tier `t`, test machine. synthetic") and "500 / 4000" in st
    # the AMC single Absolute cell (all states) is the Wilson interval of the records
    amc = R.read_records(root / "steering/results/t/steering")[1]
    k = sum(r["absolute"] for r in amc if not r["dual"])
    ci = sps.binomtest(k, 32).proportion_ci(method="wilson")
    assert (
        f"| AMC | 500 / 4000 | Single | 32 | {100 * k / 32:.1f} [{100 * ci.low:.1f}, {100 * ci.high:.1f}] (80.2)" in st
    )
    pi05 = R.read_records(root / "steering/results/t/steering_pi05")[1]
    p = ST.compare(pi05, amc)["all"]["Single"]["absolute"]["p"]
    assert f"| {ST.pval(p)} / " in st.split("| Fine-tuned pi0.5 | 500 / 4000 | Single |")[1].split("\n")[0]
    assert "Empty endpoint (prompt ignored)" in st and "### States of atomic episodes" in st
    # closed loop: ForceVLA and the route-disabled ablation are tested against AMC + Force, pi0.5 against AMC free
    cl = (root / "closed_loop/results/t/table.md").read_text()
    assert "| ForceVLA | AMC + Force (B2) |" in cl and "| Fine-tuned pi0.5 | AMC (force-free, z_M) |" in cl
    assert "| AMC + Force, route disabled (ablation) | AMC + Force (B2) |" in cl and "1000 / 10000" in cl
    for folder in ("steering", "closed_loop_amc"):
        table = "steering" if folder == "steering" else "closed_loop"
        assert (root / table / "results/t" / folder / R.FILENAME).is_file()
    assert (root / "sim_small/results/t/run.log").is_file()
    assert "z_M check" in (root / "latent/results/t/table.md").read_text()
    assert "matched vs shifted" in (root / "force_ablation/results/t/table.md").read_text()
    # a changed record, or a hand-edited table, fails the check
    head, recs = R.read_records(root / "closed_loop/results/t/closed_loop_pi05")
    recs[0] = {**recs[0], "progress_final": 1.0, "progress": 1.0}
    R.write_records(root / "closed_loop/results/t/closed_loop_pi05", "closed_loop", head, recs)
    md = root / "latent/results/t/table.md"
    md.write_text(md.read_text().replace("right", "Right"))
    bad = col.check(root, "t")
    assert len(bad) == 3 and any("closed_loop/results/t/table.md" in b for b in bad)
    assert any("latent/results/t/table.md" in b for b in bad)
    assert col.main(["--check", "--tier", "t", "--root", str(root)]) == 1
    assert col.check(root, "nope") == [f"no table folder has a tier 'nope' under {root}"]
    # re-filing the tier replaces it whole and passes again
    col.collect(res, root, "t", "test machine", "synthetic")
    assert col.check(root, "t") == []

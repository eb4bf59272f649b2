"""Steering tables from intervention records alone: slices, intervals, the prompt-ignoring reference, paired tests.

One record is one intervention (state, arm, mode; `amc_jax.eval.steering.run_steering`). Counting units:
  Absolute, Vs. Empty   one unit per intervention;
  Pair sep.             one unit per reversal pair (state, arm, {mode, reversed mode}): both ends of a pair carry the
                        same outcome by construction (endpoint a beyond b along a's atoms is b beyond a along the
                        reversed atoms), so the pair counts once, scored from its canonical end (the smaller mode);
  Empty endpoint        the prompt-ignoring reference of the same interventions: the Empty prompt's endpoint scored
                        Absolute against each requested atom (what a policy that ignores the prompt gets; its
                        Vs. Empty and pair separation are 0 by construction);
every proportion with its 95% Wilson interval. Slices: states of atomic episodes, of task episodes, and all.
Paired tests (`compare`): two policies' outcomes on the same units (same key), exact McNemar; and per policy its
prompted Absolute against its own Empty-endpoint Absolute on the same interventions.

Axis legend: N interventions.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from amc_jax.eval import stats
from amc_jax.eval.budget import describe
from amc_jax.eval.metrics import reversed_mode

__all__ = ["SLICES", "compare", "markdown_rows", "markdown_run", "pair_units", "slice_rows", "type_rows", "unit_key"]

SLICES = ("atomic", "task", "all")
SLICE_TITLES = {"atomic": "states of atomic episodes", "task": "states of task episodes", "all": "all states"}
TYPES = (("Single", False), ("Dual", True))


def _mode(atoms) -> tuple[int, int]:
    a = [int(x) for x in atoms]
    return (a[0], -1) if a[1] < 0 else tuple(sorted(a))


def unit_key(r: dict) -> tuple:
    """The intervention: (source state, arm, mode); the same across policies evaluated on the same data."""
    return (int(r["frame"]), str(r["arm"]), _mode(r["atoms"]))


def _pair_key(r: dict) -> tuple:
    mode = _mode(r["atoms"])
    rev = _mode([int(x) for x in reversed_mode(np.array(mode))])
    return (int(r["frame"]), str(r["arm"]), min(mode, rev), max(mode, rev))


def pair_units(records: Sequence[dict]) -> list[dict]:
    """One record per reversal pair: its canonical end (the end whose mode is the smaller of the two)."""
    out: dict[tuple, dict] = {}
    for r in records:
        if not r.get("reversal_supported"):
            continue
        k = _pair_key(r)
        if _mode(r["atoms"]) == k[2]:
            if k in out:
                raise ValueError(f"pair {k} appears twice in the records")
            out[k] = r
    return list(out.values())


def _in_slice(records: Sequence[dict], slice_: str) -> list[dict]:
    if slice_ not in SLICES:
        raise ValueError(f"unknown steering slice {slice_!r}; slices: {SLICES}")
    return list(records) if slice_ == "all" else [r for r in records if r.get("slice", "task") == slice_]


def proportion(outcomes: Sequence[bool]) -> dict:
    """{k, n, pct, ci} of 0/1 outcomes, in %; pct / ci None when n = 0."""
    x = [bool(v) for v in outcomes]
    n, k = len(x), sum(x)
    if not n:
        return {"k": 0, "n": 0, "pct": None, "ci": None}
    lo, hi = stats.wilson_interval(k, n)
    return {"k": k, "n": n, "pct": 100.0 * k / n, "ci": [100.0 * lo, 100.0 * hi]}


def type_rows(records: Sequence[dict]) -> list[dict]:
    """Per atom type: the counts, each metric's % with its 95% Wilson interval, and the prompted-vs-Empty test."""
    rows = []
    for name, dual in TYPES:
        rs = [r for r in records if bool(r["dual"]) == dual]
        pairs = pair_units(rs)
        ab, ve = proportion([r["absolute"] for r in rs]), proportion([r["vs_empty"] for r in rs])
        emp = proportion([r["absolute_empty"] for r in rs])
        ps = proportion([r["pair_separation"] for r in pairs])
        ref = stats.paired_binary([r["absolute"] for r in rs], [r["absolute_empty"] for r in rs])
        rows.append({"type": name, "n": len(rs), "absolute": ab["pct"], "absolute_ci": ab["ci"],
                     "vs_empty": ve["pct"], "vs_empty_ci": ve["ci"], "empty_absolute": emp["pct"],
                     "empty_absolute_ci": emp["ci"], "absolute_vs_empty_endpoint_p": ref["p"],
                     "n_pair": len(pairs), "n_pair_ends": sum(1 for r in rs if r.get("reversal_supported")),
                     "pair_sep": ps["pct"], "pair_sep_ci": ps["ci"]})  # fmt: skip
    return rows


def slice_rows(records: Sequence[dict]) -> dict[str, list[dict]]:
    return {s: type_rows(_in_slice(records, s)) for s in SLICES}


def compare(records_a: Sequence[dict], records_b: Sequence[dict]) -> dict[str, dict[str, dict]]:
    """Exact McNemar tests of policy a against policy b on the units both evaluated, per slice and atom type:
    {slice: {type: {"absolute", "vs_empty", "pair_sep": paired_binary result (n = matched units)}}}."""

    def index(rs, key):
        out = {}
        for r in rs:
            k = key(r)
            if k in out:
                raise ValueError(f"unit {k} appears twice in one policy's records")
            out[k] = r
        return out

    res: dict[str, dict[str, dict]] = {}
    for s in SLICES:
        res[s] = {}
        for name, dual in TYPES:
            a = [r for r in _in_slice(records_a, s) if bool(r["dual"]) == dual]
            b = [r for r in _in_slice(records_b, s) if bool(r["dual"]) == dual]
            ia, ib = index(a, unit_key), index(b, unit_key)
            keys = sorted(set(ia) & set(ib))
            pa, pb = index(pair_units(a), _pair_key), index(pair_units(b), _pair_key)
            pk = sorted(set(pa) & set(pb))
            res[s][name] = {
                "absolute": stats.paired_binary([ia[k]["absolute"] for k in keys], [ib[k]["absolute"] for k in keys]),
                "vs_empty": stats.paired_binary([ia[k]["vs_empty"] for k in keys], [ib[k]["vs_empty"] for k in keys]),
                "pair_sep": stats.paired_binary(
                    [pa[k]["pair_separation"] for k in pk], [pb[k]["pair_separation"] for k in pk]
                ),  # fmt: skip
            }
    return res


def cell(pct, ci) -> str:
    """ "50.6 [43.4, 57.8]" (a % with its interval); "-" when there is nothing to count."""
    if pct is None:
        return "-"
    return f"{pct:.1f} [{ci[0]:.1f}, {ci[1]:.1f}]"


def pval(p) -> str:
    return "-" if p is None else (f"{p:.3f}" if p >= 0.001 else f"{p:.1e}")


def markdown_rows(rows: Sequence[dict], title: str = "Matched horizon-50 atomic steering (%)") -> str:
    lines = [f"### {title}", "",
             "| Atom type | n | Absolute | Vs. Empty | Empty endpoint (Absolute) | p (prompt vs Empty endpoint) | "
             "pairs | Pair sep. |", "|---|---:|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['type']} | {r['n']} | {cell(r['absolute'], r['absolute_ci'])} | "
                     f"{cell(r['vs_empty'], r['vs_empty_ci'])} | {cell(r['empty_absolute'], r['empty_absolute_ci'])} "
                     f"| {pval(r['absolute_vs_empty_endpoint_p'])} | {r['n_pair']} | "
                     f"{cell(r['pair_sep'], r['pair_sep_ci'])} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def markdown_run(header: dict, records: Sequence[dict]) -> str:
    """One policy's steering.md: the all-states table first, then the atomic / task slices, counts and budget."""
    parts = [markdown_rows(type_rows(_in_slice(records, s)), f"Matched horizon-50 atomic steering (%), "
                           f"{SLICE_TITLES[s]}") for s in ("all", "atomic", "task")]  # fmt: skip
    c = header.get("counts") or {}
    md = "\n".join(parts)
    md += (f"\n{c.get('pairs')} cluster-mode pairs ({c.get('pairs_single')} single, {c.get('pairs_dual')} dual) over "
           f"{c.get('states')} states ({c.get('states_atomic')} of atomic episodes, {c.get('states_task')} of task "
           f"episodes); {c.get('interventions')} interventions. n: interventions; pairs: independent reversal pairs "
           "(each counted once); [95% Wilson interval]; p: exact McNemar test of the prompted against the Empty "
           "endpoint's Absolute on the same interventions.\n")  # fmt: skip
    if ((header.get("config") or {}).get("coordinate")) == "oracle":
        md += ("Oracle coordinate: the prompted arm's coordinate is the requested mode's code, not the policy's z_M "
               "(execution alone; grounding removed).\n")  # fmt: skip
    pol = header.get("policy") or {}
    if pol:
        md += f"Training budget (updates / samples): {describe(pol.get('budget'))}.\n"
    return md

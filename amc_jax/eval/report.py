"""Tier tables: several policies' records side by side, with budgets, intervals and paired tests (issue 17).

Each function takes {method: (header, records)} as read from the runs' `records.jsonl.gz` (`amc_jax.eval.records`)
and returns (markdown body, JSON-able summary); nothing else is read, so a committed table can be rebuilt from the
records committed beside it (`experiments/sim_small/collect.py --check`). Paper numbers, when given, are printed in
parentheses beside ours.

  steering     per slice (all / atomic-episode / task-episode states) and atom type: n, Absolute, Vs. Empty, pairs,
               Pair sep. with 95% Wilson intervals; the exact McNemar test of each method against AMC on the same
               interventions; per method the prompt-ignoring reference row (its Empty endpoint scored Absolute);
  closed loop  per task: mean progress (primary score) with a 95% t interval, both scores for Plug / Vase, the
               success rate with its Wilson interval, and the exact sign test of each method against the AMC row at
               its budget on the same layout seeds;
  force        the weighted RMSE per condition and the paired comparisons;
  latent       the protocol's table with intervals and the per-domain z_M check.
Every row names its training budget (updates / samples, `amc_jax.eval.budget`).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from amc_jax.eval import closed_loop as CL
from amc_jax.eval import force_ablation as FA
from amc_jax.eval import latent as LT
from amc_jax.eval import stats
from amc_jax.eval import steering_table as ST
from amc_jax.eval.budget import describe

__all__ = ["closed_loop_tier", "force_tier", "latent_tier", "steering_tier"]

Runs = Mapping[str, tuple[dict, list[dict]]]  # method -> (records header, records)


def _budget(header: dict) -> str:
    return describe((header.get("policy") or {}).get("budget"))


def _paper(x) -> str:
    return "" if x is None else f" ({x})"


def _table(columns: list[str], rows: list[str], left: int = 1) -> list[str]:
    align = "|" + "|".join("---" if i < left else "---:" for i in range(len(columns))) + "|"
    return ["| " + " | ".join(columns) + " |", align, *rows]


# ------------------------------------------------------------------------------------------- steering
def steering_tier(runs: Runs, reference: str = "AMC", paper: Mapping | None = None) -> tuple[str, dict]:
    """Steering tables per slice; paper: {method: {"Single": (abs, vs_empty, pair), "Dual": ...}} (all states)."""
    out, slim = [], {}
    ref = runs.get(reference)
    for s in ("all", "atomic", "task"):
        rows = []
        for method, (head, recs) in runs.items():
            tr = ST.type_rows(ST._in_slice(recs, s))
            cmp = ST.compare(recs, ref[1])[s] if ref is not None and method != reference else None
            for r in tr:
                p = (paper or {}).get(method, {}).get(r["type"]) if s == "all" else None
                tests = "-" if cmp is None else " / ".join(ST.pval(cmp[r["type"]][m]["p"])
                                                           for m in ("absolute", "vs_empty", "pair_sep"))  # fmt: skip
                rows.append(f"| {method} | {_budget(head)} | {r['type']} | {r['n']} | "
                            f"{ST.cell(r['absolute'], r['absolute_ci'])}{_paper(p and p[0])} | "
                            f"{ST.cell(r['vs_empty'], r['vs_empty_ci'])}{_paper(p and p[1])} | {r['n_pair']} | "
                            f"{ST.cell(r['pair_sep'], r['pair_sep_ci'])}{_paper(p and p[2])} | {tests} |")  # fmt: skip
            for r in tr:
                rows.append(f"| {method}: Empty endpoint (prompt ignored) | {_budget(head)} | {r['type']} | {r['n']} | "
                            f"{ST.cell(r['empty_absolute'], r['empty_absolute_ci'])} | 0 | {r['n_pair']} | 0 | "
                            f"{ST.pval(r['absolute_vs_empty_endpoint_p'])} (prompt vs Empty) |")  # fmt: skip
            slim.setdefault(method, {"budget": (head.get("policy") or {}).get("budget"), "counts": head.get("counts")})
            slim[method][s] = {"rows": tr, "vs_reference": cmp}
        cols = ["Method", "budget (updates / samples)", "Atom type", "n", "Absolute", "Vs. Empty", "pairs",
                "Pair sep.", f"p vs {reference} (Abs. / Vs. E. / Pair)"]  # fmt: skip
        out += [f"### {ST.SLICE_TITLES[s].capitalize()}", "", *_table(cols, rows, left=3), ""]
    c = (ref or next(iter(runs.values()), ({}, [])))[0].get("counts") or {}
    out.append(
        f"{c.get('clusters')} clusters, {c.get('states')} states ({c.get('states_atomic')} of atomic episodes, "
        f"{c.get('states_task')} of task episodes), {c.get('pairs')} cluster-mode pairs ({c.get('pairs_single')} "
        f"single, {c.get('pairs_dual')} dual), {c.get('interventions')} interventions per policy. n: interventions; "
        "pairs: independent reversal pairs, each counted once; [95% Wilson interval]; (paper, all states); p: exact "
        f"McNemar test against {reference} on the same interventions / pairs. The Empty endpoint rows score each "
        "policy's Empty-prompt endpoint against the requested atoms: what that policy would score if it ignored the "
        "prompt (its Vs. Empty and Pair sep. are 0 by construction); their p tests the prompted Absolute against it "
        "on the same interventions."
    )
    return "\n".join(out) + "\n", slim


# ------------------------------------------------------------------------------------------- closed loop
def _mean_ci(values) -> str:
    x = 100.0 * np.asarray(values, np.float64)
    if len(x) < 2:
        return f"{x.mean():.1f}" if len(x) else "-"
    lo, hi = stats.t_interval(x)
    return f"{x.mean():.1f} [{max(lo, 0.0):.1f}, {min(hi, 100.0):.1f}]"


def closed_loop_tier(runs: Mapping[str, tuple[dict, list[dict], str | None]], tasks: tuple[str, ...],
                     paper: Mapping | None = None) -> tuple[str, dict]:  # fmt: skip
    """runs: {method: (header, trial records, the method it is compared with or None)}; paper: {method: {task: x}}."""
    by = {
        m: {t: {int(r["seed"]): r for r in recs if r["task"] == t} for t in tasks} for m, (_, recs, _) in runs.items()
    }
    main, score, success, tests, slim = [], [], [], [], {}
    for method, (head, recs, vs) in runs.items():
        n = sorted({len(by[method][t]) for t in tasks if by[method][t]})
        cells, sc, su, te = [], [], [], []
        for t in tasks:
            rs = list(by[method][t].values())
            pp = (paper or {}).get(method, {}).get(t)
            if not rs:
                cells.append(f"-{_paper(pp)}" if pp is not None else "-")
                su.append("-")
                te.append("-")
                if t in ("plug", "vase"):
                    sc += ["-", "-"]
                continue
            prim = rs[0]["primary"]
            cells.append(_mean_ci([r[f"progress_{prim}"] for r in rs]) + _paper(pp))
            if t in ("plug", "vase"):
                sc += [_mean_ci([r["progress_milestone"] for r in rs]), _mean_ci([r["progress_final"] for r in rs])]
            k = sum(bool(r["success"]) for r in rs)
            lo, hi = stats.wilson_interval(k, len(rs))
            su.append(f"{100 * k / len(rs):.1f} [{100 * lo:.1f}, {100 * hi:.1f}]")
            other = by.get(vs, {}).get(t) if vs else None
            seeds = sorted(set(by[method][t]) & set(other)) if other else []
            if seeds:
                st = stats.sign_test([by[method][t][s][f"progress_{prim}"] for s in seeds],
                                     [other[s][f"progress_{prim}"] for s in seeds])  # fmt: skip
                te.append(f"{st['wins']} / {st['losses']} / {st['ties']}, p {ST.pval(st['p'])}")
            else:
                te.append("-")
        budget = _budget(head)
        ntr = "/".join(str(x) for x in n) or "0"
        main.append(f"| {method} | {budget} | {ntr} | " + " | ".join(cells) + " |")
        score.append(f"| {method} | " + " | ".join(sc) + " |")
        success.append(f"| {method} | " + " | ".join(su) + " |")
        if vs:
            tests.append(f"| {method} | {vs} | " + " | ".join(te) + " |")
        slim[method] = {"budget": (head.get("policy") or {}).get("budget"), "compared_with": vs,
                        "summary": CL.summarize(recs) if recs else []}  # fmt: skip
    names = {"fruit": "Fruit / multi-sort", "fruit_ood": "Fruit OOD", "plug": "Plug", "vase": "Vase"}
    cols = ["Method", "budget (updates / samples)", "trials", *[names.get(t, t) for t in tasks]]
    md = ["Mean normalized task progress (%) [95% t interval] (paper); Plug and Vase scored by milestones reached "
          "during the trial, fruit by the final state.", "", *_table(cols, main, left=2), ""]  # fmt: skip
    md += ["Paired exact sign tests against the AMC row at the same budget, on the same layout seeds (per task: "
           "trials where the method scores higher / lower / the same, and p):", "",
           *_table(["Method", "vs", *[names.get(t, t) for t in tasks]], tests, left=2), ""]  # fmt: skip
    md += [
        "Plug and Vase: milestones reached during the trial (the table above) and the final state:",
        "",
        *_table(["Method", "Plug milestones", "Plug final", "Vase milestones", "Vase final"], score),
        "",
    ]
    md += ["Full success (%) [95% Wilson interval]:", "", *_table(["Method", *[names.get(t, t) for t in tasks]],
                                                                   success)]  # fmt: skip
    return "\n".join(md) + "\n", slim


# ------------------------------------------------------------------------------------------- force / latent
def force_tier(header: dict, records: list[dict], paper: Mapping | None = None) -> tuple[str, dict]:
    """paper: {condition: (joint rad, tcp mm)}, printed beside ours."""
    res = FA.summarize(header, records)
    md = FA.markdown(res, header, dict(paper or {})).replace("### Force-route ablation (suffix-length weighted RMSE)",
                                                             "Suffix-length weighted RMSE: ours (paper).")  # fmt: skip
    return md, {**res, "budget": (header.get("policy") or {}).get("budget")}


def latent_tier(header: dict, records: list[dict], paper: str | None = None) -> tuple[str, dict]:
    summary = LT.summarize(header, records)
    md = LT.markdown(summary, header).replace("### Latent analysis\n\n", "")
    if paper:
        md += f"\nPaper (real robot, 50k updates): {paper}.\n"
    return md, {**summary, "budget": (header.get("policy") or {}).get("budget"), "split": header.get("split")}

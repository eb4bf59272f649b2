"""Issue 27, lead 4: does naming the holding arm in z_T's atomic prompt (`data.name_holding_arms`) ground z_M better?

Rebuilds the results table from the committed per-run records alone: for each run directory under --runs
(`<variant>_s<seed>/` with `latent/records.jsonl.gz`, `amc_jax.eval --protocol latent` on the final z_M checkpoint,
and `steering/records.jsonl.gz`, the quickstart's steering records), the held-out d_M nearest-code accuracy per arm
(all single rows, and the task-episode rows with their interval in episodes), the codebook separation, and single
pair separation / Vs. Empty against the policy's own Empty endpoint; then each seed's exact McNemar test of the two
variants on the same steering interventions, and the same test pooled over seeds (discordant counts summed: the
seeds' policies are independent, their interventions the same).

    python experiments/grounding/name_holds.py --runs experiments/grounding/results/name_holds

Another switch run on the same data and seeds is compared the same way: `--runs` is repeatable and `--treatment`
names the variant tested against `default` (the continuous state token: `--runs results/name_holds --runs
results/state_token --treatment statetoken`).
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from amc_jax.eval import latent as lt
from amc_jax.eval import latent_breakdown as bd
from amc_jax.eval import records as rec_lib
from amc_jax.eval import stats
from amc_jax.eval import steering_table as ST


def _run_dirs(roots: list[Path]) -> dict[tuple[str, int], Path]:
    out = {}
    for root in roots:
        for d in sorted(root.iterdir()):
            m = re.fullmatch(r"([a-z0-9]+)_s(\d+)", d.name)
            if m and d.is_dir() and (d / "latent").is_dir():
                out[(m.group(1), int(m.group(2)))] = d
    return out


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.0f}"


def _ci(ci) -> str:
    return "-" if ci is None else f"[{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]"


def run_row(d: Path) -> dict:
    head, recs = rec_lib.read_records(d / "latent", "latent")
    s = lt.summarize(head, recs)
    row = {}
    for arm in ("right", "left"):
        r = s["per_arm"][arm]
        task = (s["by_family"].get(arm) or {}).get(bd.TASK)
        row[arm] = {"acc": r["nearest_code_acc"], "ci": r["nearest_code_acc_ci"], "angle": r["single_angle_deg"],
                    "n": r["n_single"], "sep": r["codebook_separation_deg"], "task": task}  # fmt: skip
    _, st = rec_lib.read_records(d / "steering", "steering")
    single = next(x for x in ST.slice_rows(st)["all"] if x["type"] == "Single")
    row["steering"] = single
    row["steering_records"] = st
    row["direction_hits"] = bd.direction_hits(recs)
    return row


def _paired_dm(a: dict, b: dict, arm: str) -> dict:
    """Exact McNemar of two checkpoints' d_M hits on the same held-out single rows of one arm (rows of an episode
    are not independent: a small p here is weaker evidence than it reads)."""
    keys = sorted(k for k in set(a) & set(b) if k[0] == arm)
    return stats.paired_binary([a[k] for k in keys], [b[k] for k in keys])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=Path, action="append", default=None, help="a folder of <variant>_s<seed>/ runs")
    p.add_argument("--treatment", default="nameholds", help="the variant tested against `default`")
    args = p.parse_args(argv)
    roots = args.runs or [Path(__file__).parent / "results" / "name_holds"]
    runs = _run_dirs(roots)
    if not runs:
        raise SystemExit(f"no <variant>_s<seed> run directories under {[str(r) for r in roots]}")
    t = args.treatment
    runs = {k: d for k, d in runs.items() if k[0] in ("default", t)}
    variants = ("default", t)
    rows = {k: run_row(d) for k, d in runs.items()}
    print("| seed | variant | d_M right | d_M left | task-episode rows R / L (episodes) | codebook sep. R / L (deg) | "
          "single pair sep. | single Vs. Empty vs Empty endpoint (p) |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for (v, seed), r in sorted(rows.items(), key=lambda kv: (kv[0][1], variants.index(kv[0][0]))):
        arms = [f"{_pct(r[a]['acc'])}% {_ci(r[a]['ci'])} ({r[a]['angle']:.0f} deg)" for a in ("right", "left")]
        task = " / ".join(
            "-" if r[a]["task"] is None else f"{_pct(r[a]['task']['acc'])}% of {r[a]['task']['n']} "
            f"({r[a]['task']['episodes']} ep {_ci(r[a]['task']['ci_episodes'])})" for a in ("right", "left")
        )  # fmt: skip
        st = r["steering"]
        print(
            f"| {seed} | {v} | {arms[0]} | {arms[1]} | {task} | {r['right']['sep']:.1f} / {r['left']['sep']:.1f} | "
            f"{st['pair_sep']:.1f} {_ci([c / 100 for c in st['pair_sep_ci']])} of {st['n_pair']} | "
            f"{st['vs_empty']:.1f} vs {st['empty_absolute']:.1f} (p {ST.pval(st['absolute_vs_empty_endpoint_p'])}) |"
        )
    print()
    pooled = {m: [0, 0] for m in ("vs_empty", "pair_sep")}
    for seed in sorted({s for _, s in rows}):
        if ("default", seed) not in rows or (t, seed) not in rows:
            continue
        cmp = ST.compare(rows[(t, seed)]["steering_records"], rows[("default", seed)]["steering_records"])
        c = cmp["all"]["Single"]
        parts = []
        for m, name in (("vs_empty", "Vs. Empty"), ("pair_sep", "pair separation")):
            pooled[m][0] += c[m]["b10"]
            pooled[m][1] += c[m]["b01"]
            parts.append(f"{name} {c[m]['k_a']} vs {c[m]['k_b']} of {c[m]['n']} (p {ST.pval(c[m]['p'])})")
        dm = [f"{arm} {c['k_a']} vs {c['k_b']} of {c['n']} rows (p {ST.pval(c['p'])})" for arm, c in
              ((arm, _paired_dm(rows[(t, seed)]["direction_hits"], rows[("default", seed)]["direction_hits"], arm))
               for arm in ("right", "left"))]  # fmt: skip
        print(
            f"seed {seed}, single, {t} vs default on the same interventions: "
            + "; ".join(parts)
            + "; held-out d_M hits "
            + ", ".join(dm)
        )
    if any(sum(v) for v in pooled.values()):
        parts = [f"{name}: {b10} better, {b01} worse (p {ST.pval(stats.mcnemar_exact(b10, b01))})"
                 for (m, (b10, b01)), name in zip(pooled.items(), ("Vs. Empty", "pair separation"))]  # fmt: skip
        print(f"pooled over seeds (discordant units, {t} against default): " + "; ".join(parts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""File one `run.sh` results folder into the per-table experiment folders and rebuild every table from the records.

    python experiments/sim_small/collect.py RESULTS_DIR --tier small_h100 --machine "1x H100 80GB" [--note TEXT]
    python experiments/sim_small/collect.py --check --tier small_h100      # committed tables == rebuilt from records

RESULTS_DIR is what `run.sh` packs into results.tgz (PIPELINE=amc and/or baselines, merged into one folder): one
folder per protocol run (`steering`, `latent`, `force`, `closed_loop_amc`, ... see RUNS below), each with the
protocol's `records.jsonl.gz`. For each table, `<root>/<table>/results/<tier>/` is replaced by: one folder per run
(its records, markdown, PNGs, eval_config.json), `tier.json` (tier, machine, note) and `table.md` / `table.json`,
built by `amc_jax.eval.report` from the copied records ALONE (ours beside the paper's, budgets, intervals, paired
tests). `--check` rebuilds every table of the tier from the committed records and fails on any difference, so a
committed number always has its records beside it. The pipeline's run.log and loss curves go to
`sim_small/results/<tier>/`.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from amc_jax.eval import report
from amc_jax.eval.records import FILENAME
from amc_jax.eval.records import read_records

# Paper tables (amc.tex): steering Tab. steering, closed loop Tab. main, force Tab. force-ablation; None = "--".
PAPER_STEERING = {
    "Fine-tuned pi0.5": {"Single": (50.5, 18.3, 18.1), "Dual": (37.1, 6.9, 8.1)},
    "LA4VLA-style": {"Single": (52.9, 31.7, 39.1), "Dual": (37.9, 13.2, 24.0)},
    "RSS": {"Single": (52.6, 39.2, 60.7), "Dual": (26.2, 9.7, 22.5)},
    "AMC": {"Single": (80.2, 74.5, 92.5), "Dual": (57.9, 39.1, 83.1)},
}
TASKS = ("fruit", "fruit_ood", "plug", "vase")
PAPER_CLOSED_LOOP = {  # fruit, fruit_ood, plug, vase
    "Fine-tuned pi0.5": (82.7, 60.5, 55.0, 65.2),
    "RSS": (54.5, 39.1, None, None),
    "LA4VLA-style": (60.7, 40.4, None, None),
    "ForceVLA": (None, None, 30.0, 40.4),
    "AMC": (88.9, 87.8, 59.0, 71.6),
    "AMC + Force": (None, None, 78.5, 75.2),
}
PAPER_FORCE = {"disabled": (0.0581, 21.01), "shifted": (0.0459, 19.41), "matched": (0.0349, 15.27)}
PAPER_LATENT = "nearest-code 100 % (single), top-2 99.1 / 99.7 % (dual, right / left); mean angle 4.96 / 6.37 deg " \
    "(single), 14.91 / 11.84 deg (dual); codebook separation 94.61 / 94.66 deg; z_M removed 8.9 / 10.1 / 10.3 %, " \
    "shuffled 12.7 / 12.8 / 14.0 % RMS (Fruit / Plug / Vase, 32 samples per domain)"  # fmt: skip

# "AMC, oracle coordinate" is a diagnostic, not a method: the z_M checkpoint with the requested mode's code as the
# prompted arm's coordinate (amc_jax.eval.steering.oracle_sampler), on the same interventions.
STEERING_RUNS = {"Fine-tuned pi0.5": "steering_pi05", "LA4VLA-style": "steering_la4vla", "RSS": "steering_rss",
                 "AMC": "steering", "AMC, oracle coordinate (diagnostic)": "steering_oracle"}  # fmt: skip
# (method, run folder, paper row, the AMC row it is compared with at the same training budget)
AMC_FREE, AMC_FORCE = "AMC (force-free, z_M)", "AMC + Force (B2)"
CLOSED_LOOP_RUNS = [
    ("Fine-tuned pi0.5", "closed_loop_pi05", "Fine-tuned pi0.5", AMC_FREE),
    ("RSS", "closed_loop_rss", "RSS", AMC_FREE),
    ("LA4VLA-style", "closed_loop_la4vla", "LA4VLA-style", AMC_FREE),
    (AMC_FREE, "closed_loop_amc", "AMC", None),
    ("Fine-tuned pi0.5 (B2 budget)", "closed_loop_pi05_long", "Fine-tuned pi0.5", AMC_FORCE),
    ("ForceVLA", "closed_loop_forcevla", "ForceVLA", AMC_FORCE),
    (AMC_FORCE, "closed_loop_force", "AMC + Force", None),
    ("AMC + Force, route disabled (ablation)", "closed_loop_force_off", None, AMC_FORCE),
    # a diagnostic, not a method: the z_M checkpoint on the recorded layouts of its own fruit training episodes
    ("AMC (z_M), replay of training layouts (diagnostic)", "closed_loop_replay", None, None),
]
TABLES = {  # table folder -> the run folders it files
    "steering": tuple(STEERING_RUNS.values()),
    "closed_loop": tuple(r[1] for r in CLOSED_LOOP_RUNS),
    "latent": ("latent",),
    "force_ablation": ("force",),
}
RUN_FILES = (FILENAME, "eval_config.json", "steering.md", "steering_paths.png", "closed_loop.md", "closed_loop.png",
             "latent.md", "tsne_right.png", "tsne_left.png", "force_ablation.md", "force_ablation.png")  # fmt: skip


def _runs(tier_dir: Path, folders) -> dict[str, tuple[dict, list[dict]]]:
    return {f: read_records(tier_dir / f) for f in folders if (tier_dir / f / FILENAME).is_file()}


def build(table: str, tier_dir: Path) -> tuple[str, str] | None:
    """(table.md, table.json) of one table folder from its runs' records alone; None when no run has records."""
    meta = json.loads((tier_dir / "tier.json").read_text())
    runs = _runs(tier_dir, TABLES[table])
    if not runs:
        return None
    if table == "steering":
        by_method = {m: runs[f] for m, f in STEERING_RUNS.items() if f in runs}
        body, slim = report.steering_tier(by_method, paper=PAPER_STEERING)
        caption = "Matched horizon-50 atomic steering at 10 mm / 2 deg (%): ours [95% Wilson interval] (paper)."
    elif table == "closed_loop":
        rows = {m: (*runs[f], vs) for m, f, _, vs in CLOSED_LOOP_RUNS if f in runs}
        paper = {m: dict(zip(TASKS, PAPER_CLOSED_LOOP[p])) for m, f, p, _ in CLOSED_LOOP_RUNS if p and f in runs}
        body, slim = report.closed_loop_tier(rows, TASKS, paper)
        caption = ("Closed-loop task progress in the built-in world. AMC (force-free) is the z_M checkpoint; AMC + "
                   "Force the B2 checkpoint with its force route; the route-disabled row is B2 with the route off "
                   "(an ablation, not the paper's force-free recipe).")  # fmt: skip
    elif table == "force_ablation":
        body, slim = report.force_tier(*runs["force"], paper=PAPER_FORCE)
        caption = "Force-route ablation on held-out contact episodes (AMC B2 checkpoint)."
    else:
        body, slim = report.latent_tier(*runs["latent"], paper=PAPER_LATENT)
        caption = "Latent-space analysis on held-out episodes (AMC z_M checkpoint)."
    header = f"Tier `{meta['tier']}`, {meta['machine']}." + (f" {meta['note']}" if meta.get("note") else "")
    md = f"{header}\n\n{caption}\n\n{body}"
    js = json.dumps({"tier": meta, "runs": sorted(runs), "table": slim}, indent=1, sort_keys=True) + "\n"
    return md, js


def collect(results: Path, root: Path, tier: str, machine: str, note: str = "") -> list[str]:
    done = []
    for table, folders in TABLES.items():
        present = [f for f in folders if (results / f / FILENAME).is_file()]
        if not present:
            continue
        tier_dir = root / table / "results" / tier
        if tier_dir.exists():
            shutil.rmtree(tier_dir)  # a tier is filed whole: no stale run of an earlier layout stays beside it
        tier_dir.mkdir(parents=True)
        (tier_dir / "tier.json").write_text(json.dumps({"tier": tier, "machine": machine, "note": note}, indent=1))
        for f in present:
            (tier_dir / f).mkdir()
            for name in RUN_FILES:
                if (results / f / name).is_file():
                    shutil.copy2(results / f / name, tier_dir / f / name)
        md, js = build(table, tier_dir)
        (tier_dir / "table.md").write_text(md)
        (tier_dir / "table.json").write_text(js)
        done.append(table)
    logs = [results / "run.log", *sorted(results.glob("loss_*.png")), *sorted(results.glob("pipeline*.json"))]
    for f in logs:
        if f.is_file():
            dst = root / "sim_small" / "results" / tier
            dst.mkdir(parents=True, exist_ok=True)
            shutil.copy2(f, dst / f.name)
    return done


def check(root: Path, tier: str) -> list[str]:
    """Tables of the tier whose committed table.md / table.json differ from the ones rebuilt from the records."""
    problems, seen = [], 0
    for table in TABLES:
        tier_dir = root / table / "results" / tier
        if not tier_dir.is_dir():
            continue
        seen += 1
        if not (tier_dir / "tier.json").is_file():
            problems.append(f"{tier_dir}: no tier.json (filed before the records existed?)")
            continue
        built = build(table, tier_dir)
        if built is None:
            problems.append(f"{tier_dir}: no records to rebuild the table from")
            continue
        for name, text in zip(("table.md", "table.json"), built):
            path = tier_dir / name
            if not path.is_file() or path.read_text() != text:
                problems.append(f"{path}: differs from the table rebuilt from the records")
    if not seen:
        problems.append(f"no table folder has a tier {tier!r} under {root}")
    return problems


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path, nargs="?", help="the unpacked results.tgz of run.sh (not with --check)")
    ap.add_argument("--tier", required=True, help="folder name, e.g. small_h100 or tiny_cpu")
    ap.add_argument("--machine", help="what ran it, quoted in each table")
    ap.add_argument("--note", default="", help="one line added under each table's header")
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1])
    ap.add_argument("--check", action="store_true", help="rebuild the tier's tables from its records and compare")
    a = ap.parse_args(argv)
    if a.check:
        problems = check(a.root, a.tier)
        for p in problems:
            print(f"collect --check: {p}", file=sys.stderr)
        print(f"collect --check: tier {a.tier}: {'OK' if not problems else f'{len(problems)} problem(s)'}")
        return 1 if problems else 0
    if a.results is None or a.machine is None:
        ap.error("RESULTS_DIR and --machine are required (unless --check)")
    if not a.results.is_dir():
        raise SystemExit(f"collect: {a.results} is not a folder (unpack results.tgz first)")
    done = collect(a.results, a.root, a.tier, a.machine, a.note)
    print(f"collect: wrote {', '.join(done) or 'nothing'} for tier {a.tier} under {a.root}")
    return 0 if done else 1


if __name__ == "__main__":
    raise SystemExit(main())

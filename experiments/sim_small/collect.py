"""Gather one `run.sh` results folder into the per-table experiment folders, next to the paper's numbers.

    python experiments/sim_small/collect.py RESULTS_DIR --tier small_h100 --machine "1x H100 80GB" [--root experiments]

RESULTS_DIR is what `run.sh` packs into results.tgz (PIPELINE=amc and/or baselines, merged into one folder):
`steering/`, `latent/`, `force/`, `closed_loop/` for AMC and `steering_<baseline>/`, `closed_loop_<baseline>/` for
the baselines. Writes `<root>/<table>/results/<tier>/`: `table.md` (ours beside the paper's, for the methods that
ran), the protocol's own markdown and PNGs, and a slim `table.json` (the per-intervention records stay in the run).
Nothing here computes a metric: the numbers are the protocols' JSON, copied.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

# Paper tables (amc.tex): steering Tab. steering, closed loop Tab. main, force Tab. force-ablation; "--" untested.
PAPER_STEERING = {
    "Fine-tuned pi0.5": {"Single": (50.5, 18.3, 18.1), "Dual": (37.1, 6.9, 8.1)},
    "LA4VLA-style": {"Single": (52.9, 31.7, 39.1), "Dual": (37.9, 13.2, 24.0)},
    "RSS": {"Single": (52.6, 39.2, 60.7), "Dual": (26.2, 9.7, 22.5)},
    "AMC": {"Single": (80.2, 74.5, 92.5), "Dual": (57.9, 39.1, 83.1)},
}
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
    "(single), 14.91 / 11.84 deg (dual); codebook separation 94.61 / 94.66 deg; z_M removed 8.9-10.3 %, shuffled " \
    "12.7-14.0 % RMS"  # fmt: skip

STEERING_RUNS = {"Fine-tuned pi0.5": "steering_pi05", "LA4VLA-style": "steering_la4vla", "RSS": "steering_rss",
                 "AMC": "steering"}  # fmt: skip
# (method, folder, the paper row it is compared with); AMC's closed loop runs the B2 checkpoint with the force route.
CLOSED_LOOP_RUNS = [
    ("Fine-tuned pi0.5", "closed_loop_pi05", "Fine-tuned pi0.5"),
    ("RSS", "closed_loop_rss", "RSS"),
    ("LA4VLA-style", "closed_loop_la4vla", "LA4VLA-style"),
    ("ForceVLA", "closed_loop_forcevla", "ForceVLA"),
    ("AMC (no force)", "closed_loop_noforce", "AMC"),
    ("AMC + Force", "closed_loop", "AMC + Force"),
]
TASKS = ("fruit", "fruit_ood", "plug", "vase")


def _fmt(x, nd=1) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def _load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def _copy(src: Path, dst: Path, names: tuple[str, ...]) -> list[str]:
    copied = []
    for n in names:
        if (src / n).is_file():
            shutil.copy2(src / n, dst / n)
            copied.append(n)
    return copied


def _write_table(out: Path, header: str, caption: str, columns: list[str], rows: list[str], slim: dict | None,
                 left: int = 1) -> bool:  # fmt: skip
    """table.md (header, caption, a markdown table of `columns`, the first `left` left-aligned, and `rows`) and
    table.json (`slim`, when given); False if there are no rows."""
    if not rows:
        return False
    align = "|" + "|".join("---" if i < left else "---:" for i in range(len(columns))) + "|"
    md = [header, "", caption, "", "| " + " | ".join(columns) + " |", align]
    (out / "table.md").write_text("\n".join(md + rows) + "\n")
    if slim is not None:
        (out / "table.json").write_text(json.dumps(slim, indent=1))
    return True


def _file_run(res: Path, out: Path, folder: str, names: tuple[str, ...]) -> None:
    (out / folder).mkdir(parents=True, exist_ok=True)
    _copy(res / folder, out / folder, names)


def steering(res: Path, out: Path, header: str) -> bool:
    rows, slim = [], {}
    for method, folder in STEERING_RUNS.items():
        d = _load(res / folder / "steering.json")
        if d is None:
            continue
        slim[method] = {"table": d["table"], "counts": d.get("counts")}
        for r in d["table"]:
            p = PAPER_STEERING[method][r["type"]]
            rows.append(
                f"| {method} | {r['type']} | {r['n']} | {_fmt(r['absolute'])} ({p[0]}) "
                f"| {_fmt(r['vs_empty'])} ({p[1]}) | {_fmt(r['pair_sep'])} ({p[2]}) | {r['n_pair']} |"
            )
        _file_run(res, out, folder, ("steering.md", "steering_paths.png", "eval_config.json"))
    cols = ["Method", "Atom type", "n", "Absolute", "Vs. Empty", "Pair sep.", "n (pair)"]
    caption = "Matched horizon-50 atomic steering at 10 mm / 2 deg (%): ours (paper)."
    return _write_table(out, header, caption, cols, rows, slim, left=2)


def closed_loop(res: Path, out: Path, header: str) -> bool:
    rows, slim = [], {}
    for method, folder, paper_row in CLOSED_LOOP_RUNS:
        d = _load(res / folder / "closed_loop.json")
        if d is None:
            continue
        trials = d["config"]["trials"]
        slim[method] = {"table": d["table"], "trials": trials}
        paper = dict(zip(TASKS, PAPER_CLOSED_LOOP[paper_row]))
        cells = [f"{_fmt(d['table'].get(t))} ({_fmt(paper[t])})" if t in d["table"] else f"- ({_fmt(paper[t])})"
                 for t in TASKS]  # fmt: skip
        rows.append(f"| {method} | {trials} | " + " | ".join(cells) + " |")
        _file_run(res, out, folder, ("closed_loop.md", "closed_loop.png", "eval_config.json"))
    cols = ["Method", "trials", "Fruit / multi-sort", "Fruit OOD", "Plug", "Vase"]
    caption = "Mean normalized task progress (%): ours (paper). Trials per task in the second column."
    return _write_table(out, header, caption, cols, rows, slim)


def force(res: Path, out: Path, header: str) -> bool:
    d = _load(res / "force" / "force_ablation.json")
    if d is None:
        return False
    rows = [f"| {r['condition']} | {r['joint_rad']:.4f} ({PAPER_FORCE[r['condition']][0]}) | "
            f"{r['tcp_mm']:.2f} ({PAPER_FORCE[r['condition']][1]}) |" for r in d["table"]]  # fmt: skip
    caption = f"Force-route ablation, suffix-length weighted RMSE, {d['n']} examples: ours (paper)."
    _write_table(out, header, caption, ["Force condition", "Joint (rad)", "TCP (mm)"], rows, None)
    _copy(res / "force", out, ("force_ablation.md", "force_ablation.json", "force_ablation.png", "eval_config.json"))
    return True


def latent(res: Path, out: Path, header: str) -> bool:
    if not (res / "latent" / "latent.md").is_file():
        return False
    body = (res / "latent" / "latent.md").read_text()
    (out / "table.md").write_text(f"{header}\n\n{body}\nPaper (real robot, 50k updates): {PAPER_LATENT}.\n")
    _copy(res / "latent", out, ("latent.json", "tsne_right.png", "tsne_left.png", "eval_config.json"))
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path)
    ap.add_argument("--tier", required=True, help="folder name, e.g. small_h100 or tiny_cpu")
    ap.add_argument("--machine", required=True, help="what ran it, quoted in each table")
    ap.add_argument("--note", default="", help="one line added under each table's header")
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1])
    a = ap.parse_args(argv)
    if not a.results.is_dir():
        raise SystemExit(f"collect: {a.results} is not a folder (unpack results.tgz first)")
    header = f"Tier `{a.tier}`, {a.machine}." + (f" {a.note}" if a.note else "")
    done = []
    for table, fn in (("steering", steering), ("latent", latent), ("force_ablation", force),
                      ("closed_loop", closed_loop)):  # fmt: skip
        out = a.root / table / "results" / a.tier
        out.mkdir(parents=True, exist_ok=True)
        if fn(a.results, out, header):
            done.append(table)
        elif not any(out.iterdir()):
            out.rmdir()
    for f in ("run.log",) + tuple(p.name for p in sorted(a.results.glob("loss_*.png"))):
        if (a.results / f).is_file():
            dst = a.root / "sim_small" / "results" / a.tier
            dst.mkdir(parents=True, exist_ok=True)
            shutil.copy2(a.results / f, dst / f)
    print(f"collect: wrote {', '.join(done) or 'nothing'} for tier {a.tier} under {a.root}")
    return 0 if done else 1


if __name__ == "__main__":
    raise SystemExit(main())

"""The fruit closed-loop table of `fruit_cpu.sh`: AMC (z_M) and fine-tuned pi0.5 on the same held-out layout seeds,
rebuilt from the runs' `records.jsonl.gz` (mean progress with 95% Student-t intervals, the paired exact sign test of
pi0.5 against AMC, full success with Wilson intervals; `amc_jax.eval.report.closed_loop_tier`), plus the replay
of the recorded training layouts per trial. Run from the repo root:

    python experiments/closed_loop/table.py --amc DIR --pi05 DIR [--amc-replay DIR --pi05-replay DIR] [--out FILE]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from amc_jax.eval.records import read_records
from amc_jax.eval.report import closed_loop_tier

AMC, PI = "AMC (force-free, z_M)", "Fine-tuned pi0.5"


def _load(path: str) -> tuple[dict, list[dict]]:
    return read_records(Path(path) / "records.jsonl.gz", protocol="closed_loop")


def build(amc: str, pi05: str, amc_replay: str | None = None, pi05_replay: str | None = None) -> str:
    runs = {AMC: (*_load(amc), None), PI: (*_load(pi05), AMC)}
    md, _ = closed_loop_tier(runs, ("fruit",))
    # fruit is scored by its final state: the milestone / final-state block of Plug and Vase has nothing to show
    head, _, tail = md.partition("Plug and Vase: milestones")
    md = head + tail[tail.index("Full success") :] if tail else md
    out = ["## Held-out layout seeds", "", md]
    if amc_replay and pi05_replay:
        out += ["## Replay of the recorded training layouts (progress per trial, %)", ""]
        for name, path in ((AMC, amc_replay), (PI, pi05_replay)):
            _, recs = _load(path)
            prog = [round(100 * r[f"progress_{r['primary']}"]) for r in recs]
            out.append(f"- {name}: mean {sum(prog) / max(len(prog), 1):.1f} of {len(prog)}: {prog}")
        out.append("")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--amc", required=True)
    p.add_argument("--pi05", required=True)
    p.add_argument("--amc-replay")
    p.add_argument("--pi05-replay")
    p.add_argument("--out")
    a = p.parse_args(argv)
    text = build(a.amc, a.pi05, a.amc_replay, a.pi05_replay)
    print(text)
    if a.out:
        Path(a.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

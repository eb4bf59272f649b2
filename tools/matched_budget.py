"""Steps and batch of a baseline run matched to AMC stages: same updates, same samples (batch x steps).

    python tools/matched_budget.py --variant tiny --dataset DIR --stage zt=250 --stage zm=250 [--set k=v ...]
    # -> "500 8": the baseline trains 500 updates at batch 8, i.e. z_T + z_M's 500 updates and 4,000 samples

Each `--stage NAME=STEPS` is the AMC stage config `configs/NAME.py:variant=V,dataset=D,steps=STEPS` with the same
`--set` overrides the pipeline passes to every training run (so a batch_size override counts on both sides). The
output is `STEPS BATCH` on one line (`experiments/sim_small/run.sh` reads it); `--explain` adds the stage budgets on
stderr. An error when samples / updates is not an integer (no single run can match both).
"""

from __future__ import annotations

import argparse
import sys

from amc_jax.config import load_config
from amc_jax.conventions import STAGES
from amc_jax.eval.budget import Budget
from amc_jax.eval.budget import BudgetError
from amc_jax.eval.budget import matched_run
from amc_jax.eval.budget import total
from amc_jax.training.train_config import MODEL_VARIANTS


def stage_budgets(variant: str, dataset: str, stages: list[tuple[str, int]], overrides: list[str]) -> list[Budget]:
    out = []
    for name, steps in stages:
        if name not in STAGES:
            raise SystemExit(f"matched_budget: unknown stage {name!r}; choose from {STAGES}")
        arg = f"variant={variant},steps={steps}" + (f",dataset={dataset}" if dataset else "")
        cfg = load_config(f"configs/{name}.py:{arg}", overrides)
        out.append(Budget.of(cfg.num_steps, cfg.batch_size))
    return out


def _stage(text: str) -> tuple[str, int]:
    name, sep, steps = text.partition("=")
    if not sep or not steps.isdigit() or int(steps) < 1:
        raise argparse.ArgumentTypeError(f"--stage takes NAME=STEPS with STEPS >= 1, got {text!r}")
    return name, int(steps)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", required=True, choices=MODEL_VARIANTS)  # a usage error (exit 2), not a traceback
    ap.add_argument("--dataset", default="")
    ap.add_argument("--stage", dest="stages", action="append", type=_stage, required=True, metavar="NAME=STEPS")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--explain", action="store_true")
    a = ap.parse_args(argv)
    budgets = stage_budgets(a.variant, a.dataset, a.stages, a.overrides)
    target = total(budgets)
    try:
        steps, batch = matched_run(target)
    except BudgetError as e:
        raise SystemExit(f"matched_budget: {e}") from None
    if a.explain:
        parts = ", ".join(f"{n}: {b}" for (n, _), b in zip(a.stages, budgets))
        print(f"matched to {target} ({parts}): {steps} steps at batch {batch}", file=sys.stderr)
    print(steps, batch)
    return 0


if __name__ == "__main__":
    from amc_jax import entry

    sys.exit(entry.run(main, prog="tools/matched_budget.py"))

"""Training budgets of the compared checkpoints: updates and samples (batch x updates), summed along `init_from`.

A comparison is matched when the baseline saw as many updates and as many samples as the AMC checkpoint it is
compared with (issue 17): steering and the force-free closed loop compare with the z_M checkpoint (z_T + z_M),
AMC + Force and the force ablation with B2 (z_T + z_M + B1 + B2). `matched_run` turns a target budget into the
(steps, batch) of one baseline run; `checkpoint_budget` reads what a checkpoint actually got (the committed step
of every stage in its `init_from` chain, so a stage cut short by a time limit shows), which every table prints.

Pretrained weights (`openpi_params`) are not counted: both sides start from the same backbone.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable
from pathlib import Path

from amc_jax.training.checkpoints import CheckpointError
from amc_jax.training.checkpoints import load_assets

__all__ = ["Budget", "BudgetError", "checkpoint_budget", "describe", "matched_run", "total"]


class BudgetError(ValueError):
    """A budget that cannot be matched or read."""


@dataclasses.dataclass(frozen=True)
class Budget:
    updates: int
    samples: int

    def __post_init__(self):
        if self.updates < 0 or self.samples < 0:
            raise BudgetError(f"a budget counts non-negative updates and samples, got {self}")

    @classmethod
    def of(cls, steps: int, batch: int) -> Budget:
        return cls(int(steps), int(steps) * int(batch))

    def __add__(self, other: Budget) -> Budget:
        return Budget(self.updates + other.updates, self.samples + other.samples)

    def __str__(self) -> str:
        return f"{self.updates} updates / {self.samples} samples"


def total(budgets: Iterable[Budget]) -> Budget:
    out = Budget(0, 0)
    for b in budgets:
        out = out + b
    return out


def matched_run(target: Budget) -> tuple[int, int]:
    """(steps, batch) of one run with exactly the target's updates and samples; an error when the mean batch
    samples / updates is not an integer (pick stage steps that make it one, or train the baseline in segments)."""
    if target.updates < 1:
        raise BudgetError(f"cannot match a budget of {target.updates} updates")
    batch, rest = divmod(target.samples, target.updates)
    if rest or batch < 1:
        raise BudgetError(
            f"{target} has a mean batch of {target.samples / target.updates:.3f}: no single run of integer batch "
            "matches both updates and samples; change the stage steps or batches so that samples / updates is an "
            "integer"
        )
    return target.updates, batch


def _chain_entry(path: Path) -> dict:
    step, assets = load_assets(path)
    cfg = (assets or {}).get("config")
    if not cfg:
        raise BudgetError(f"checkpoint {path} stores no config asset: its batch size (and so its budget) is unknown")
    return {"workdir": str(path), "name": cfg.get("name"), "stage": cfg.get("stage"), "route": cfg.get("route"),
            "step": int(step), "num_steps": int(cfg["num_steps"]), "batch_size": int(cfg["batch_size"]),
            "init_from": cfg.get("init_from") or None}  # fmt: skip


def checkpoint_budget(path: str | os.PathLike, max_depth: int = 16) -> dict:
    """{"updates", "samples", "complete", "chain"} of a checkpoint: its committed step x batch plus, recursively, its
    `init_from` stages' (chain: newest first, each {workdir, name, stage, route, step, num_steps, batch_size}).
    complete: every stage reached its configured num_steps."""
    chain, seen = [], set()
    cur: str | os.PathLike | None = path
    while cur:
        p = Path(cur).absolute()
        if p in seen or len(chain) >= max_depth:
            seen_dirs = [c["workdir"] for c in chain]
            raise BudgetError(f"init_from chain of {path} loops or is deeper than {max_depth}: {seen_dirs}")
        seen.add(p)
        try:
            entry = _chain_entry(p)
        except CheckpointError as e:
            raise BudgetError(f"budget of {path}: stage {p} of its init_from chain cannot be read ({e})") from e
        chain.append(entry)
        cur = entry["init_from"]
    b = total(Budget.of(c["step"], c["batch_size"]) for c in chain)
    return {"updates": b.updates, "samples": b.samples, "complete": all(c["step"] == c["num_steps"] for c in chain),
            "chain": chain}  # fmt: skip


def describe(budget: dict | None) -> str:
    """ "U / S" for a table cell ("?" when the budget could not be read, "*" marks a stage cut short)."""
    if not budget or budget.get("updates") is None:
        return "?"
    mark = "" if budget.get("complete", True) else "*"
    return f"{budget['updates']} / {budget['samples']}{mark}"

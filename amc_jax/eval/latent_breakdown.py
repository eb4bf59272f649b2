"""The latent analysis broken down by episode family and by atom, from its records alone (issue 27, item 3).

A per-arm accuracy pools rows of atomic episodes (one atom per segment, the prompt names it) with rows of task
episodes (a native subtask text that covers the moving and the holding phase); the two fail for different reasons,
so the table gives them apart. Rows of one episode share its state path and scene and are not independent samples:
each accuracy carries a 95% Wilson interval counted in rows and one counted in episodes (n = the number of episodes
behind the rows, an effective sample size, as `amc_jax.eval.grounding.by_family`).

Inputs are `latent.direction_records` records: {"record": "direction", "arm", "kind": "single" | "dual",
"atoms", "hit", "angle_deg", "cos" (13,), and, where the run knew them, "episode", "family"}.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from amc_jax.atoms import ARMS
from amc_jax.atoms import ATOM_NAMES
from amc_jax.eval import stats

__all__ = ["TASK", "by_family", "breakdown_markdown", "direction_hits", "per_atom"]

TASK = "task episodes"  # the pooled row of every non-atomic family


def _directions(records: Sequence[dict], arm: str, kind: str) -> list[dict]:
    return [r for r in records if r.get("record") == "direction" and r["arm"] == arm and r["kind"] == kind]


def direction_hits(records: Sequence[dict], kind: str = "single") -> dict[tuple[str, int], bool]:
    """(arm, frame) -> hit of every direction record of `kind`: the key that pairs two checkpoints' records on the
    same held-out rows (exact McNemar tests across runs or against another reader)."""
    return {(r["arm"], int(r["frame"])): bool(r["hit"]) for r in records
            if r.get("record") == "direction" and r["kind"] == kind}  # fmt: skip


def _cell(rs: list[dict]) -> dict:
    n = len(rs)
    k = int(sum(bool(r["hit"]) for r in rs))
    acc = k / n
    episodes = {r["episode"] for r in rs if "episode" in r}
    n_ep = len(episodes)
    return {"n": n, "episodes": n_ep, "acc": acc, "angle_deg": float(np.mean([r["angle_deg"] for r in rs])),
            "ci_rows": list(stats.wilson_interval(k, n)),
            "ci_episodes": list(stats.wilson_interval(round(acc * n_ep), n_ep)) if n_ep else None}  # fmt: skip


def by_family(records: Sequence[dict], kind: str = "single") -> dict:
    """{arm: {family: cell}} for every family the records name, plus TASK (every family but "atomic") where more
    than one task family is present; cell: n rows, episodes, acc (hit rate), angle_deg, ci_rows, ci_episodes.
    {} when the records carry no family (a run without frame metadata)."""
    out = {}
    for arm in ARMS:
        rs = [r for r in _directions(records, arm, kind) if "family" in r]
        fams = sorted({r["family"] for r in rs}, key=lambda f: (f != "atomic", f))
        cells = {f: _cell([r for r in rs if r["family"] == f]) for f in fams}
        task = [r for r in rs if r["family"] != "atomic"]
        if len([f for f in fams if f != "atomic"]) > 1:
            cells[TASK] = _cell(task)
        if cells:
            out[arm] = cells
    return out


def per_atom(records: Sequence[dict]) -> dict:
    """Single-atom records by target atom: {arm: {atom name: {n, episodes, acc, angle_deg, read_as: [(name, count),
    ...] most frequent first}}}: which atoms fail, and as which code they are read (the nearest code's name)."""
    out = {}
    for arm in ARMS:
        rs = _directions(records, arm, "single")
        atoms = {}
        for t in sorted({int(r["atoms"][0]) for r in rs}):
            sub = [r for r in rs if int(r["atoms"][0]) == t]
            read = np.array([int(np.argmax(r["cos"])) for r in sub])
            names, counts = np.unique(read, return_counts=True)
            order = np.argsort(-counts, kind="stable")
            cell = {k: v for k, v in _cell(sub).items() if k in ("n", "episodes", "acc", "angle_deg")}
            atoms[ATOM_NAMES[t]] = {**cell, "read_as": [(ATOM_NAMES[int(names[i])], int(counts[i])) for i in order]}
        if atoms:
            out[arm] = atoms
    return out


def _pct(ci) -> str:
    return "-" if ci is None else f"[{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]"


def breakdown_markdown(families: dict, atoms: dict, dual_families: dict | None = None) -> str:
    """The two tables of the breakdown (families: `by_family` of single records, dual_families of dual ones)."""
    lines = []
    for title, table, what in (("single: nearest-code accuracy", families, "single"),
                               ("dual: top-2 accuracy", dual_families or {}, "dual")):  # fmt: skip
        if not table:
            continue
        lines += [f"#### By episode family, {title}", "",
                  "| Arm | family | rows | episodes | acc (%) | [rows] | [episodes] | angle (deg) |",
                  "|---|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
        for arm, cells in table.items():
            for fam, c in cells.items():
                lines.append(f"| {arm} | {fam} | {c['n']} | {c['episodes']} | {100 * c['acc']:.1f} | "
                             f"{_pct(c['ci_rows'])} | {_pct(c['ci_episodes'])} | {c['angle_deg']:.2f} |")  # fmt: skip
        lines += ["", f"({what} rows; [95% Wilson interval] counted in rows and in episodes.)", ""]
    if atoms:
        lines += ["#### By atom, single", "", "| Arm | atom | rows | episodes | acc (%) | read as |",
                  "|---|---|---:|---:|---:|---|"]  # fmt: skip
        for arm, cells in atoms.items():
            for name, c in cells.items():
                read = ", ".join(f"{p} {k}" for p, k in c["read_as"][:3])
                lines.append(f"| {arm} | {name} | {c['n']} | {c['episodes']} | {100 * c['acc']:.1f} | {read} |")
        lines.append("")
    return "\n".join(lines)

"""Grounding diagnostics (issue 16, item 5): does the coordinate name the labelled atom, after z_T and after z_M?

Two views of the same held-out rows (split "heldout": episodes training never reads), per arm:

  zt   the vision-free direction on the row's atomic prompt (what z_T trains and what the z_M teacher is);
  zm   the full-observation direction d_M on the row's native subtask prompt (what conditions the action expert).

For single-atom rows: nearest-code accuracy (the max-cosine code is the labelled atom) with its 95% Wilson interval
and the mean angle to the target code; hold rows (target: the hold code) are reported apart, since counting them
inflates accuracy (they dominate the labelled rows of task episodes). `grounding_curve` evaluates every checkpoint
of a stage directory, and `plot_curves` draws accuracy and angle against updates (the quickstart saves it as
WORKDIR/grounding_curves.png).

The oracle of the issue (feed the label's code as the coordinate, to separate grounding from execution) is
`oracle_directions`: the unit code of each row's labelled atom, for `AMCPolicy.coordinates(d_override=...)`.

Axis legend: N rows, Z latent width, M atoms (13), arm axis 2 = [right, left].
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path

import jax
import numpy as np

from amc_jax.atoms import ARMS
from amc_jax.atoms import HOLD
from amc_jax.conventions import LabelKind
from amc_jax.eval import metrics as M
from amc_jax.eval.stats import wilson_interval
from amc_jax.training import checkpoints as ck

__all__ = ["VIEWS", "directions", "grounding_curve", "grounding_report", "oracle_directions", "plot_curves",
           "view_data_config"]  # fmt: skip

VIEWS = ("zt", "zm")


def view_data_config(data, view: str):
    """The data config of a view: z_T's (label prompt, atomic-label rows, no images) or z_M's (native prompt, full
    observation, atomic-label rows); no augmentation."""
    if view not in VIEWS:
        raise ValueError(f"grounding view must be one of {VIEWS}, got {view!r}")
    kinds = (int(LabelKind.SINGLE), int(LabelKind.HOLD))
    if view == "zt":
        return data.replace(prompt_source="label", row_label_kinds=kinds, vision=False, augment=False,
                            prompt_dropout=0.0)  # fmt: skip
    return data.replace(prompt_source="subtask", row_label_kinds=kinds, augment=False, prompt_dropout=0.0)


def directions(policy, params, batches: Iterable[dict], *, vision: bool, max_rows: int | None = None) -> dict:
    """d (N, 2, Z), label_kind (N, 2), label_weights (N, 2, M) of the batches (a `model_view.Policy`)."""
    fn = jax.jit(lambda p, b: policy.coordinates(p, policy.encode(p, b, vision=vision)).d)
    out = {"d": [], "label_kind": [], "label_weights": []}
    n = 0
    for b in batches:
        out["d"].append(np.asarray(fn(params, b), np.float64))
        out["label_kind"].append(np.asarray(b["label_kind"]))
        out["label_weights"].append(np.asarray(b["label_weights"], np.float64))
        n += len(out["d"][-1])
        if max_rows is not None and n >= max_rows:
            break
    if not out["d"]:
        raise ValueError("grounding: the split holds no row with a single or hold FK label")
    return {k: np.concatenate(v)[:max_rows] for k, v in out.items()}


def _unit(x):
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def grounding_report(d: np.ndarray, kind: np.ndarray, weights: np.ndarray, codebook: np.ndarray) -> dict:
    """Per arm: n, nearest-code accuracy (+ Wilson 95%) and mean angle on single rows; the same on hold rows."""
    cb = _unit(np.asarray(codebook, np.float64))
    rep = {}
    for a, arm in enumerate(ARMS):
        r = {}
        for name, k in (("single", LabelKind.SINGLE), ("hold", LabelKind.HOLD)):
            rows = kind[:, a] == k
            n = int(rows.sum())
            r[f"n_{name}"] = n
            if not n:
                r[f"{name}_acc"], r[f"{name}_acc_ci"], r[f"{name}_angle_deg"] = math.nan, (math.nan, math.nan), math.nan
                continue
            tgt = np.argmax(weights[rows, a], axis=-1) if k == LabelKind.SINGLE else np.full(n, HOLD)
            acc = M.nearest_code_accuracy(d[rows, a], cb[a], tgt)
            r[f"{name}_acc"] = acc
            r[f"{name}_acc_ci"] = wilson_interval(round(acc * n), n)
            r[f"{name}_angle_deg"] = float(np.mean(M.angles_deg(d[rows, a], cb[a][tgt])))
        rep[arm] = r
    return rep


def summary_line(rep: dict, label: str) -> str:
    parts = []
    for arm in ARMS:
        r = rep[arm]
        lo, hi = r["single_acc_ci"]
        parts.append(
            f"{arm} single {100 * r['single_acc']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}] of {r['n_single']} "
            f"({r['single_angle_deg']:.0f} deg), hold {100 * r['hold_acc']:.0f}% of {r['n_hold']}"
        )
    return f"{label} nearest-code accuracy (held-out): " + "; ".join(parts)


def oracle_directions(weights: np.ndarray, kind: np.ndarray, codebook: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """The labelled atom's unit code per row and arm (single / hold rows), `fallback` (N, 2, Z) elsewhere."""
    cb = _unit(np.asarray(codebook, np.float64))
    atom = np.where(kind == LabelKind.HOLD, HOLD, np.argmax(weights, axis=-1))  # (N, 2)
    code = np.stack([cb[a][atom[:, a]] for a in range(len(ARMS))], axis=1)
    use = np.isin(kind, (LabelKind.SINGLE, LabelKind.HOLD))[..., None]
    return np.where(use, code, fallback)


def grounding_curve(policy, stage_dir: str | Path, batches_fn, codebook_fn, *, vision: bool,
                    start_params=None) -> list[dict]:  # fmt: skip
    """`grounding_report` at every kept checkpoint of `stage_dir` (ascending steps), preceded by step 0 when
    `start_params` (the stage's initial params) is given: [{"step", "report"}, ...].

    `batches_fn()` gives a fresh iterable of the view's batches, `codebook_fn(params)` the (2, M, Z) codebook."""
    out = []
    ckpt = ck.Checkpointer(Path(stage_dir) / "checkpoints", async_save=False)
    try:
        steps = ckpt.all_steps()
    finally:
        ckpt.close()
    points = ([(0, start_params)] if start_params is not None else []) + [(s, None) for s in steps]
    for step, params in points:
        if params is None:
            params, _ = ck.load_params(stage_dir, step=step)
        data = directions(policy, params, batches_fn(), vision=vision)
        rep = grounding_report(data["d"], data["label_kind"], data["label_weights"], codebook_fn(params))
        out.append({"step": int(step), "report": rep})
    return out


def plot_curves(curves: dict[str, list[dict]], path: str | Path) -> Path:
    """Accuracy and angle on single-atom rows against updates, one line per (curve, arm); hold accuracy dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
    offset = 0
    for name, pts in curves.items():
        if not pts:
            continue
        steps = [offset + p["step"] for p in pts]
        for arm in ARMS:
            acc = [100 * p["report"][arm]["single_acc"] for p in pts]
            hold = [100 * p["report"][arm]["hold_acc"] for p in pts]
            ang = [p["report"][arm]["single_angle_deg"] for p in pts]
            (line,) = ax1.plot(steps, acc, marker="o", label=f"{name} {arm} single")
            ax1.plot(steps, hold, ls="--", color=line.get_color(), alpha=0.6, label=f"{name} {arm} hold")
            ax2.plot(steps, ang, marker="o", color=line.get_color(), label=f"{name} {arm}")
        offset = steps[-1]
    ax1.set(xlabel="updates (stages back to back)", ylabel="nearest-code accuracy (%)", ylim=(-2, 102),
            title="held-out single-atom rows (hold dashed)")  # fmt: skip
    ax2.set(xlabel="updates (stages back to back)", ylabel="angle to target code (deg)", title="single-atom rows")
    ax1.legend(fontsize=6)
    ax2.legend(fontsize=6)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

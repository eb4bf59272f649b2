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
from amc_jax.atoms import ATOM_NAMES
from amc_jax.atoms import HOLD
from amc_jax.conventions import LabelKind
from amc_jax.eval import metrics as M
from amc_jax.eval.stats import wilson_interval
from amc_jax.training import checkpoints as ck

__all__ = ["VIEWS", "by_family", "directions", "family_lines", "grounding_curve", "grounding_report",
           "oracle_directions", "per_atom", "per_atom_lines", "plot_curves", "view_data_config"]  # fmt: skip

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
    """d (N, 2, Z), label_kind (N, 2), label_weights (N, 2, M) and, where batches carry it, frame_index (N,) of the
    batches (a `model_view.Policy`)."""
    fn = jax.jit(lambda p, b: policy.coordinates(p, policy.encode(p, b, vision=vision)).d)
    out = {"d": [], "label_kind": [], "label_weights": [], "frame_index": []}
    n = 0
    for b in batches:
        out["d"].append(np.asarray(fn(params, b), np.float64))
        out["label_kind"].append(np.asarray(b["label_kind"]))
        out["label_weights"].append(np.asarray(b["label_weights"], np.float64))
        if "frame_index" in b:
            out["frame_index"].append(np.asarray(b["frame_index"]))
        n += len(out["d"][-1])
        if max_rows is not None and n >= max_rows:
            break
    if not out["d"]:
        raise ValueError("grounding: the split holds no row with a single or hold FK label")
    return {k: np.concatenate(v)[:max_rows] for k, v in out.items() if v}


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


def per_atom(d: np.ndarray, kind: np.ndarray, weights: np.ndarray, codebook: np.ndarray,
             groups: np.ndarray | None = None) -> dict:  # fmt: skip
    """Single-atom rows by target atom, per arm: {arm: {atom name: {n, acc, predicted: [(name, count), ...], groups}}}.

    Where the accuracy of `grounding_report` falls short, this says which atoms fail and what they are read as.
    `groups` (N,), e.g. each row's episode, counts the independent groups behind each atom's rows: rows of one
    episode share its state path, so an atom seen in one held-out episode is one sample, however many rows it has.
    """
    cb = _unit(np.asarray(codebook, np.float64))
    out = {}
    for a, arm in enumerate(ARMS):
        rows = kind[:, a] == LabelKind.SINGLE
        tgt = np.argmax(weights[rows, a], axis=-1)
        pred = np.argmax(_unit(np.asarray(d[rows, a], np.float64)) @ cb[a].T, axis=-1)
        g = None if groups is None else np.asarray(groups)[rows]
        arm_out = {}
        for t in np.unique(tgt):
            m = tgt == t
            names, counts = np.unique(pred[m], return_counts=True)
            order = np.argsort(-counts, kind="stable")
            arm_out[ATOM_NAMES[t]] = {
                "n": int(m.sum()),
                "acc": float(np.mean(pred[m] == t)),
                "predicted": [(ATOM_NAMES[names[i]], int(counts[i])) for i in order],
                "groups": None if g is None else int(len(np.unique(g[m]))),
            }
        out[arm] = arm_out
    return out


def by_family(d: np.ndarray, kind: np.ndarray, weights: np.ndarray, codebook: np.ndarray, episodes: np.ndarray,
              families: np.ndarray) -> dict:  # fmt: skip
    """Single-atom nearest-code accuracy per arm and episode family (e.g. atomic vs task episodes):
    {arm: {family: {n, episodes, acc, ci_rows, ci_episodes}}}.

    Rows of one episode share its state path and scene, so they are not independent samples: `ci_episodes` is the
    95% Wilson interval of the same accuracy with n = the number of episodes behind the rows (an effective sample
    size), beside `ci_rows` counted in rows."""
    cb = _unit(np.asarray(codebook, np.float64))
    episodes, families = np.asarray(episodes), np.asarray(families)
    out = {}
    for a, arm in enumerate(ARMS):
        single = kind[:, a] == LabelKind.SINGLE
        arm_out = {}
        for fam in sorted(set(families[single].tolist())):
            m = single & (families == fam)
            n = int(m.sum())
            tgt = np.argmax(weights[m, a], axis=-1)
            acc = M.nearest_code_accuracy(d[m, a], cb[a], tgt)
            n_ep = int(len(np.unique(episodes[m])))
            arm_out[fam] = {"n": n, "episodes": n_ep, "acc": acc, "ci_rows": wilson_interval(round(acc * n), n),
                            "ci_episodes": wilson_interval(round(acc * n_ep), n_ep)}  # fmt: skip
        out[arm] = arm_out
    return out


def family_lines(table: dict) -> list[str]:
    """One line per arm: `atomic 100% of 165 rows [98, 100] / 12 episodes [76, 100]; task ...`."""
    lines = []
    for arm, fams in table.items():
        parts = []
        for fam, r in fams.items():
            (lo, hi), (elo, ehi) = r["ci_rows"], r["ci_episodes"]
            parts.append(f"{fam} {100 * r['acc']:.0f}% of {r['n']} rows [{100 * lo:.0f}, {100 * hi:.0f}] / "
                         f"{r['episodes']} episodes [{100 * elo:.0f}, {100 * ehi:.0f}]")  # fmt: skip
        lines.append(f"{arm}: " + "; ".join(parts))
    return lines


def per_atom_lines(table: dict) -> list[str]:
    """One line per arm: `+x 46% of 35 (1 ep; read as +rz 19, +x 16)` for each target atom."""
    lines = []
    for arm, atoms_ in table.items():
        parts = []
        for name, r in atoms_.items():
            ep = "" if r["groups"] is None else f"{r['groups']} ep; "
            read = ", ".join(f"{p} {c}" for p, c in r["predicted"][:2])
            parts.append(f"{name} {100 * r['acc']:.0f}% of {r['n']} ({ep}read as {read})")
        lines.append(f"{arm}: " + "; ".join(parts))
    return lines


def summary_line(rep: dict, label: str, split: str = "held-out") -> str:
    parts = []
    for arm in ARMS:
        r = rep[arm]
        lo, hi = r["single_acc_ci"]
        parts.append(
            f"{arm} single {100 * r['single_acc']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}] of {r['n_single']} "
            f"({r['single_angle_deg']:.0f} deg), hold {100 * r['hold_acc']:.0f}% of {r['n_hold']}"
        )
    return f"{label} nearest-code accuracy ({split}): " + "; ".join(parts)


def oracle_directions(weights: np.ndarray, kind: np.ndarray, codebook: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """The labelled atom's unit code per row and arm (single / hold rows), `fallback` (N, 2, Z) elsewhere."""
    cb = _unit(np.asarray(codebook, np.float64))
    atom = np.where(kind == LabelKind.HOLD, HOLD, np.argmax(weights, axis=-1))  # (N, 2)
    code = np.stack([cb[a][atom[:, a]] for a in range(len(ARMS))], axis=1)
    use = np.isin(kind, (LabelKind.SINGLE, LabelKind.HOLD))[..., None]
    return np.where(use, code, fallback)


def grounding_curve(policy, stage_dir: str | Path, batches_fn, codebook_fn, *, vision: bool,
                    start_params=None, episode_of=None, family_of=None) -> list[dict]:  # fmt: skip
    """`grounding_report` at every kept checkpoint of `stage_dir` (ascending steps), preceded by step 0 when
    `start_params` (the stage's initial params) is given: [{"step", "report"}, ...]; the last point also carries
    "per_atom" (`per_atom`, episodes counted through `episode_of(frame_index)` when given) and, with `family_of`
    (episode -> family) too, "by_family" (`by_family`: atomic vs task episodes, intervals in rows and episodes).

    `batches_fn()` gives a fresh iterable of the view's batches, `codebook_fn(params)` the (2, M, Z) codebook."""
    out = []
    ckpt = ck.Checkpointer(Path(stage_dir) / "checkpoints", async_save=False)
    try:
        steps = ckpt.all_steps()
    finally:
        ckpt.close()
    points = ([(0, start_params)] if start_params is not None else []) + [(s, None) for s in steps]
    for i, (step, params) in enumerate(points):
        if params is None:
            params, _ = ck.load_params(stage_dir, step=step)
        data = directions(policy, params, batches_fn(), vision=vision)
        cb = codebook_fn(params)
        out.append({"step": int(step), "report": grounding_report(data["d"], data["label_kind"], data["label_weights"],
                                                                  cb)})  # fmt: skip
        if i == len(points) - 1:
            groups = None
            if episode_of is not None and "frame_index" in data:
                groups = np.array([episode_of(int(f)) for f in data["frame_index"]])
            out[-1]["per_atom"] = per_atom(data["d"], data["label_kind"], data["label_weights"], cb, groups)
            if groups is not None and family_of is not None:
                fams = np.array([family_of(int(e)) for e in groups])
                out[-1]["by_family"] = by_family(data["d"], data["label_kind"], data["label_weights"], cb, groups,
                                                 fams)  # fmt: skip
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

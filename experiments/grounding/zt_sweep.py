"""z_T grounding sweep (issue 16, item 6): what does the tiny z_T need to name the atom of held-out rows?

Each variant trains the z_T stage alone from the random init on the quickstart's dataset through the real trainer
(atomic label prompts, atomic-label rows, vision withheld) and evaluates every kept checkpoint with
`amc_jax.eval.grounding` on the held-out split (single-atom rows; hold apart) and, to separate fitting from
generalization, on the first rows of the training split. Variants change batch, updates and learning rate.

    python -m amc_jax.quickstart --workdir runs/quickstart --steps 1 --no-eval     # only to build data + labels
    python experiments/grounding/zt_sweep.py --data runs/quickstart/data --out runs/zt_sweep [--only A,B]

Writes one JSON line per (variant, checkpoint) to OUT/results.jsonl. Results: experiments/grounding/README.md.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import amc_jax._env  # noqa: F401  (the CPU XLA flag must be set before jax is first imported, below)

# isort: split
import numpy as np

from amc_jax.config import load_config
from amc_jax.data import make_dataset
from amc_jax.eval import grounding
from amc_jax.eval.latent import codebooks
from amc_jax.lerobot import LeRobotDataset
from amc_jax.nn.routes import build_model
from amc_jax.train import train
from amc_jax.training.model_view import LinenPolicy

# name -> (batch, updates, peak lr[, extra --set overrides])
VARIANTS = {
    "A": (8, 300, 1e-3),  # the tiny z_T recipe of the last quickstart
    "B": (8, 600, 3e-3),
    "C": (32, 300, 3e-3),
    "D": (32, 600, 3e-3),
    "E": (16, 600, 3e-3),
    "F": (32, 600, 1e-2),
    # issue 27 lead 5: the codebook's rate apart from the heads' (optim.lr_scale); C is the default z_T
    "C_cb0.03": (32, 300, 3e-3, ("optim.lr_scale=(('amc/codebook', 0.03),)",)),
    "C_cb0.1": (32, 300, 3e-3, ("optim.lr_scale=(('amc/codebook', 0.1),)",)),
    "C_cb0.3": (32, 300, 3e-3, ("optim.lr_scale=(('amc/codebook', 0.3),)",)),
    "C_cb3": (32, 300, 3e-3, ("optim.lr_scale=(('amc/codebook', 3.0),)",)),
    # the codebook held at its draw while the heads first align to it, then trained at the base rate
    "C_hold100": (32, 300, 3e-3, ("optim.lr_scale=(('amc/codebook', 0.0),)", "optim.lr_scale_steps=100")),
    "D_hold100": (32, 600, 3e-3, ("optim.lr_scale=(('amc/codebook', 0.0),)", "optim.lr_scale_steps=100")),
}
EVAL_BATCH = 32
TRAIN_ROWS = 320  # training-split rows evaluated (fit, not generalization)


def run_variant(name: str, data: Path, out: Path) -> list[dict]:
    batch, steps, lr, *extra = VARIANTS[name]
    extra = list(extra[0]) if extra else []
    save = max(steps // 3, 1)
    cfg = load_config(
        f"zt.py:tiny,dataset={data},steps={steps},batch={batch}",
        [f"peak_lr={lr}", f"min_lr={lr / 10}", f"save_interval={save}", f"keep_checkpoints={10}", "progress=false",
         *extra],
    )  # fmt: skip
    workdir = out / name
    t0 = time.time()
    train(cfg, workdir)  # resumes (a no-op when the run is complete): rerunning re-evaluates only
    secs = time.time() - t0
    model, _, _ = build_model(cfg)
    policy = LinenPolicy(model)
    dcfg = grounding.view_data_config(cfg.data, "zt")
    dataset = LeRobotDataset(str(data))
    rows = []
    for split, limit in (("heldout", None), ("train", TRAIN_ROWS)):

        def batches(split=split):
            return make_dataset(dcfg, split=split, train=False, num_epochs=1, global_batch=EVAL_BATCH)

        pts = grounding.grounding_curve(policy, workdir, batches, codebooks, vision=False,
                                        episode_of=dataset.episode_of)  # fmt: skip
        if limit is not None:
            pts = pts[-1:]  # the training-split fit of the last checkpoint only
        for p in pts:
            row = {"variant": name, "batch": batch, "updates": steps, "lr": lr, "split": split, "step": p["step"],
                   "train_s": round(secs, 1), "overrides": extra}  # fmt: skip
            if split == "heldout":
                row["codebook"] = codebook_geometry(workdir, p["step"])
            for arm, r in p["report"].items():
                row[arm] = {k: r[k] for k in ("single_acc", "single_acc_ci", "n_single", "single_angle_deg",
                                              "hold_acc", "n_hold")}  # fmt: skip
            if "per_atom" in p:
                row["per_atom"] = p["per_atom"]
            rows.append(row)
            line = grounding.summary_line(p["report"], "step " + str(p["step"]), split)
            print(f"[zt_sweep] {name} {split} {line}", flush=True)
            for arm, g in row.get("codebook", {}).items():
                print(f"[zt_sweep]   codebook {arm}: separation {g['separation_init_deg']:.1f} -> "
                      f"{g['separation_deg']:.1f} deg, |mean code| {g['mean_code_norm_init']:.2f} -> "
                      f"{g['mean_code_norm']:.2f}, opposite pairs {g['opposite_pair_deg']}", flush=True)  # fmt: skip
            for line in grounding.per_atom_lines(p.get("per_atom", {})):
                print(f"[zt_sweep]   {line}", flush=True)
    return rows


def codebook_geometry(workdir: Path, step: int) -> dict:
    """Per arm at checkpoint `step`: mean pairwise separation at the draw and now, the norm of the mean code (0 for
    a centred codebook, the simplex; it grows when the codes drift together), and the angle of each opposite pair
    (+x/-x, ..., +rz/-rz): the pairs steering must tell apart."""
    from amc_jax.atoms import ARMS
    from amc_jax.atoms import ATOM_NAMES
    from amc_jax.eval.metrics import codebook_change
    from amc_jax.training.checkpoints import load_params
    from amc_jax.training.codebook_record import codebook_of
    from amc_jax.training.codebook_record import initial_codebook

    params, assets = load_params(workdir / "checkpoints" / str(step))
    cb = codebook_of(params)
    cb = cb / np.linalg.norm(cb, axis=-1, keepdims=True)
    init = initial_codebook(assets)
    out = {}
    for a, arm in enumerate(ARMS):
        ch = codebook_change(init[a], cb[a])
        opp = {}
        for k, n in enumerate(ATOM_NAMES):
            if n.startswith("+") and ("-" + n[1:]) in ATOM_NAMES:
                j = ATOM_NAMES.index("-" + n[1:])
                opp[n[1:]] = round(float(np.degrees(np.arccos(np.clip(cb[a, k] @ cb[a, j], -1, 1)))), 1)
        out[arm] = {**{k: round(v, 3) for k, v in ch.items()}, "mean_code_norm": round(float(np.linalg.norm(
            cb[a].mean(0))), 3), "mean_code_norm_init": round(float(np.linalg.norm(init[a].mean(0))), 3),
            "opposite_pair_deg": opp}  # fmt: skip
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--only", default=",".join(VARIANTS))
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.only.split(","):
        rows = run_variant(name, args.data.absolute(), args.out.absolute())
        with open(args.out / "results.jsonl", "a") as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")


if __name__ == "__main__":
    main()

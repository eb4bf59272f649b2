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
from amc_jax.config import load_config
from amc_jax.data import make_dataset
from amc_jax.eval import grounding
from amc_jax.eval.latent import codebooks
from amc_jax.lerobot import LeRobotDataset
from amc_jax.nn.routes import build_model
from amc_jax.train import train
from amc_jax.training.model_view import LinenPolicy

# name -> (batch, updates, peak lr)
VARIANTS = {
    "A": (8, 300, 1e-3),  # the tiny z_T recipe of the last quickstart
    "B": (8, 600, 3e-3),
    "C": (32, 300, 3e-3),
    "D": (32, 600, 3e-3),
    "E": (16, 600, 3e-3),
    "F": (32, 600, 1e-2),
}
EVAL_BATCH = 32
TRAIN_ROWS = 320  # training-split rows evaluated (fit, not generalization)


def run_variant(name: str, data: Path, out: Path) -> list[dict]:
    batch, steps, lr = VARIANTS[name]
    save = max(steps // 3, 1)
    cfg = load_config(
        f"zt.py:tiny,dataset={data},steps={steps},batch={batch}",
        [f"peak_lr={lr}", f"min_lr={lr / 10}", f"save_interval={save}", f"keep_checkpoints={10}", "progress=false"],
    )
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
                   "train_s": round(secs, 1)}  # fmt: skip
            for arm, r in p["report"].items():
                row[arm] = {k: r[k] for k in ("single_acc", "single_acc_ci", "n_single", "single_angle_deg",
                                              "hold_acc", "n_hold")}  # fmt: skip
            if "per_atom" in p:
                row["per_atom"] = p["per_atom"]
            rows.append(row)
            line = grounding.summary_line(p["report"], "step " + str(p["step"]), split)
            print(f"[zt_sweep] {name} {split} {line}", flush=True)
            for line in grounding.per_atom_lines(p.get("per_atom", {})):
                print(f"[zt_sweep]   {line}", flush=True)
    return rows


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

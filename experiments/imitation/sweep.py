"""Imitation sweep (issue 16, item 0): which change lets a z_M policy reproduce its training episodes?

Each variant trains the z_M stage from scratch on a small simulated dataset (the slow test's: two atomic episodes,
32 x 32 images) through the real trainer, then runs the imitation protocol (`amc_jax.eval.imitation`) on 4 anchor
frames per episode: TCP step per 33 ms (predicted / demonstration), TCP RMS to the demonstration, and the chunk's
correlation with its initial flow noise. Variants change one thing at a time against the `tiny` baseline: the
route (AMC vs plain pi0.5), the action expert's width, the update count and the learning rate.

    python experiments/imitation/make_data.py --out runs/imitation/data           # CPU: MuJoCo + labels + stats
    python experiments/imitation/sweep.py --data runs/imitation/data --out runs/imitation/sweep [--only A,C]

Writes one JSON line per variant to OUT/results.jsonl (the summary, the first and last logged training loss, seconds)
and the per-frame records to OUT/<variant>/eval/imitation.{json,md}. Results: experiments/imitation/README.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import amc_jax._env  # noqa: F401  (the CPU XLA flag must be set before jax is first imported, below)

# isort: split
import jax

from amc_jax.config import load_config
from amc_jax.data.loader import make_source
from amc_jax.eval import imitation
from amc_jax.eval.cli import EvalConfig
from amc_jax.eval.cli import load_policy
from amc_jax.kinematics import Robot
from amc_jax.nn import config as nn_config
from amc_jax.train import train
from amc_jax.training.metrics import read_jsonl

# name -> (route, expert width, z_M updates, peak lr)
VARIANTS = {
    "A": ("amc", 32, 600, 1e-3),  # the tiny expert before issue 16 (width 32)
    "B": ("plain", 32, 600, 1e-3),
    "C": ("amc", 128, 600, 1e-3),
    "D": ("plain", 128, 600, 1e-3),
    "E": ("amc", 128, 1500, 1e-3),
    "F": ("amc", 32, 600, 3e-4),
    "G": ("amc", 64, 600, 1e-3),
    "H": ("amc", 32, 1500, 1e-3),
    "I": ("amc", 128, 600, 3e-3),
    "J": ("amc", 128, 1000, 3e-3),
}


def with_expert_width(width: int) -> None:
    """Widen the tiny action expert (MLP 2x width); depth, heads and head_dim stay (attention is joint)."""
    base = nn_config.GEMMA_VARIANTS["tiny_expert"]
    nn_config.GEMMA_VARIANTS["tiny_expert"] = dataclasses.replace(base, width=width, mlp_dim=2 * width)


def run_variant(name: str, data: Path, out: Path, steps_override: int | None = None) -> dict:
    route, width, steps, lr = VARIANTS[name]
    steps = steps_override or steps
    original = nn_config.GEMMA_VARIANTS["tiny_expert"]
    with_expert_width(width)
    try:
        t0 = time.time()
        over = ["progress=false", "tensorboard=false", "async_save=false", "cf_from_frac=null",
                "stabilize_from_frac=null", f"save_interval={steps}", "log_interval=50", f"route={route}",
                f"peak_lr={lr}", f"min_lr={lr / 10}"]  # fmt: skip
        cfg = load_config(f"zm.py:tiny,dataset={data},steps={steps}", over)
        train(cfg, out / name)
        t_train = time.time() - t0
        # the evaluation CLI's loader: the route's model and sampler, the checkpoint's norm stats and tokenizer
        policy, _ = load_policy(str(out / name), str(data), EvalConfig())
        result = imitation.run_on_source(policy, make_source(cfg.data, split="train"), Robot.builtin(),
                                         imitation.ImitationConfig(frames_per_episode=4))  # fmt: skip
        imitation.write_outputs(result, out / name / "eval")  # per-frame records: imitation.json / .md
        losses = [r["loss"] for r in read_jsonl(out / name / "metrics.jsonl") if "loss" in r]
        row = {"variant": name, "route": route, "expert_width": width, "steps": steps, "lr": lr,
               **result["summary"], "loss_first": losses[0] if losses else None,
               "loss_last": losses[-1] if losses else None, "train_s": t_train, "total_s": time.time() - t0,
               "device": str(jax.devices()[0])}  # fmt: skip
        print(
            f"[{name}] {route} w{width} {steps} upd lr {lr:g}: {imitation.format_summary(result['summary'])}; "
            f"loss {row['loss_first']} -> {row['loss_last']} ({row['total_s']:.0f} s)",
            flush=True,
        )
        return row
    finally:
        nn_config.GEMMA_VARIANTS["tiny_expert"] = original


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--only", default=",".join(VARIANTS), help="comma-separated variant names")
    p.add_argument("--budget-s", type=float, default=1e9, help="start no variant after this many seconds")
    p.add_argument("--steps", type=int, default=None, help="override every variant's update count (smoke runs)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    for name in args.only.split(","):
        if time.time() - t0 > args.budget_s:
            print(f"[{name}] skipped: budget", flush=True)
            continue
        row = run_variant(name, Path(args.data).absolute(), out, args.steps)
        with open(out / "results.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""A real training process that starts in a few seconds: `amc_jax.training.loop.run_stage` with a toy B1 policy.

Everything the reliability tests kill, interrupt or starve is the project's own: the loop, its signal handling,
the orbax Checkpointer with async saves, the grain iterator over fake batches (its position is checkpointed), AdamW,
the CLI plumbing (`amc_jax.entry.run`). Only the network is a toy (one linear force predictor), so no process spends
its life tracing the tiny pi0.5 model.

    python tests/reliability/_toy_train.py --workdir DIR [--steps 24] [--width 16] [--out final.npz] [--num-workers 1]

On success it writes the final parameters, optimizer state and data-iterator state to `--out` (default
DIR/final.npz), for bitwise comparison between runs.

Axis legend: B batch, W 120 Hz wrench samples, C channels, F future samples.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from amc_jax import entry
from amc_jax.data import DataConfig
from amc_jax.data import make_dataset
from amc_jax.paths import flatten
from amc_jax.training import losses
from amc_jax.training import optim
from amc_jax.training import sharding as shd
from amc_jax.training.loop import LoopConfig
from amc_jax.training.loop import run_stage
from amc_jax.training.workdir_lock import workdir_lock

FUTURE = 8  # B1 future samples the toy predicts
DATA = DataConfig(fake=True, vision=False, image_size=(8, 8), max_token_len=8, action_horizon=8,
                  rtc_offsets=(0, 4, 8), future_samples=FUTURE, fake_len=4096)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class ToyForcePolicy:
    """B1's view of a policy: the future wrench increments from the slow window, linear in its mean."""

    def force_predict(self, params, wrench_slow):  # (B, 2, W, C) -> (B, 2, F, 6)
        x = jnp.mean(wrench_slow.astype(jnp.float32), axis=2)  # (B, 2, C)
        y = x @ params["w"] + params["b"]  # (B, 2, F * 6)
        return y.reshape(*y.shape[:2], FUTURE, 6)

    # The rest of `amc_jax.training.model_view.Policy` (run_stage's annotation checks the protocol): B1 never calls it.
    def _unused(self, *args, **kwargs):
        raise NotImplementedError("the toy policy only predicts future wrench increments (B1)")

    encode = codebook = coordinates = velocity = force_correct = _unused


def init_params(width: int):
    def init(rng):
        c = DATA.wrench_channels
        # "ballast" is never read by the loss: it only sets the checkpoint size (disk-full test); random, so that
        # the checkpoint's compression cannot shrink it
        k1, k2 = jax.random.split(rng)
        return {"w": 0.1 * jax.random.normal(k1, (c, FUTURE * 6)), "b": jnp.zeros((FUTURE * 6,)),
                "ballast": jax.random.normal(k2, (width, 1024))}  # fmt: skip

    return init


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="_toy_train.py", description=__doc__.splitlines()[0])
    p.add_argument("--workdir", required=True)
    p.add_argument("--steps", type=int, default=24)
    p.add_argument("--save-interval", type=int, default=1)
    p.add_argument("--width", type=int, default=1, help="ballast rows of 1024 floats (checkpoint size)")
    p.add_argument("--lr", type=float, default=1e-2)
    p.add_argument("--out", default=None)
    p.add_argument("--num-workers", type=int, default=0, help="grain worker processes (data.num_workers)")
    args = p.parse_args(argv)
    entry.exit_on_startup_signals("_toy_train.py")  # as amc_jax.train: a signal before the loop exits 75 at once
    loop = LoopConfig(num_steps=args.steps, batch_size=8, log_interval=4, save_interval=args.save_interval, keep=3,
                      seed=0, async_save=True, xla_opt_level=0)  # fmt: skip
    mask = {"w": True, "b": True, "ballast": True}
    dcfg = dataclasses.replace(DATA, num_workers=args.num_workers)
    data = iter(make_dataset(dcfg, split="train", seed=0, global_batch=8))
    with workdir_lock(args.workdir):  # one process per workdir, as amc_jax.train holds it
        res = run_stage(
            loop, policy=ToyForcePolicy(), init_params=init_params(args.width), mask=mask,
            loss_cfg=losses.LossConfig(stage="b1"),
            schedule=optim.ScheduleConfig(args.lr, args.lr / 10, 2, args.steps),
            data_iter=data, workdir=args.workdir, mesh=shd.make_mesh(1, devices=jax.devices()[:1]),
            progress=False, tensorboard=False, route="amc",
        )  # fmt: skip
    state = jax.device_get(res.state)
    leaves = {f"params/{k}": np.asarray(v) for k, v in flatten(state.params).items()}
    leaves.update({f"opt/{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(state.opt_state))})
    leaves["step"] = np.asarray(state.step)
    leaves["data_state"] = np.frombuffer(json.dumps(data.get_state(), sort_keys=True).encode(), np.uint8)
    np.savez(args.out or Path(args.workdir) / "final.npz", **leaves)
    print(f"toy: step {res.step}, resumed from {res.resumed_from}")
    return 0


if __name__ == "__main__":
    sys.exit(entry.run(main, prog="_toy_train.py"))

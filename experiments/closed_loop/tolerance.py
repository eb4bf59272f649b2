"""How precise must a fruit policy be? The demonstrations' own actions, perturbed as a policy's errors would be.

For each recorded training episode (its exact layout: family, seed, split), the demonstration is executed through
`SimEnv.step_action` as a delta policy would execute it: every `--chunk` steps, the recorded chunk's joint deltas
(action - recorded state at the chunk's start) are re-anchored at the robot's CURRENT state, then perturbed in the
arm joints (grippers untouched), and executed:

  offset   a per-joint constant error per chunk, ramping from 0 to 2 sigma over the chunk (a chunk that ends off)
  white    i.i.d. per-step error of std sigma (jagged chunks)

Nothing corrects the error (this is the demonstration, not a policy that sees): the progress against sigma says how
close to the demonstration an open-loop chunk must stay for the task to still succeed.

`--anchor recorded` executes the recorded chunk as ABSOLUTE joint targets instead (what a policy trained with
`data.action_mode=absolute` would send with the same error): an error then ends with its chunk instead of carrying
into the next one, which separates the tolerance of the task from the compounding of the delta encoding.
Run from the repo root:

    python experiments/closed_loop/tolerance.py --dataset DIR [--episodes 2] [--reps 10] [--anchor current|recorded]
        [--out FILE.json]

Axis legend: T steps of an episode, 16 state / action dims [q_L(7), g_L, q_R(7), g_R].
"""

from __future__ import annotations

import argparse
import json
import time

import amc_jax._env  # noqa: F401  (before jax / mujoco)

# isort: split
import numpy as np

from amc_jax.lerobot import LeRobotDataset
from amc_jax.lerobot import select_episodes
from amc_jax.sim.env import SimEnv

GRIPPERS = [7, 15]


def replay(
    ds, ep: int, kind: str, sigma: float, chunk: int, rng: np.random.Generator, anchor: str = "current"
) -> float:
    """Progress of one perturbed, re-anchored replay of episode `ep`."""
    meta = ds.episode_meta(ep)
    a, b = ds.episode_bounds(ep)
    acts = np.stack([ds.frame(j, keys=["action"])["action"][:16] for j in range(a, b)])
    states = np.stack([ds.frame(j, keys=["observation.state"])["observation.state"] for j in range(a, b)])
    with SimEnv.make(meta["family"], meta["seed"], meta["split"], render=False) as env:
        for h in range(0, len(acts), chunk):
            ch = acts[h : h + chunk].copy()
            if anchor == "current":  # delta encoding: the chunk is relative to where the robot is now
                ch += env.state16() - states[h]
            ch[:, GRIPPERS] = acts[h : h + chunk, GRIPPERS]  # grippers are absolute targets
            if kind == "offset":
                off = rng.normal(0.0, sigma, 16)
                off[GRIPPERS] = 0.0
                ch = ch + 2.0 * off * np.linspace(0.0, 1.0, len(ch))[:, None]
            elif kind == "white":
                e = rng.normal(0.0, sigma, ch.shape)
                e[:, GRIPPERS] = 0.0
                ch = ch + e
            else:
                raise ValueError(f"unknown perturbation {kind!r}")
            for act in ch:
                env.step_action(act, render=False)
                if env.task.success(env, env.layout):
                    return 1.0
        return env.normalized_progress()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", required=True)
    p.add_argument("--family", default="fruit")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--reps", type=int, default=10)
    p.add_argument("--chunk", type=int, default=50)
    p.add_argument("--sigmas", default="0,0.005,0.01,0.02,0.04")
    p.add_argument("--anchor", choices=["current", "recorded"], default="current")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    ds = LeRobotDataset(args.dataset)
    eps = select_episodes(ds, splits=("train",), families=(args.family,))[: args.episodes]
    if not eps:
        raise SystemExit(f"{args.dataset} has no training {args.family} episode")
    rows = []
    t0 = time.time()
    for kind in ("offset", "white"):
        for sigma in (float(s) for s in args.sigmas.split(",")):
            rng = np.random.default_rng(0)
            prog = [replay(ds, ep, kind, sigma, args.chunk, rng, args.anchor) for ep in eps for _ in range(args.reps)]
            rows.append({"kind": kind, "sigma_rad": sigma, "n": len(prog), "mean_progress": float(np.mean(prog)),
                         "full_success": float(np.mean(np.asarray(prog) >= 1.0)), "progress": prog})  # fmt: skip
            print(f"{kind:6s} sigma {sigma:.3f} rad: mean progress {100 * np.mean(prog):5.1f}% "
                  f"(full {100 * np.mean(np.asarray(prog) >= 1.0):5.1f}%, n {len(prog)})", flush=True)  # fmt: skip
    print(f"{len(rows)} settings in {time.time() - t0:.0f} s")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(
                {"dataset": args.dataset, "episodes": eps, "chunk": args.chunk, "anchor": args.anchor, "rows": rows},
                f,
                indent=1,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Quantile normalization stats of a LeRobot dataset, from its training split only (SPEC section 1).

    python tools/compute_norm_stats.py --dataset DIR [--out FILE] [--action-mode delta|absolute] [--horizon 50]
        [--split train] [--family fruit --family plug] [--max-exact 50000000] [--robot builtin|SPEC.json]

Writes `DIR/amc_norm_stats.json` by default: q01 / q99 / mean / std of state, actions (the 50-step chunks the
pipeline yields, in the chosen action mode) and wrench, plus how they were computed (`amc_jax.data.norm`). Exact
numpy quantiles unless the data exceed --max-exact values, then a two-pass streaming histogram.
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", required=True, help="LeRobot v3.0 dataset root")
    p.add_argument("--out", default=None, help="output JSON (default DATASET/amc_norm_stats.json)")
    p.add_argument("--action-mode", default="delta", choices=("delta", "absolute"))
    p.add_argument("--horizon", type=int, default=50, help="action chunk length H")
    p.add_argument("--split", action="append", default=None, help="episode split(s) to use (default: train)")
    p.add_argument("--family", action="append", default=None, help="restrict to these task families")
    p.add_argument("--state-key", default="observation.state")
    p.add_argument("--action-key", default="action")
    p.add_argument("--wrench-key", default="observation.wrench", help="wrench feature (absent from the dataset: none)")
    p.add_argument(
        "--robot",
        default=None,
        help="'builtin' or a robot spec file (default: the label sidecar's spec, else the built-in robot)",
    )
    p.add_argument("--max-exact", type=int, default=50_000_000, help="exact quantiles up to this many values")
    p.add_argument("--bins", type=int, default=20_000, help="histogram bins per dim beyond --max-exact")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    for name in ("horizon", "max_exact", "bins"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    return args


def main(argv=None, *, dataset=None) -> str:
    args = parse_args(argv)
    from amc_jax.data import norm

    if dataset is None:
        from amc_jax.lerobot import LeRobotDataset

        dataset = LeRobotDataset(args.dataset)
    from amc_jax.data import robot_layout

    width = int(dataset.column(args.state_key).shape[-1])
    side = os.path.join(args.dataset, "amc_labels")
    side = side if os.path.isdir(side) else None
    layout = robot_layout.resolve_layout(width, robot=args.robot, labels_dir=side, where=f"dataset {args.dataset}")
    from amc_jax.data import validate

    limits = validate.limits_of_robot(robot_layout.resolve_robot(args.robot, side))
    t0 = time.time()
    stats = norm.compute_norm_stats(
        dataset,
        action_mode=args.action_mode,
        action_horizon=args.horizon,
        splits=tuple(args.split or ("train",)),
        families=None if args.family is None else tuple(args.family),
        state_key=args.state_key,
        action_key=args.action_key,
        wrench_key=args.wrench_key or None,
        max_exact_values=args.max_exact,
        bins=args.bins,
        progress=not args.no_progress,
        layout=layout,
        limits=limits,
    )
    stats.meta["dataset"] = os.path.abspath(args.dataset)
    out = args.out or os.path.join(args.dataset, norm.STATS_FILENAME)
    stats.save(out)
    m = stats.meta
    print(
        f"wrote {out}: {m['num_episodes']} episodes, {m['num_frames']} frames, {m['num_action_steps']} action steps "
        f"({m['method']}, action_mode={m['action_mode']}) in {time.time() - t0:.1f} s"
    )
    return out


if __name__ == "__main__":
    from amc_jax import entry

    sys.exit(entry.run(main, prog="tools/compute_norm_stats.py"))
